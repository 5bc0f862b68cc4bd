"""Render Animation with the GPIS engine: one independent frame per frame number.

A GPIS sphere moves and its sigma is animated over three frames; Render
Animation writes three numbered multilayer EXR files, each equal to an F12
render of that frame alone (which ``test_blender_engine`` checks against
the core).  Since the render depsgraph is not flushed back to the
originals, a frame read from the original objects would carry the values of
the frame the scene was at when rendering started, and differ.
"""

import bpy
import numpy as np
import pytest

import blender_scenes
from test_blender_engine import read_exr, use_multilayer_exr

OpenEXR = pytest.importorskip("OpenEXR")

FRAMES = (1, 2, 3)


@pytest.fixture
def animated(empty_file, tmp_path):
    blender_scenes.add_camera(location=(0.0, -7.0, 0.5), resolution=(16, 12))
    sphere = blender_scenes.add_gpis_uv_sphere(radius=0.9, sigma=0.05, lengthscale=0.3)
    blender_scenes.set_render(samples=2, seed=3, sdf_resolution=40,
                              passes=("Alpha", "Depth", "Normal"))
    for frame, x, sigma in zip(FRAMES, (-0.8, 0.1, 0.9), (0.02, 0.15, 0.3)):
        sphere.location.x = x
        sphere.gpis.sigma = sigma
        sphere.keyframe_insert("location", index=0, frame=frame)
        sphere.keyframe_insert("gpis.sigma", frame=frame)
    scene = bpy.context.scene
    scene.render.engine = "GPIS"
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 1
    bpy.context.view_layer.use_pass_z = bpy.context.view_layer.use_pass_normal = True
    use_multilayer_exr(scene.render.image_settings)
    scene.frame_start, scene.frame_end = FRAMES[0], FRAMES[-1]
    scene.frame_set(FRAMES[-1])  # the originals now hold frame 3's values
    return scene, sphere


def test_render_animation_writes_each_frame_as_rendered_alone(animated, tmp_path):
    scene, sphere = animated
    scene.render.filepath = str(tmp_path / "anim" / "frame_###")
    bpy.ops.render.render(animation=True)
    written = sorted(p.name for p in (tmp_path / "anim").iterdir())
    assert written == ["frame_001.exr", "frame_002.exr", "frame_003.exr"]
    frames = [read_exr(tmp_path / "anim" / name) for name in written]
    for frame, animation_frame in zip(FRAMES, frames):
        scene.frame_set(frame)
        assert sphere.gpis.sigma == pytest.approx((0.02, 0.15, 0.3)[frame - 1])
        scene.render.filepath = str(tmp_path / f"still_{frame}.exr")
        bpy.ops.render.render(write_still=True)
        alone = read_exr(scene.render.filepath)
        assert set(alone) == set(animation_frame) == {"Combined", "Depth", "Normal"}
        for name, value in alone.items():
            np.testing.assert_array_equal(animation_frame[name], value, err_msg=f"{frame} {name}")
    # the sphere moves across the image: its coverage centroid moves right
    columns = np.arange(16)
    centroids = [np.sum(f["Combined"][..., 3].sum(axis=0) * columns) / f["Combined"][..., 3].sum()
                 for f in frames]
    assert centroids[0] < centroids[1] < centroids[2]


def test_cli_frames_equal_the_engine_frames(animated, tmp_path):
    from test_blender_cli import run_module
    from gpis_addon.render.exr import read_multilayer_exr

    scene, _ = animated
    scene.render.filepath = str(tmp_path / "anim" / "frame_#")
    bpy.ops.render.render(animation=True)
    blend = tmp_path / "animated.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "cli" / "f_##.exr"
    done = run_module("operators.cli", "render", blend, "--out", out, "--frames", "2:3",
                      "--passes", "Alpha,Depth,Normal")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert [line.split(":")[0].endswith(f"animated.blend frame {f}") for f, line
            in zip((2, 3), lines)] == [True, True], done.stdout
    assert sorted(p.name for p in (tmp_path / "cli").iterdir()) == ["f_02.exr", "f_03.exr"]
    for frame in (2, 3):
        engine = read_exr(tmp_path / "anim" / f"frame_{frame}.exr")
        cli = read_multilayer_exr(tmp_path / "cli" / f"f_{frame:02d}.exr")
        np.testing.assert_array_equal(cli["Alpha"][..., 0], engine["Combined"][..., 3])
        np.testing.assert_array_equal(cli["Depth"], engine["Depth"])
        np.testing.assert_array_equal(cli["Normal"], engine["Normal"])


