"""``gpis.sample_mesh``: baked realizations as clean, closed meshes in the right place.

With sigma near zero a realization is the mean's zero set, the source mesh's
surface (up to the signed distance grid), so every baked vertex must lie
within one realization grid spacing of the source surface and every source
vertex within one spacing of the baked mesh. Bad inputs are reported and
leave the file unchanged.
"""

import glob
import importlib
import math
import os
import tempfile
from types import SimpleNamespace

import bpy
import numpy as np
import pytest
from mathutils import Matrix
from mathutils.bvhtree import BVHTree

import blender_scenes


def _counts():
    return {name: len(getattr(bpy.data, name))
            for name in ("objects", "meshes", "volumes", "images", "materials")}


def _baked(source_name):
    return sorted((obj for obj in bpy.data.objects
                   if obj.name.startswith(f"{source_name} realization") and obj.type == "MESH"),
                  key=lambda obj: obj.name)


def _world_vertices(obj):
    mesh = obj.data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    matrix = np.array(obj.matrix_world, dtype=np.float64)
    return co.reshape(-1, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


def _world_bvh(obj):
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    try:
        vertices = [evaluated.matrix_world @ v.co for v in mesh.vertices]
        polygons = [tuple(p.vertices) for p in mesh.polygons]
    finally:
        evaluated.to_mesh_clear()
    return BVHTree.FromPolygons(vertices, polygons), np.array(vertices)


def _distances(bvh, points):
    return np.array([bvh.find_nearest(tuple(p))[3] for p in points])


def _check_clean_and_closed(obj):
    mesh = obj.data
    assert len(mesh.polygons) > 100
    assert mesh.validate(verbose=False) is False, "validate() found something to fix"
    area = np.empty(len(mesh.polygons))
    mesh.polygons.foreach_get("area", area)
    assert np.all(area > 0.0), "degenerate faces"
    edge_of_loop = np.empty(len(mesh.loops), dtype=np.int64)
    mesh.loops.foreach_get("edge_index", edge_of_loop)
    uses = np.bincount(edge_of_loop, minlength=len(mesh.edges))
    assert np.all(uses == 2), "every edge is shared by exactly two faces"
    smooth = np.empty(len(mesh.polygons), dtype=bool)
    mesh.polygons.foreach_get("use_smooth", smooth)
    assert smooth.all()


def _check_on_source_surface(baked, source):
    spacing = float(baked["gpis_grid_spacing"])
    source_bvh, source_vertices = _world_bvh(source)
    baked_vertices = _world_vertices(baked)
    assert np.max(_distances(source_bvh, baked_vertices)) <= spacing
    baked_bvh, _ = _world_bvh(baked)
    assert np.max(_distances(baked_bvh, source_vertices)) <= spacing


def _temporary_folders():
    return set(glob.glob(os.path.join(tempfile.gettempdir(), "gpis-realization-*")))


def test_small_sigma_sphere_bakes_onto_its_surface(empty_file):
    sphere = blender_scenes.add_gpis_uv_sphere(sigma=1e-6, lengthscale=0.4, segments=48, rings=24)
    blender_scenes.set_render(sdf_resolution=96)
    before = len(bpy.data.objects)
    folders = _temporary_folders()
    assert bpy.ops.gpis.sample_mesh(resolution=32, seed=0) == {"FINISHED"}
    assert len(bpy.data.objects) == before + 1
    (baked,) = _baked("Sphere")
    assert set(baked.users_collection) == set(sphere.users_collection)
    assert baked["gpis_clipped_weight"] < 1e-12
    _check_clean_and_closed(baked)
    _check_on_source_surface(baked, sphere)
    assert not bpy.data.volumes, "no volume is kept unless asked"
    assert _temporary_folders() == folders, "the temporary OpenVDB files are removed"


def test_transformed_source_bakes_in_its_own_frame(empty_file):
    torus = blender_scenes.add_gpis_torus(location=(0.5, -0.3, 0.2), rotation=(0.4, 0.2, 0.9),
                                          scale=(1.3, 0.8, 1.1), sigma=1e-6, lengthscale=0.3,
                                          major_segments=48, minor_segments=16)
    blender_scenes.set_render(sdf_resolution=96)
    bpy.ops.gpis.sample_mesh(resolution=48, seed=1)
    (baked,) = _baked("Torus")
    assert np.allclose(np.array(baked.matrix_world), np.array(torus.matrix_world))
    assert baked.matrix_world != Matrix.Identity(4)
    _check_clean_and_closed(baked)
    _check_on_source_surface(baked, torus)


def _outward_fraction(obj):
    """Fraction of the faces whose normal, as Blender shows and renders it in
    world space (the local normal through the inverse transpose of the object's
    matrix), points away from the mesh's centre."""
    mesh = obj.data
    normals = np.empty(3 * len(mesh.polygons))
    mesh.polygons.foreach_get("normal", normals)
    centers = np.empty(3 * len(mesh.polygons))
    mesh.polygons.foreach_get("center", centers)
    m = np.array(obj.matrix_world)[:3, :3]
    world_normals = normals.reshape(-1, 3) @ np.linalg.inv(m)
    world_centers = centers.reshape(-1, 3) @ m.T
    away = np.einsum("ij,ij->i", world_normals, world_centers - world_centers.mean(axis=0))
    return float(np.mean(away > 0))


@pytest.mark.parametrize("mirror", [1.0, -1.0], ids=["unmirrored", "mirrored"])
def test_a_mirrored_source_bakes_with_outward_normals(empty_file, mirror):
    sphere = blender_scenes.add_gpis_uv_sphere(sigma=1e-6, lengthscale=0.4, segments=48, rings=24)
    sphere.scale = (1.2 * mirror, 0.9, 1.0)
    bpy.context.view_layer.update()
    assert _outward_fraction(sphere) == 1.0
    blender_scenes.set_render(sdf_resolution=64)
    bpy.ops.gpis.sample_mesh(resolution=24, seed=0)
    (baked,) = _baked("Sphere")
    # A mirror is stored as a rotation by pi and a negative scale: float32 rounding of sin(pi).
    assert np.allclose(np.array(baked.matrix_world), np.array(sphere.matrix_world), atol=1e-6)
    _check_clean_and_closed(baked)
    assert _outward_fraction(baked) == 1.0


def test_random_realizations_are_closed_distinct_and_reproducible(empty_file):
    blender_scenes.add_gpis_uv_sphere(sigma=0.05, lengthscale=0.3)
    blender_scenes.set_render(sdf_resolution=48)
    bpy.ops.gpis.sample_mesh(count=2, resolution=24, seed=5)
    first, second = _baked("Sphere")
    for obj in (first, second):
        _check_clean_and_closed(obj)
        assert obj["gpis_seed"] == 5
    assert (len(first.data.vertices) != len(second.data.vertices)
            or not np.allclose(_world_vertices(first), _world_vertices(second)))
    bpy.ops.object.select_all(action="DESELECT")
    bpy.context.view_layer.objects.active = bpy.data.objects["Sphere"]
    bpy.ops.gpis.sample_mesh(count=1, resolution=24, seed=5)
    again = [obj for obj in _baked("Sphere") if obj not in (first, second)]
    assert len(again) == 1
    assert np.array_equal(_world_vertices(again[0]), _world_vertices(first))


def test_kept_volume_holds_the_field(empty_file, tmp_path):
    blender_scenes.add_gpis_uv_sphere(sigma=0.05, lengthscale=0.3)
    blender_scenes.set_render(sdf_resolution=48)
    folder = tmp_path / "volumes"
    bpy.ops.gpis.sample_mesh(resolution=16, keep_volume=True, volume_directory=str(folder))
    (volume,) = bpy.data.volumes
    path = bpy.path.abspath(volume.filepath)
    assert os.path.isfile(path) and os.path.dirname(path) == str(folder)
    volume.grids.load()
    assert [grid.name for grid in volume.grids] == ["density"]
    assert any(obj.data == volume for obj in bpy.data.objects if obj.type == "VOLUME")
    bpy.ops.gpis.sample_mesh(resolution=16, keep_volume=True, volume_directory=str(folder))
    assert len(os.listdir(folder)) == 2, "a second bake never overwrites a kept file"


@pytest.fixture
def gpis_sphere(empty_file, tmp_path):
    sphere = blender_scenes.add_gpis_uv_sphere(sigma=0.05, lengthscale=0.3)
    blender_scenes.set_render(sdf_resolution=48)
    return sphere


def _worker_pressing_escape(extension, settings, when):
    """The modal path's job in its worker thread, with Esc pressed at the first
    progress call for which ``when(fraction, status)`` holds (status: the job's
    status line at that call).

    Returns the module, the job, the finished worker, every fraction reported
    with the status at that call, and how many calls came after the Esc."""
    sample_mesh = importlib.import_module(extension + ".operators.sample_mesh")
    job = sample_mesh.read_job(bpy.context, settings)
    worker = importlib.import_module(extension + ".operators.render_operator").Worker(job)
    progress = worker._progress
    calls = []
    after = []

    def press_escape(fraction):
        status = job.get_status()
        calls.append((fraction, status))
        if worker.cancel_requested:
            after.append(fraction)
        elif when(fraction, status):
            worker.cancel_requested = True
        return progress(fraction)

    worker._progress = press_escape
    worker.thread.start()
    worker.thread.join()
    return sample_mesh, job, worker, calls, len(after)


def test_worker_thread_stops_inside_a_realization_keeping_the_finished_ones(gpis_sphere, extension):
    """The modal path: the numerical part in a thread, Esc pressed while the
    second realization is being drawn (inside its part of the bar, after its
    first slab): the draw stops there, the first realization is kept."""
    settings = SimpleNamespace(resolution=12, count=3, seed=0, keep_volume=False, volume_directory="")
    sample_mesh, job, worker, calls, after = _worker_pressing_escape(
        extension, settings,
        lambda fraction, status: status == "realization 2/3" and fraction > 3 / 5)
    assert job.workers == bpy.context.scene.render.threads
    assert worker.error is None
    assert len(worker.result) == 1 and after == 0 and len(job.written) == 1
    assert job.get_status() == "realization 2/3", "the stop came inside the second realization"
    fractions = [fraction for fraction, _ in calls]
    assert fractions == sorted(fractions) and 0.0 <= fractions[0] and fractions[-1] <= 1.0
    statuses = [status for _, status in calls]
    assert statuses[0].startswith("signed distance") and "realization 1/3" in statuses
    (baked,), empty = sample_mesh.bake_objects(job, worker.result)
    assert empty == []
    _check_clean_and_closed(baked)
    level, text = sample_mesh.summary(job, worker.result, stopped=True)
    assert level == "WARNING" and "1/3" in text and "stopped early" in text
    folder = job.created_directory
    job.discard_files(keep=False)
    assert not os.path.exists(folder)


@pytest.mark.parametrize("part, phase", [(0, "signed distance"), (1, "circulant embedding")])
def test_escape_while_building_stops_at_once_and_creates_nothing(gpis_sphere, extension, tmp_path,
                                                                 part, phase):
    """Esc during the SDF build or the sampler's preparation (part ``part`` of
    the bar's ``count + 2``): the job stops inside that phase, at the progress
    call that saw the Esc (they come about a second apart), writes no file,
    and the operator's finish creates no object and leaves no folder."""
    blender_scenes.set_render(sdf_resolution=96)
    folder = tmp_path / "volumes"
    settings = SimpleNamespace(resolution=48, count=2, seed=0, keep_volume=True,
                               volume_directory=str(folder))
    before = _counts()
    folders = _temporary_folders()
    sample_mesh, job, worker, calls, after = _worker_pressing_escape(
        extension, settings, lambda fraction, status: status.startswith(phase))
    assert worker.error is None
    assert worker.result == [] and job.written == []
    assert after == 0, "the progress call that saw the Esc stopped the job"
    assert job.get_status().startswith(phase), "nothing after the phase ran"
    ((escaped, _),) = [call for call in calls if call[1].startswith(phase)]
    parts = settings.count + 2
    assert part / parts <= escaped < (part + 1) / parts, "before the end of the phase"
    assert sample_mesh.bake_objects(job, worker.result) == ([], [])
    job.discard_files(keep=False)
    assert _counts() == before and not _baked("Sphere")
    assert not folder.exists() and _temporary_folders() == folders
    level, text = sample_mesh.summary(job, worker.result, stopped=True)
    assert level == "WARNING" and "stopped before any realization" in text


def test_every_phase_reports_progress_inside_its_part_of_the_bar(gpis_sphere, extension):
    """The SDF build, the sampler's preparation and each realization call
    ``progress`` with fractions inside their own part of the bar (parts 0, 1
    and ``i + 2`` of ``count + 2``), more than once: not only at their end."""
    blender_scenes.set_render(sdf_resolution=96)
    settings = SimpleNamespace(resolution=48, count=2, seed=0, keep_volume=False, volume_directory="")
    _, _, worker, calls, _ = _worker_pressing_escape(extension, settings,
                                                    lambda fraction, status: False)
    assert worker.error is None and len(worker.result) == 2
    parts = settings.count + 2
    phases = ["signed distance", "circulant embedding"] + [
        f"realization {i + 1}/{settings.count}" for i in range(settings.count)]
    for part, phase in enumerate(phases):
        inside = [f for f, status in calls if status.startswith(phase)]
        assert len(inside) >= 2, phase
        assert all(part / parts <= f <= (part + 1) / parts for f in inside), phase
        assert any(part / parts < f < (part + 1) / parts for f in inside), phase


def test_the_realization_mean_is_the_untruncated_signed_distance_in_the_band(empty_file,
                                                                             extension):
    """With a wide band (sigma 0.3: the sampler's band is 1.42, most of the
    sphere's inside and a thick shell), the mean on the sampler's grid is
    ``a sdf + b`` of the exact distance wherever ``|mu| <= band``: the SDF grid's
    truncation lies beyond it. Bound: the trilinear interpolant of node values
    within ``[d, d + sqrt(3) h]`` (the far field's overestimate) of a
    1-Lipschitz ``d`` is within ``2 sqrt(3) h`` of ``d``; truncating at the
    default ``6 h`` would be off by up to about 1 here."""
    sphere = blender_scenes.add_gpis_uv_sphere(sigma=0.3, lengthscale=0.3, segments=48, rings=24)
    sphere.gpis.mean_offset = 0.1
    blender_scenes.set_render(sdf_resolution=48)
    sample_mesh = importlib.import_module(extension + ".operators.sample_mesh")
    settings = SimpleNamespace(resolution=16, count=1, seed=0, keep_volume=False, volume_directory="")
    sampler = sample_mesh.read_job(bpy.context, settings).prepared_sampler()
    mean = sampler.mean
    axes = [sampler.origin[a] + sampler.spacing[a] * np.arange(n) for a, n in enumerate(sampler.shape)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    some = np.random.default_rng(0).choice(len(nodes), 3000, replace=False)
    exact = mean.scale * mean.inner.exact_value(nodes[some]) + mean.offset
    in_band = np.abs(exact) <= sampler.band_width
    assert in_band.mean() > 0.2 and exact[in_band].min() < -0.6
    error = np.abs(sampler._mean_grid.reshape(-1)[some] - exact)[in_band]
    assert error.max() <= 2 * math.sqrt(3) * mean.scale * mean.inner.spacing


def _deselect_all(sphere):
    bpy.context.view_layer.objects.active = None


def _activate_an_empty(sphere):
    empty = bpy.data.objects.new("Marker", None)
    bpy.context.scene.collection.objects.link(empty)
    bpy.context.view_layer.objects.active = empty


def _disable(sphere):
    sphere.gpis.enabled = False


@pytest.mark.parametrize("keep_volume", [False, True])
def test_a_realization_without_a_surface_is_skipped_with_a_warning(gpis_sphere, extension, monkeypatch,
                                                                   capfd, tmp_path, keep_volume):
    """A wide prior can draw a realization whose ``f`` keeps one sign on its grid
    (the sphere vanishes): it gets no mesh object and a warning, and the other
    realizations are kept (they used to be thrown away with it). Here the
    second realization's mesh is emptied as Volume to Mesh leaves it then."""
    sample_mesh = importlib.import_module(extension + ".operators.sample_mesh")
    mesh_from_volume = sample_mesh._mesh_from_volume

    def second_empty(volume_object, matrix_world, name):
        mesh = mesh_from_volume(volume_object, matrix_world, name)
        if " realization 2 " in name:
            mesh.clear_geometry()
        return mesh

    monkeypatch.setattr(sample_mesh, "_mesh_from_volume", second_empty)
    meshes, volumes = len(bpy.data.meshes), len(bpy.data.volumes)
    capfd.readouterr()
    assert bpy.ops.gpis.sample_mesh(count=3, resolution=12, seed=0, keep_volume=keep_volume,
                                    volume_directory=str(tmp_path / "v")) == {"FINISHED"}
    assert [obj.name for obj in _baked("Sphere")] == ["Sphere realization 1 (seed 0)",
                                                      "Sphere realization 3 (seed 0)"]
    assert len(bpy.data.meshes) == meshes + 2
    assert len(bpy.data.volumes) == volumes + (3 if keep_volume else 0)
    assert ("Warning: GPIS object 'Sphere': realization 2 has no surface on its grid (f does not "
            "change sign): no mesh object made for it") in capfd.readouterr().out


def test_when_no_realization_has_a_surface_nothing_is_created(gpis_sphere, extension, monkeypatch):
    sample_mesh = importlib.import_module(extension + ".operators.sample_mesh")
    mesh_from_volume = sample_mesh._mesh_from_volume

    def empty(volume_object, matrix_world, name):
        mesh = mesh_from_volume(volume_object, matrix_world, name)
        mesh.clear_geometry()
        return mesh

    monkeypatch.setattr(sample_mesh, "_mesh_from_volume", empty)
    before = _counts()
    with pytest.raises(RuntimeError, match=r"^Error: GPIS object 'Sphere': realizations 1, 2 have no "
                                           r"surface on their grids \(f does not change sign\)"):
        bpy.ops.gpis.sample_mesh(count=2, resolution=12, seed=0)
    assert _counts() == before


def _set(name, value):
    def apply(sphere):
        setattr(sphere.gpis, name, value)
    return apply


def _shrink_to_nothing(sphere):
    """mu = sdf + 1.5 >= 0.5 everywhere (the sphere's radius is 1): 50 sigma."""
    sphere.gpis.sigma = 0.01
    sphere.gpis.mean_offset = 1.5


CASES = {
    "no active object": (_deselect_all, {}, r"No active object"),
    "active empty": (_activate_an_empty, {}, r"'Marker' is not a mesh"),
    "GPIS disabled": (_disable, {}, r"GPIS is not enabled on the active object 'Sphere'"),
    "sigma NaN": (_set("sigma", math.nan), {}, r"'Sphere': Sigma must be a positive"),
    "lengthscale zero": (_set("lengthscale", 0.0), {}, r"'Sphere': Lengthscale must be a positive"),
    "mean offset NaN": (_set("mean_offset", math.nan), {}, r"'Sphere': Mean Offset must be finite"),
    "zero resolution": (None, {"resolution": 0}, r"Resolution must be at least 2"),
    "zero count": (None, {"count": 0}, r"Count must be between 1 and"),
    "huge resolution": (None, {"resolution": 20000}, r"'Sphere': a [0-9x]+ grid .* needs [0-9.]+ GiB, more than the memory limit"),
    "relative folder, unsaved file": (None, {"keep_volume": True, "volume_directory": "//v"},
                                      r"not saved yet"),
    "no surface": (_shrink_to_nothing, {"resolution": 8},
                   r"the mean stays above the band .* so no realization has a surface there"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_reported_and_changes_nothing(gpis_sphere, tmp_path, case):
    mutate, kwargs, message = CASES[case]
    if mutate is not None:
        mutate(gpis_sphere)
    before = _counts()
    with pytest.raises(RuntimeError, match="^Error: .*" + message):
        bpy.ops.gpis.sample_mesh(**kwargs)
    assert _counts() == before
    assert not _baked("Sphere")
