"""The viewport preview without a window: its camera, worker and session.

A 3D view is given by its view and projection matrices; those of a real
camera (``Object.calc_matrix_camera``) must give the rays of that camera.
The worker's buffer after ``n`` finished samples must equal the Combined of
an ``n``-sample render of the same job.  What needs a window (the GPU
texture and ``view_draw`` itself) is not covered.
"""

import importlib

import bpy
import numpy as np
import pytest

import blender_scenes

SIZE = (16, 12)


def module(extension, name):
    return importlib.import_module(f"{extension}.operators.{name}")


def camera_view(camera, width, height):
    """``(view_matrix, window_matrix, width, height)`` of a 3D view looking through ``camera``."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    window = camera.calc_matrix_camera(depsgraph, x=width, y=height)
    view = camera.matrix_world.normalized().inverted()
    return (tuple(map(tuple, view)), tuple(map(tuple, window)), width, height)


def scene_camera(extension):
    return module(extension, "scene_reading").read_camera(
        bpy.context.scene, bpy.context.evaluated_depsgraph_get())


@pytest.fixture
def scene(empty_file):
    blender_scenes.add_camera(location=(0.3, -6.0, 0.8), target=(0.0, 0.0, 0.0),
                              resolution=SIZE)
    blender_scenes.add_gpis_uv_sphere(radius=1.0, sigma=0.08, lengthscale=0.3)
    blender_scenes.set_render(samples=3, seed=2, sdf_resolution=40, passes=("Alpha",))
    bpy.context.scene.render.engine = "GPIS"
    return bpy.context.scene


@pytest.mark.parametrize("camera_type, shift", [("PERSP", (0.0, 0.0)), ("PERSP", (0.1, -0.2)),
                                                ("ORTHO", (0.0, 0.0)), ("ORTHO", (-0.15, 0.1))])
def test_a_views_matrices_give_the_rays_of_its_camera(extension, scene, camera_type, shift):
    cam = scene.camera
    cam.data.type = camera_type
    cam.data.shift_x, cam.data.shift_y = shift
    cam.data.ortho_scale = 3.5
    expected = scene_camera(extension)
    camera = module(extension, "engine_viewport").viewport_camera(*camera_view(cam, *SIZE))
    assert (camera.width, camera.height) == SIZE
    j, i = np.mgrid[0:SIZE[1], 0:SIZE[0]] + 0.5
    for got, want in zip(camera.rays(i, j), expected.rays(i, j)):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_an_orthographic_view_clipping_behind_its_eye_is_moved_back(extension):
    viewport_camera = module(extension, "engine_viewport").viewport_camera
    near, far, scale = -5.0, 7.0, 4.0
    window = np.diag([2.0 / scale, 2.0 * 16 / (12 * scale), -2.0 / (far - near), 1.0])
    window[2, 3] = -(far + near) / (far - near)
    camera = viewport_camera(np.eye(4), window, 16, 12)
    origins, directions, t_min, t_max = camera.rays(np.array([8.0]), np.array([6.0]))
    np.testing.assert_allclose(origins, [[0.0, 0.0, 5.0]], atol=1e-12)
    np.testing.assert_allclose(directions, [[0.0, 0.0, -1.0]], atol=1e-12)
    np.testing.assert_allclose([t_min[0], t_max[0]], [0.0, far - near], atol=1e-12)
    assert camera.ortho_scale == pytest.approx(scale)


def preview_job(extension, scene):
    viewport = module(extension, "engine_viewport")
    view = camera_view(scene.camera, *SIZE)
    camera = viewport.viewport_camera(*view)
    engine = module(extension, "engine_job")
    return engine.read_engine_job(bpy.context.evaluated_depsgraph_get(), camera=camera,
                                  workers=1), view


def test_the_buffer_after_n_samples_is_an_n_sample_render(extension, scene, monkeypatch):
    viewport = module(extension, "engine_viewport")
    passes_module = importlib.import_module(f"{extension}.gpis_addon.render.passes")
    job, _ = preview_job(extension, scene)
    buffers = []
    on_sample = viewport.PreviewWorker._on_sample

    def recorded(self, samples_done, counts, passes):
        on_sample(self, samples_done, counts, passes)
        buffers.append(self.latest())

    monkeypatch.setattr(viewport.PreviewWorker, "_on_sample", recorded)
    worker = viewport.PreviewWorker(job).start()
    worker.thread.join()
    assert worker.error is None and not worker.running
    assert [n for n, _ in buffers] == [1, 2, 3]
    fields = job.build_fields()
    for n, pixels in buffers:
        ref = passes_module.render_passes(fields, job.camera, samples=n,
                                          **{k: v for k, v in job.options.as_kwargs().items()
                                             if k != "samples"})
        assert pixels.dtype == np.float32 and pixels.shape == (SIZE[0] * SIZE[1] * 4,)
        np.testing.assert_array_equal(pixels, viewport.display_pixels(ref.passes))
    assert buffers[-1][1].reshape(-1, 4)[:, 3].any()


def test_a_new_view_restarts_with_the_same_fields_and_drops_the_old_buffer(extension, scene,
                                                                        monkeypatch):
    viewport = module(extension, "engine_viewport")
    render_job = importlib.import_module(f"{extension}.operators.render_job")
    built = []
    build_fields = render_job.RenderJob.build_fields

    def counted(self, progress=None):
        built.append(len(self.objects))
        return build_fields(self, progress=progress)

    monkeypatch.setattr(render_job.RenderJob, "build_fields", counted)
    session = viewport.ViewportSession()
    _, view = preview_job(extension, scene)
    session.update(bpy.context.evaluated_depsgraph_get(), view)
    first = session.worker
    first.thread.join()
    assert session.latest()[0] == 3 and built == [1]
    assert not session.set_view(view)  # the same view: nothing restarts
    assert session.worker is first
    scene.camera.location.x += 0.4
    bpy.context.view_layer.update()
    moved = camera_view(scene.camera, *SIZE)
    assert session.set_view(moved)
    second = session.worker
    assert second is not first and not first.running
    assert all(a is b for a, b in zip(second.fields, first.fields)) and built == [1]
    second.thread.join()
    samples_done, pixels, width, height = session.latest()
    assert samples_done == 3 and (width, height) == SIZE
    assert not np.array_equal(pixels, first.latest()[1])
    assert session.status() == "GPIS preview | Sample 3/3"
    session.free()
    assert session.worker is None and session.latest() == (0, None, 0, 0)


def test_reading_the_scene_again_rebuilds_only_the_changed_fields(extension, scene,
                                                                 monkeypatch):
    viewport = module(extension, "engine_viewport")
    render_job = importlib.import_module(f"{extension}.operators.render_job")
    built = []
    build_fields = render_job.RenderJob.build_fields

    def counted(self, progress=None):
        built.extend(obj.name for obj in self.objects)
        return build_fields(self, progress=progress)

    monkeypatch.setattr(render_job.RenderJob, "build_fields", counted)
    blender_scenes.add_gpis_torus(location=(1.5, 1.0, 0.0), sigma=0.05)
    session = viewport.ViewportSession()
    _, view = preview_job(extension, scene)

    def update():
        session.update(bpy.context.evaluated_depsgraph_get(), view)
        session.worker.thread.join()
        assert session.worker.error is None and session.latest()[0] == 3
        return session.worker.fields

    fields = update()
    assert sorted(built) == ["Sphere", "Torus"]
    bpy.data.objects["Sphere"].gpis.color = (0.1, 0.9, 0.2)  # shading only
    again = update()
    assert sorted(built) == ["Sphere", "Torus"]
    assert all(a is b for a, b in zip(fields, again))
    torus = bpy.data.objects["Torus"]
    torus.gpis.sigma = 0.07
    bpy.context.view_layer.update()
    changed = update()
    assert sorted(built) == ["Sphere", "Torus", "Torus"]
    assert changed[0] is fields[0] and changed[1] is not fields[1]
    session.free()


def test_a_changed_render_setting_reaches_the_evaluated_scene(extension, scene):
    """The preview reads the evaluated scene. Blender does not tag a scene for
    the depsgraph when a property defined in Python changes, so each GPIS
    setting tags its owner: the next depsgraph update (the next
    ``view_update``) sees the new samples, method and seed, and an object's
    new sigma."""
    viewport = module(extension, "engine_viewport")
    _, view = preview_job(extension, scene)
    session = viewport.ViewportSession()

    def update():
        bpy.context.view_layer.update()
        session.update(bpy.context.evaluated_depsgraph_get(), view)
        session.worker.thread.join()
        return session.job

    first = update()
    assert first.options.method == "adaptive" and first.options.samples == 3
    scene.gpis_render.samples = 5
    scene.gpis_render.method = "UNIFORM"
    scene.gpis_render.seed = scene.gpis_render.seed + 1
    second = update()
    assert (second.options.samples, second.options.method) == (5, "uniform")
    assert second.options.seed != first.options.seed
    assert session.status() == "GPIS preview | Sample 5/5"
    bpy.data.objects["Sphere"].gpis.sigma = 0.07
    assert update().objects[0].kernel.sigma == pytest.approx(0.07)
    session.free()


def test_a_bad_view_shows_its_error_and_the_next_good_view_renders(extension, scene, monkeypatch):
    """A view the camera model refuses (a zero projection) shows its error and
    keeps the scene as read, so the next good view renders again, with the
    same fields; a first read stopped at a bad view reads the scene at the
    next good one."""
    viewport = module(extension, "engine_viewport")
    _, view = preview_job(extension, scene)
    bad = (view[0], tuple((0.0,) * 4 for _ in range(4)), *view[2:])
    session = viewport.ViewportSession()
    session.update(bpy.context.evaluated_depsgraph_get(), view)
    session.worker.thread.join()
    fields = session.worker.fields
    assert session.set_view(bad) and session.worker is None
    assert session.status().startswith("GPIS: lens must be a positive finite number")
    assert session.set_view(view)
    session.worker.thread.join()
    assert session.status() == "GPIS preview | Sample 3/3"
    assert all(a is b for a, b in zip(session.worker.fields, fields))
    session.free()

    fresh = viewport.ViewportSession()
    fresh.update(bpy.context.evaluated_depsgraph_get(), bad)
    assert fresh.job is None and fresh.status().startswith("GPIS: lens must be")
    assert fresh.set_view(view, bpy.context.evaluated_depsgraph_get())
    fresh.worker.thread.join()
    assert fresh.status() == "GPIS preview | Sample 3/3"
    fields = fresh.worker.fields
    # A read refused for the view's memory: the next good view reads again,
    # with the fields of the last good read.
    reading = importlib.import_module(f"{extension}.operators.scene_reading")
    monkeypatch.setattr(reading, "MEMORY_LIMIT_BYTES", 200 * 2**20)
    fresh.update(bpy.context.evaluated_depsgraph_get(), (view[0], view[1], 6000, 4500))
    assert fresh.job is None and fresh.status().startswith("GPIS: The render needs about")
    assert fresh.set_view(view, bpy.context.evaluated_depsgraph_get())
    fresh.worker.thread.join()
    assert fresh.status() == "GPIS preview | Sample 3/3"
    assert all(a is b for a, b in zip(fresh.worker.fields, fields))
    fresh.free()


def test_a_scene_error_shows_in_the_status_and_stops_the_preview(extension, scene):
    viewport = module(extension, "engine_viewport")
    _, view = preview_job(extension, scene)
    for obj in scene.objects:
        obj.gpis.enabled = False
    session = viewport.ViewportSession()
    session.update(bpy.context.evaluated_depsgraph_get(), view)
    assert session.worker is None
    assert "no renderable object with GPIS enabled" in session.status()


def test_stopping_a_running_worker_ends_it_without_a_newer_buffer(extension, scene):
    viewport = module(extension, "engine_viewport")
    scene.gpis_render.samples = 1000
    job, _ = preview_job(extension, scene)
    worker = viewport.PreviewWorker(job).start()
    while worker.latest()[0] < 1 and worker.running:
        worker.thread.join(0.05)
    worker.stop()
    done = worker.latest()[0]
    assert not worker.running and worker.error is None
    assert 1 <= done < 1000
