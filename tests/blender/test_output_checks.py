"""Output files are checked before any work, and named with their extension.

The folder of every file an operator writes (the render's OpenEXR file, the
sample mesh's kept volumes, the error report's tables) is created and a
temporary file written into it before the job starts; a folder that cannot
be created or written is refused by name, leaving nothing behind.  Folders
under ``/proc`` cannot be created or written into, even by the superuser.
"""

import importlib
import os

import bpy
import pytest

import blender_scenes

UNCREATABLE = "/proc/gpis-output-check/sub"   # mkdir fails (ENOENT) in procfs
UNWRITABLE = "/proc/self"                     # an existing folder that takes no new file


def _counts():
    return {name: len(getattr(bpy.data, name)) for name in ("images", "objects", "meshes",
                                                             "volumes")}


@pytest.fixture
def sphere_scene(empty_file):
    blender_scenes.add_camera(resolution=(8, 6))
    sphere = blender_scenes.add_gpis_uv_sphere(segments=12, rings=6)
    blender_scenes.set_render(samples=1, sdf_resolution=32)
    return sphere


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs procfs")
@pytest.mark.parametrize("folder", [UNCREATABLE, UNWRITABLE])
def test_render_into_an_unwritable_folder_is_refused_before_rendering(sphere_scene, folder,
                                                                      monkeypatch, extension):
    render_job = importlib.import_module(extension + ".operators.render_job")
    ran = []
    monkeypatch.setattr(render_job.RenderJob, "run", lambda self, progress=None: ran.append(1))
    bpy.context.scene.gpis_render.output_path = folder + "/frame.exr"
    before = _counts()
    with pytest.raises(RuntimeError, match=r"^Error: GPIS render settings: cannot write into "
                                           f"'{folder}'"):
        bpy.ops.gpis.render_passes()
    assert not ran
    assert _counts() == before


def test_path_without_extension_gets_exr(sphere_scene, tmp_path):
    bpy.context.scene.gpis_render.output_path = str(tmp_path / "renders" / "frame")
    assert bpy.ops.gpis.render_passes() == {"FINISHED"}
    assert sorted(os.listdir(tmp_path / "renders")) == ["frame.exr"]
    with open(tmp_path / "renders" / "frame.exr", "rb") as exr:
        assert exr.read(4) == b"\x76\x2f\x31\x01"   # the OpenEXR magic number
    bpy.context.scene.gpis_render.output_path = str(tmp_path / "renders" / "frame.EXR")
    bpy.ops.gpis.render_passes()
    assert sorted(os.listdir(tmp_path / "renders")) == ["frame.EXR", "frame.exr"]


def test_path_whose_exr_name_is_a_folder_is_refused(sphere_scene, tmp_path):
    (tmp_path / "frame.exr").mkdir()
    bpy.context.scene.gpis_render.output_path = str(tmp_path / "frame")
    with pytest.raises(RuntimeError, match=r"the output path '.*frame\.exr' is a folder"):
        bpy.ops.gpis.render_passes()


def test_failed_render_removes_the_folders_it_created(sphere_scene, tmp_path, monkeypatch,
                                                      extension):
    render_job = importlib.import_module(extension + ".operators.render_job")
    reading = importlib.import_module(extension + ".operators.scene_reading")
    seen = []

    def fail(self, progress=None):
        seen.append(os.path.isdir(tmp_path / "a" / "b"))
        raise reading.SceneError("GPIS object 'Sphere': failed on purpose")

    monkeypatch.setattr(render_job.RenderJob, "run", fail)
    bpy.context.scene.gpis_render.output_path = str(tmp_path / "a" / "b" / "frame.exr")
    with pytest.raises(RuntimeError, match="failed on purpose"):
        bpy.ops.gpis.render_passes()
    assert seen == [True]     # created and tested before the work ...
    assert os.listdir(tmp_path) == []   # ... and removed after it failed


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs procfs")
def test_sample_mesh_into_an_unwritable_folder_is_refused(sphere_scene):
    bpy.context.view_layer.objects.active = sphere_scene
    before = _counts()
    with pytest.raises(RuntimeError, match=r"^Error: GPIS sample mesh: cannot write into "
                                           f"'{UNCREATABLE}'"):
        bpy.ops.gpis.sample_mesh(resolution=8, keep_volume=True, volume_directory=UNCREATABLE)
    assert _counts() == before


def test_sample_mesh_creates_its_volume_folder_before_the_work(sphere_scene, tmp_path):
    bpy.context.view_layer.objects.active = sphere_scene
    folder = tmp_path / "v" / "w"
    assert bpy.ops.gpis.sample_mesh(resolution=8, keep_volume=True,
                                    volume_directory=str(folder)) == {"FINISHED"}
    assert [name.endswith(".vdb") for name in os.listdir(folder)] == [True]


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs procfs")
def test_error_report_into_an_unwritable_folder_is_refused(sphere_scene, monkeypatch, extension):
    study_operator = importlib.import_module(extension + ".operators.study_operator")
    ran = []
    monkeypatch.setattr(study_operator.StudyJob, "run", lambda self, progress=None: ran.append(1))
    before = _counts()
    with pytest.raises(RuntimeError, match=r"^Error: GPIS error report: cannot write into "
                                           f"'{UNWRITABLE}'"):
        bpy.ops.gpis.error_report(output_dir=UNWRITABLE, resolution=8, sample_counts="1,2",
                                  etas="0.01", n_steps="8", reference_batches=2,
                                  reference_batch_samples=2, crop_size=4)
    assert not ran
    assert _counts() == before
