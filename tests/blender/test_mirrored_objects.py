"""Mirrored and sheared objects render as the mirror image of the unmirrored object.

A transform with a negative determinant turns a mesh's winding inside out;
the scene reader rewinds it.  The law of the render is then mirror
symmetric: a scene mirrored through the plane ``x = 0`` (object mirrored,
camera on that plane) renders as the unmirrored scene with its columns
reversed, ``Depth`` unchanged and the ``Normal`` pass's x component negated.
The GP realizations differ, so the comparison is statistical, against the
spread of two renders of the unmirrored scene with different seeds.
"""

import importlib

import bpy
import numpy as np
import pytest
from mathutils import Matrix, Vector
from scipy import stats

import blender_scenes
from test_blender_cycles import RESOLUTION as CYCLES_RESOLUTION
from test_blender_cycles import compare_with_cycles

OpenEXR = pytest.importorskip("OpenEXR")

RESOLUTION = (32, 24)
SAMPLES = 16
SIGMA = 0.05
LENGTHSCALES = (0.15, 0.4, 0.25)
MIRROR_X = Matrix.Diagonal((-1.0, 1.0, 1.0, 1.0))
# Two-sided error probability of each statistical check.
ALPHA_ERROR = 1e-6


def _read(path):
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        channels = {name: np.array(c.pixels, dtype=np.float64) for part in exr.parts
                    for name, c in part.channels.items()}
    normal = np.stack([channels[f"ViewLayer.Normal.{c}"] for c in "XYZ"], axis=-1)
    return channels["ViewLayer.Alpha.A"], channels["ViewLayer.Depth.Z"], normal


def _scene(mirrored):
    blender_scenes.add_camera(location=(0.0, -6.0, 0.0), resolution=RESOLUTION)
    torus = blender_scenes.add_gpis_torus(location=(0.35, 0.0, 0.1), rotation=(0.6, 0.3, 0.2),
                                          scale=(1.2, 0.8, 1.0), sigma=SIGMA,
                                          major_segments=24, minor_segments=10)
    torus.gpis.anisotropic = True
    torus.gpis.lengthscales = LENGTHSCALES
    if mirrored:
        torus.matrix_world = MIRROR_X @ torus.matrix_world
        bpy.context.view_layer.update()
    return torus


def _render(tmp_path, name, mirrored, seed):
    bpy.ops.wm.read_homefile(use_empty=True)
    torus = _scene(mirrored)
    blender_scenes.set_render(samples=SAMPLES, seed=seed, sdf_resolution=48,
                              output_path=str(tmp_path / f"{name}.exr"))
    bpy.ops.gpis.render_passes()
    return torus, _read(tmp_path / f"{name}.exr")


def _mirrored_columns(passes):
    alpha, depth, normal = (a[:, ::-1].copy() for a in passes)
    normal[..., 0] *= -1.0
    return alpha, depth, normal


