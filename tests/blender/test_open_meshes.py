"""Open, flat and thin meshes: a warning naming the open object, a refusal for a
flat one, a warning for one thinner than its signed distance grid's cells.

An open mesh (edges used by one face only) has no well-defined inside: the
render signs it by its generalized winding number, and the report and the
object panel say so, naming the object and its boundary edges counted on the
evaluated mesh (after modifiers).  A flat mesh (all vertices in one plane)
encloses no volume and is refused by name.
"""

import importlib
import types

import bpy
import numpy as np
import pytest

import blender_scenes

CUBE = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
# The cube's faces (outward), the top (z = 1) last.
CUBE_FACES = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]


def _gpis_mesh(name, vertices, faces, rotation=(0.0, 0.0, 0.0)):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(vertices, [], faces)
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.rotation_euler = rotation
    obj.gpis.enabled = True
    obj.gpis.sigma = 0.02
    obj.gpis.lengthscale = 0.3
    bpy.context.view_layer.update()
    return obj


@pytest.fixture
def scene(empty_file):
    blender_scenes.add_camera(location=(0.0, 0.0, 7.0), resolution=(8, 6))
    blender_scenes.set_render(samples=1, sdf_resolution=32)
    return bpy.context.scene


class _Layout:
    """Stands in for ``UILayout``: records the labels drawn."""

    def __init__(self, labels):
        self.labels = labels

    def label(self, text="", **_):
        self.labels.append(text)

    def column(self, **_):
        return _Layout(self.labels)

    row = column

    def prop(self, *_, **__):
        pass

    operator = prop


def _panel_labels(extension, obj):
    panels = importlib.import_module(extension + ".operators.panels")
    labels = []
    panels.OBJECT_PT_gpis.draw(types.SimpleNamespace(layout=_Layout(labels)),
                               types.SimpleNamespace(object=obj, scene=bpy.context.scene))
    return labels


def test_open_box_warns_in_the_report_and_the_panel(scene, extension, capfd):
    box = _gpis_mesh("Box", CUBE, CUBE_FACES[:-1])
    capfd.readouterr()
    assert bpy.ops.gpis.render_passes() == {"FINISHED"}
    out = capfd.readouterr().out
    warning = "GPIS object 'Box' is not closed: 4 boundary edges"
    assert f"Warning: {warning}" in out
    assert out.count(warning) == 2    # when the render starts, and in its summary
    assert any("Not closed: 4 boundary edges" in label for label in _panel_labels(extension, box))
    # What the warning is about: seen from above, the winding number puts a lid
    # at the open top (depth 6), where Cycles sees the inner bottom (depth 8).
    depth = np.empty(8 * 6 * 4, dtype=np.float32)
    bpy.data.images["GPIS Depth"].pixels.foreach_get(depth)
    centre = depth.reshape(6, 8, 4)[2:4, 3:5, 0]
    assert np.all(np.abs(centre - 6.0) < 0.2), centre


def test_f12_warns_about_an_open_box(scene, extension, capfd):
    _gpis_mesh("Box", CUBE, CUBE_FACES[:-1])
    scene.render.engine = "GPIS"
    capfd.readouterr()
    bpy.ops.render.render()
    assert "Warning: GPIS object 'Box' is not closed: 4 boundary edges" in capfd.readouterr().out


def test_boundary_edges_are_counted_after_modifiers(scene, extension, capfd):
    box = _gpis_mesh("Box", CUBE, CUBE_FACES[:-1])
    box.modifiers.new("Subdivision", "SUBSURF").levels = 1
    bpy.context.view_layer.update()
    assert any("Not closed: 8 boundary edges" in label for label in _panel_labels(extension, box))
    capfd.readouterr()
    bpy.ops.gpis.render_passes()
    assert "GPIS object 'Box' is not closed: 8 boundary edges" in capfd.readouterr().out
    # Solidify closes it: no warning any more.
    box.modifiers.new("Solidify", "SOLIDIFY").thickness = 0.1
    bpy.context.view_layer.update()
    assert not any("Not closed" in label for label in _panel_labels(extension, box))
    bpy.ops.gpis.render_passes()
    assert "not closed" not in capfd.readouterr().out


def test_closed_mesh_does_not_warn(scene, extension, capfd):
    cube = _gpis_mesh("Cube", CUBE, CUBE_FACES)
    capfd.readouterr()
    bpy.ops.gpis.render_passes()
    assert "Warning" not in capfd.readouterr().out
    assert not any(label.startswith(("Not closed", "Thin")) for label in _panel_labels(extension, cube))


def test_sample_mesh_warns_about_an_open_source(scene, capfd):
    box = _gpis_mesh("Box", CUBE, CUBE_FACES[:-1])
    bpy.context.view_layer.objects.active = box
    capfd.readouterr()
    bpy.ops.gpis.sample_mesh(resolution=8)
    assert "Warning: GPIS object 'Box' is not closed: 4 boundary edges" in capfd.readouterr().out


@pytest.mark.parametrize("rotation", [(0.0, 0.0, 0.0), (0.7, -0.4, 1.3)])
def test_single_quad_is_refused_as_flat(scene, rotation):
    _gpis_mesh("Quad", [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [(0, 1, 2, 3)],
               rotation=rotation)
    before = len(bpy.data.images)
    with pytest.raises(RuntimeError, match=r"^Error: GPIS object 'Quad': the mesh is flat"):
        bpy.ops.gpis.render_passes()
    assert len(bpy.data.images) == before


def test_two_sided_quad_is_refused_as_flat(scene):
    """Closed (every edge used twice) yet without volume."""
    _gpis_mesh("Card", [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)],
               [(0, 1, 2, 3), (3, 2, 1, 0)])
    with pytest.raises(RuntimeError, match=r"'Card': the mesh is flat"):
        bpy.ops.gpis.render_passes()


