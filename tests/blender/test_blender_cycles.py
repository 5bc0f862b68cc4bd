"""With a vanishing sigma the GPIS passes are Cycles' own passes of the mesh.

For ``sigma -> 0`` the realization is the mean, here the mesh's signed
distance ``I`` interpolated trilinearly on the SDF grid, so the GPIS render
must see the mesh as Cycles does.  ``I`` equals the exact signed distance
wherever it is linear: in a grid cell whose 8 nodes all have their closest
mesh point inside one and the same face (plane), the interpolant *is* that
plane's signed distance, so the zero set there is the face itself.  At such
hits, where Cycles sees that same face around the sample, Depth and Normal
are compared with Cycles to 1e-3 of the mesh size (the bounding-box
diagonal) and 1e-3 respectively; elsewhere (cells that straddle an edge,
where the interpolant rounds the crease, and rays grazing such an edge on
their way) only the coverage is compared.

The GPIS render uses 1 sample per pixel, so each pixel holds one ray's hit
at a jittered position inside the pixel.  Its Position pass gives that hit;
projected with Blender's own ``world_to_camera_view`` it must fall inside
its pixel, and Cycles' passes are looked up there in a reference rendered
at 8x the resolution with 1 sample and a 0.01 px filter (pixel centres):
Depth bilinearly, Normal at the nearest reference pixel.  Both meshes are
flat shaded, so Cycles' Normal pass is the face normal, turned to face the
camera where the ray meets the face from behind.
"""

import importlib

import bpy
import numpy as np
import pytest
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Vector

import blender_scenes

OpenEXR = pytest.importorskip("OpenEXR")

RESOLUTION = (48, 32)
OVERSAMPLING = 8
SDF_RESOLUTION = 64
SIGMA = 1e-6
# Fraction of the hits that must lie in exact cells for the test to mean something.
MIN_EXACT_FRACTION = 0.4


def read_exr(path):
    """Channels name -> (H, W) array with row 0 at the bottom."""
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        return {name: np.array(c.pixels)[::-1] for part in exr.parts
                for name, c in part.channels.items()}


def vectors(channels, pass_name):
    return np.stack([channels[f"ViewLayer.{pass_name}.{c}"] for c in "XYZ"], axis=-1)


def cycles_reference(scene, path):
    """Depth (H', W') and Normal (H', W', 3) rendered by Cycles at OVERSAMPLING x."""
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    scene.cycles.device = "CPU"
    scene.render.filter_size = 0.01
    scene.render.resolution_percentage = 100 * OVERSAMPLING
    layer = scene.view_layers[0]
    layer.use_pass_z = True
    layer.use_pass_normal = True
    scene.render.image_settings.media_type = "MULTI_LAYER_IMAGE"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    scene.render.resolution_percentage = 100
    channels = read_exr(path)
    return channels["ViewLayer.Depth.Z"], vectors(channels, "Normal")


def closest_triangle(points, a, b, c):
    """Index of the nearest triangle of each point and whether the nearest point is
    inside it (not on its edges): (Q,) int, (Q,) bool."""
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    height = np.einsum("qtk,tk->qt", points[:, None, :] - a[None], normal)
    foot = points[:, None, :] - height[..., None] * normal[None]

    def left_of(p0, p1):
        return np.einsum("qtk,tk->qt", np.cross(p1 - p0, foot - p0[None]), normal) > 0

    inside = left_of(a, b) & left_of(b, c) & left_of(c, a)

    def segment_distance(p0, p1):
        e = p1 - p0
        w = points[:, None, :] - p0[None]
        s = np.clip(np.einsum("qtk,tk->qt", w, e) / (e * e).sum(1), 0.0, 1.0)
        return np.linalg.norm(w - s[..., None] * e[None], axis=2)

    edges = np.minimum(np.minimum(segment_distance(a, b), segment_distance(b, c)),
                       segment_distance(c, a))
    distance = np.where(inside, np.abs(height), edges)
    nearest = distance.argmin(axis=1)
    rows = np.arange(len(points))
    return nearest, inside[rows, nearest]


def exact_cell_plane(point, sdf, a, b, c):
    """The unit normal of the face plane that the SDF grid cell of ``point``
    interpolates exactly, or None when the cell straddles mesh features."""
    base = np.floor((point - sdf.origin) / sdf.spacing)
    corners = np.array([(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)])
    nodes = sdf.origin + sdf.spacing * (base + corners)
    nearest, inside = closest_triangle(nodes, a, b, c)
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    offset = np.einsum("tk,tk->t", normal, a)
    same_plane = (np.allclose(normal[nearest], normal[nearest[0]], atol=1e-9)
                  and np.allclose(offset[nearest], offset[nearest[0]], atol=1e-9))
    return normal[nearest[0]] if inside.all() and same_plane else None


def ray_direction(camera, point):
    """Direction of the camera ray through world point ``point``."""
    matrix = np.array(camera.matrix_world.normalized())
    if camera.data.type == "ORTHO":
        return -matrix[:3, 2]
    return np.asarray(point, dtype=np.float64) - matrix[:3, 3]