def test_cli_frame_range_needs_a_frame_number_in_the_output(tmp_path):
    from test_blender_cli import run_module

    done = run_module("operators.cli", "render", tmp_path / "x.blend", "--out",
                      tmp_path / "f.exr", "--frames", "1:2")
    assert done.returncode == 2
    assert "--frames needs # in --out" in done.stderr
    done = run_module("operators.cli", "render", tmp_path / "x.blend", "--out",
                      tmp_path / "f.exr", "--frames", "3:2")
    assert done.returncode == 2 and "the last frame comes before the first" in done.stderr


def test_render_animation_follows_keyframed_visibility(animated, tmp_path):
    """An object whose Render visibility is keyframed, and one whose GPIS
    checkbox is, render in frame 1 and not in frame 2, though the scene stood
    at frame 3 (both off) when Render Animation started."""
    scene, _ = animated
    shown = {}
    for name, x, prop in (("Flicker", -1.5, "hide_render"), ("Toggled", 1.5, "gpis.enabled")):
        obj = blender_scenes.add_gpis_uv_sphere(name=name, radius=0.4, location=(x, -2.0, 0.0),
                                                sigma=0.02, lengthscale=0.3)
        for frame, on in ((1, True), (2, False)):
            if prop == "hide_render":
                obj.hide_render = not on
            else:
                obj.gpis.enabled = on
            obj.keyframe_insert(prop, frame=frame)
        shown[name] = obj
    scene.frame_set(FRAMES[-1])
    assert shown["Flicker"].hide_render and not shown["Toggled"].gpis.enabled
    scene.frame_end = 2
    scene.render.filepath = str(tmp_path / "anim" / "frame_###")
    bpy.ops.render.render(animation=True)
    first, second = (read_exr(tmp_path / "anim" / f"frame_00{f}.exr")["Combined"][..., 3]
                     for f in (1, 2))
    # Flicker is on the image's left edge, Toggled on its right (16 columns)
    for alpha, on in ((first, True), (second, False)):
        for columns in (slice(0, 2), slice(14, 16)):
            assert (alpha[:, columns].sum() > 1.0) == on, (on, columns, alpha[:, columns].sum())


def test_a_frame_without_any_gpis_object_is_written_empty(animated, tmp_path, capfd):
    """The only GPIS object's checkbox keyframed off at frame 2: Render Animation
    writes an empty (transparent) frame 2 with a warning, and goes on to frame
    3 (it used to stop at frame 2 with an error, losing frames 2 and 3)."""
    scene, sphere = animated
    for frame, on in ((1, True), (2, False), (3, True)):
        sphere.gpis.enabled = on
        sphere.keyframe_insert("gpis.enabled", frame=frame)
    scene.render.filepath = str(tmp_path / "anim" / "frame_###")
    capfd.readouterr()
    bpy.ops.render.render(animation=True)
    assert ("Warning: Frame 2: scene 'Scene' has no renderable object with GPIS enabled; the frame "
            "is empty (transparent)") in capfd.readouterr().out
    written = sorted(p.name for p in (tmp_path / "anim").iterdir())
    assert written == ["frame_001.exr", "frame_002.exr", "frame_003.exr"]
    frames = [read_exr(tmp_path / "anim" / name) for name in written]
    assert frames[0]["Combined"][..., 3].sum() > 1.0 and frames[2]["Combined"][..., 3].sum() > 1.0
    assert not frames[1]["Combined"].any() and not frames[1]["Normal"].any()
    assert np.all(frames[1]["Depth"] == frames[1]["Depth"].flat[0]) and frames[1]["Depth"].flat[0] > 1e9