def test_thin_but_not_flat_box_renders_and_warns_that_it_is_thinner_than_the_grid(scene, extension, capfd):
    """A 2 x 2 x 0.002 slab is not flat, but all the SDF grid's nodes (cells of
    0.087 at SDF Resolution 32) lie outside it: the interpolated mean has no
    inside and the render is empty. The report says so and what to change."""
    _gpis_mesh("Slab", [(x, y, 1e-3 * z) for x, y, z in CUBE], CUBE_FACES)
    capfd.readouterr()
    assert bpy.ops.gpis.render_passes() == {"FINISHED"}
    out = capfd.readouterr().out
    assert ("Warning: GPIS object 'Slab' is 0.002 thick on average, less than 2 cells of its "
            "signed distance grid (0.087 each at SDF Resolution 32)") in out
    assert "make it at least 0.174 thick (Solidify)" in out
    alpha = np.empty(8 * 6 * 4, dtype=np.float32)
    bpy.data.images["GPIS Alpha"].pixels.foreach_get(alpha)
    assert alpha.reshape(-1, 4)[:, 0].max() == 0.0
    slab = bpy.data.objects["Slab"]
    labels = _panel_labels(extension, slab)
    assert "Thin: 0.002 on average, under 2 SDF cells (0.087 each)" in labels
    assert "may render with holes: make it thicker" in labels
    # An edit that moves the vertices (the same counts, another bounding box) updates the panel.
    co = np.empty(3 * len(slab.data.vertices), dtype=np.float32)
    slab.data.vertices.foreach_get("co", co)
    co[2::3] *= 200.0
    slab.data.vertices.foreach_set("co", co)
    slab.data.update()
    bpy.context.view_layer.update()
    assert not any(label.startswith("Thin") for label in _panel_labels(extension, slab))


def test_thin_box_warning_suggests_the_resolution_that_ends_it(scene, extension, capfd):
    """A 2 x 2 x 0.15 slab (mean thickness 2 V / S = 0.13) at SDF Resolution 32
    is warned about with the smallest resolution whose cells are at most half
    that: 40 (39 still warns). A 0.25 slab (0.2) is not warned about at 32."""
    _gpis_mesh("Slab", [(x, y, 0.075 * z) for x, y, z in CUBE], CUBE_FACES)
    for resolution, warned in ((32, True), (39, True), (40, False)):
        scene.gpis_render.sdf_resolution = resolution
        capfd.readouterr()
        assert bpy.ops.gpis.render_passes() == {"FINISHED"}
        out = capfd.readouterr().out
        assert ("Warning: GPIS object 'Slab' is 0.13 thick on average" in out) == warned
        assert ("raise SDF Resolution to 40, or make it at least" in out) == warned
        labels = _panel_labels(extension, bpy.data.objects["Slab"])
        assert ("may render with holes: SDF Resolution 40 or thicker" in labels) == warned
    bpy.data.objects.remove(bpy.data.objects["Slab"])
    _gpis_mesh("Slab", [(x, y, 0.125 * z) for x, y, z in CUBE], CUBE_FACES)
    scene.gpis_render.sdf_resolution = 32
    capfd.readouterr()
    assert bpy.ops.gpis.render_passes() == {"FINISHED"}
    assert "thick on average" not in capfd.readouterr().out


def test_thin_box_warning_suggests_no_resolution_the_memory_check_would_refuse(scene, extension, capfd):
    """A 2 x 2 x 0.0056 slab would need SDF Resolution 810, above the 644 whose
    grid (counted as a cube) the memory check allows: the advice is the
    thickness alone."""
    _gpis_mesh("Slab", [(x, y, 0.0028 * z) for x, y, z in CUBE], CUBE_FACES)
    capfd.readouterr()
    assert bpy.ops.gpis.render_passes() == {"FINISHED"}
    out = capfd.readouterr().out
    assert "Warning: GPIS object 'Slab' is 0.00557 thick on average" in out
    assert "it may render with holes or not at all; make it at least 0.174 thick (Solidify)" in out
    assert "may render with holes: make it thicker" in _panel_labels(extension, bpy.data.objects["Slab"])


def test_a_flat_holdout_is_refused_as_a_holdout(scene):
    """A plane in a Holdout collection (a floor, a wall) encloses no volume: F12
    refuses it by name as a holdout, not as a GPIS object."""
    _gpis_mesh("Box", CUBE, CUBE_FACES)
    floor = _gpis_mesh("Floor", [(-3, -3, -1.5), (3, -3, -1.5), (3, 3, -1.5), (-3, 3, -1.5)], [(0, 1, 2, 3)])
    floor.gpis.enabled = False
    walls = bpy.data.collections.new("Walls")
    scene.collection.children.link(walls)
    scene.collection.objects.unlink(floor)
    walls.objects.link(floor)
    bpy.context.view_layer.layer_collection.children["Walls"].holdout = True
    scene.render.engine = "GPIS"
    with pytest.raises(RuntimeError, match=r"Holdout 'Floor': the mesh is flat .* give it thickness "
                                           r"\(Solidify\) or take it out of the Holdout collection"):
        bpy.ops.render.render()