def reference_block(x, y):
    """Rows, columns and weights of the 2x2 reference pixels around ``(x, y)``."""
    gx, gy = x - 0.5, y - 0.5
    i0, j0 = int(np.floor(gx)), int(np.floor(gy))
    return slice(j0, j0 + 2), slice(i0, i0 + 2), gx - i0, gy - j0


def bilinear(image, x, y):
    """``image`` (H', W') at continuous reference coordinates, bilinearly."""
    rows, cols, fx, fy = reference_block(x, y)
    block = image[rows, cols]
    return float(block[0, 0] * (1 - fx) * (1 - fy) + block[0, 1] * fx * (1 - fy)
                 + block[1, 0] * (1 - fx) * fy + block[1, 1] * fx * fy)


def compare_with_cycles(extension, obj, tmp_path, method="ADAPTIVE"):
    render_job = importlib.import_module(extension + ".operators.render_job")
    scene = bpy.context.scene
    camera = scene.camera
    obj.data.shade_flat()
    obj.gpis.sigma = SIGMA
    blender_scenes.set_render(samples=1, passes=("Alpha", "Depth", "Normal", "Position"),
                              output_path=str(tmp_path / "gpis.exr"),
                              sdf_resolution=SDF_RESOLUTION, method=method)
    bpy.ops.gpis.render_passes()
    gpis = read_exr(tmp_path / "gpis.exr")
    alpha = gpis["ViewLayer.Alpha.A"]
    depth = gpis["ViewLayer.Depth.Z"]
    normal = vectors(gpis, "Normal")
    position = vectors(gpis, "Position")
    ref_depth, ref_normal = cycles_reference(scene, tmp_path / "cycles.exr")

    # The SDF grid the operator used (its construction is deterministic).
    job = render_job.read_job(bpy.context)
    [field] = job.build_fields()
    sdf = field.mean.inner
    vertices, triangles = job.objects[0].vertices, job.objects[0].triangles
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    size = float(np.linalg.norm(np.ptp(vertices, axis=0)))

    W, H = RESOLUTION
    F = OVERSAMPLING
    covered = ref_depth < 1e9
    n_exact = n_hits = 0
    for j in range(H):
        for i in range(W):
            # Coverage where Cycles is unambiguous: the reference block of the
            # pixel and a ring of two reference pixels around it agree.
            block = covered[max(j * F - 2, 0):(j + 1) * F + 2, max(i * F - 2, 0):(i + 1) * F + 2]
            if block.all():
                assert alpha[j, i] == 1.0, f"pixel {(i, j)}: Cycles covers it, GPIS missed"
            elif not block.any():
                assert alpha[j, i] == 0.0, f"pixel {(i, j)}: Cycles misses it, GPIS hit"
            if alpha[j, i] == 0.0:
                continue
            n_hits += 1
            u = world_to_camera_view(scene, camera, Vector(position[j, i]))
            x, y = u.x * W, u.y * H
            assert i - 1e-4 <= x <= i + 1 + 1e-4 and j - 1e-4 <= y <= j + 1 + 1e-4, \
                f"pixel {(i, j)}: its hit projects to {(x, y)}"
            plane = exact_cell_plane(position[j, i].astype(np.float64), sdf, a, b, c)
            if plane is None:
                continue
            # Cycles turns a back-facing hit's normal towards the ray (a camera inside).
            if plane @ ray_direction(camera, position[j, i]) > 0.0:
                plane = -plane
            # Cycles must see that face around the sample too: a nearer part of
            # the mesh grazed by the ray (where the interpolant rounds an edge)
            # is not an exact cell.
            rows, cols, _, _ = reference_block(x * F, y * F)
            block_normals = ref_normal[rows, cols].reshape(-1, 3)
            if len(block_normals) != 4 or not np.allclose(block_normals, plane, atol=1e-4):
                continue
            z = bilinear(ref_depth, x * F, y * F)
            n_exact += 1
            assert abs(depth[j, i] - z) <= 1e-3 * size, f"pixel {(i, j)}: depth {depth[j, i]} vs {z}"
            nearest = ref_normal[min(int(y * F), H * F - 1), min(int(x * F), W * F - 1)]
            np.testing.assert_allclose(normal[j, i], nearest, atol=1e-3,
                                       err_msg=f"pixel {(i, j)}: normal")
    assert n_hits > 0.1 * W * H
    assert n_exact >= MIN_EXACT_FRACTION * n_hits, (n_exact, n_hits)


def test_uv_sphere_matches_cycles(extension, empty_file, tmp_path):
    blender_scenes.add_camera(location=(1.0, -5.0, 2.0), resolution=RESOLUTION)
    sphere = blender_scenes.add_gpis_uv_sphere(segments=12, rings=6, sigma=SIGMA)
    compare_with_cycles(extension, sphere, tmp_path)


def test_rotated_scaled_torus_matches_cycles(extension, empty_file, tmp_path):
    blender_scenes.add_camera(location=(1.0, -5.0, 2.0), resolution=RESOLUTION)
    torus = blender_scenes.add_gpis_torus(rotation=(0.6, 0.3, 0.2), scale=(1.2, 0.8, 1.0),
                                          sigma=SIGMA, major_segments=12, minor_segments=6,
                                          minor_radius=0.45)
    compare_with_cycles(extension, torus, tmp_path)