def test_world_mesh_of_a_mirror_is_rewound(extension, empty_file):
    reading = importlib.import_module(extension + ".operators.scene_reading")
    job_module = importlib.import_module(extension + ".operators.render_job")
    plain = _scene(mirrored=False)
    [before] = reading.read_gpis_objects(bpy.context.scene, bpy.context.view_layer,
                                         bpy.context.evaluated_depsgraph_get())
    plain.matrix_world = MIRROR_X @ plain.matrix_world
    bpy.context.view_layer.update()
    assert np.linalg.det(np.array(plain.matrix_world)[:3, :3]) < 0
    [after] = reading.read_gpis_objects(bpy.context.scene, bpy.context.view_layer,
                                        bpy.context.evaluated_depsgraph_get())
    np.testing.assert_allclose(after.vertices, before.vertices * [-1.0, 1.0, 1.0], atol=1e-6)
    np.testing.assert_array_equal(after.triangles, before.triangles[:, ::-1])

    def enclosed_volume(obj):
        a, b, c = (obj.vertices[obj.triangles[:, k]] for k in range(3))
        return np.einsum("tk,tk->", a, np.cross(b, c)) / 6.0

    # Outward winding encloses a positive volume, mirrored or not.
    assert enclosed_volume(before) > 0 and enclosed_volume(after) > 0
    # The kernel's rotation is proper and its precision is the mirror image.
    assert np.linalg.det(after.kernel.rotation) == pytest.approx(1.0)
    mirror = np.diag([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(after.kernel.precision, mirror @ before.kernel.precision @ mirror,
                               atol=1e-9)
    # Each lengthscale runs along its local axis: the world image of local X.
    axis_x = np.array(plain.matrix_world)[:3, 0]
    axis_x /= np.linalg.norm(axis_x)
    assert axis_x @ after.kernel.precision @ axis_x == pytest.approx(LENGTHSCALES[0] ** -2)
    # The SDF is negative inside: the mirrored torus' tube centre is inside.
    [sdf_field] = job_module.RenderJob(None, [after], None, 48, None).build_fields()
    tube_centre = np.array(plain.matrix_world @ Vector((1.0, 0.0, 0.0)))
    assert sdf_field.mean.value(tube_centre[None])[0] < 0


def test_mirrored_render_is_the_mirror_image(extension, tmp_path):
    _, reference = _render(tmp_path, "plain", mirrored=False, seed=0)
    _, other_seed = _render(tmp_path, "plain_seed1", mirrored=False, seed=1)
    _, mirrored = _render(tmp_path, "mirrored", mirrored=True, seed=2)
    mirrored = _mirrored_columns(mirrored)
    alpha, depth, normal = reference
    z = stats.norm.isf(ALPHA_ERROR / 2)

    # Coverage: each pixel's Alpha is a mean of SAMPLES Bernoulli hits; the two
    # images' total coverage differs by their Monte Carlo error only.
    p = 0.5 * (alpha + mirrored[0])
    variance = 2.0 * p * (1.0 - p) / (SAMPLES - 0.5)
    assert 0.1 < alpha.mean() < 0.6
    difference = alpha.mean() - mirrored[0].mean()
    assert abs(difference) <= z * np.sqrt(variance.sum()) / alpha.size + 1e-12, difference

    # Depth and Normal where every sample of both images hit: the differences
    # to the mirror image are no larger than those between two seeds (an F
    # test, conservative since both share the reference), and centred.
    both = (alpha == 1.0) & (mirrored[0] == 1.0) & (other_seed[0] == 1.0)
    m = int(both.sum())
    assert m > 50
    f_bound = stats.f.isf(ALPHA_ERROR, m, m)
    for name, index in (("Depth", 1), ("Normal", 2)):
        test = (reference[index] - mirrored[index])[both].reshape(m, -1)
        null = (reference[index] - other_seed[index])[both].reshape(m, -1)
        for k in range(test.shape[1]):
            ratio = np.mean(test[:, k] ** 2) / np.mean(null[:, k] ** 2)
            assert ratio <= f_bound, (name, k, ratio, f_bound)
            t = test[:, k].mean() / (test[:, k].std(ddof=1) / np.sqrt(m))
            assert abs(t) <= stats.t.isf(ALPHA_ERROR / 2, m - 1), (name, k, t)
    # The object is not mirror symmetric itself: the unflipped mirror render differs.
    unflipped = _mirrored_columns(mirrored)[1][both]
    assert np.mean((depth[both] - unflipped) ** 2) > 10 * np.mean(
        (depth[both] - other_seed[1][both]) ** 2)


def test_mirrored_torus_matches_cycles(extension, empty_file, tmp_path):
    blender_scenes.add_camera(location=(1.0, -5.0, 2.0), resolution=CYCLES_RESOLUTION)
    torus = blender_scenes.add_gpis_torus(rotation=(0.6, 0.3, 0.2), scale=(-1.2, 0.8, 1.0),
                                          sigma=1e-6, major_segments=12, minor_segments=6,
                                          minor_radius=0.45)
    assert np.linalg.det(np.array(torus.matrix_world)[:3, :3]) < 0
    compare_with_cycles(extension, torus, tmp_path)


def test_sheared_mirrored_torus_matches_cycles(extension, empty_file, tmp_path):
    """A rotated child of a non-uniformly, negatively scaled parent: a shear with det < 0."""
    blender_scenes.add_camera(location=(1.0, -5.0, 2.0), resolution=CYCLES_RESOLUTION)
    parent = bpy.data.objects.new("Parent", None)
    bpy.context.scene.collection.objects.link(parent)
    parent.scale = (1.0, 1.3, -0.7)
    torus = blender_scenes.add_gpis_torus(rotation=(0.7, 0.4, 0.0), sigma=1e-6,
                                          major_segments=12, minor_segments=6, minor_radius=0.45)
    torus.parent = parent
    bpy.context.view_layer.update()
    matrix = np.array(torus.matrix_world)[:3, :3]
    assert np.linalg.det(matrix) < 0
    assert not np.allclose(matrix.T @ matrix, np.diag(np.diag(matrix.T @ matrix)), atol=1e-3)
    compare_with_cycles(extension, torus, tmp_path)
