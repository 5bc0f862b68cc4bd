"""``gpis.composite_setup``: GPIS objects composited into a Cycles (or EEVEE) render.

One click sets the scene up so that F12 and Render Animation give the
scene's own render with its GPIS objects in it, occluding and occluded
correctly by depth:

- a companion scene ``<scene> GPIS``, rendered by the GPIS engine, holds
  the scene's GPIS objects, camera and lights (linked, not copied: edits
  apply to both) and its world; its GPIS render settings, size and frame
  range are copied from the scene, and it follows the scene's current frame
  (``follow_frame``); the scene's other meshes are linked into
  its collection ``<scene> GPIS Holdouts``, marked Holdout in its view
  layer, so that they hide the GPIS objects behind them (``engine_job.read_holdouts``);
- in the scene itself, the GPIS objects' meshes are made invisible to
  camera, shadow and bounce rays, so that only their GPIS rendering shows
  (a mesh whose GPIS is turned off gets them back at the next setup);
- both view layers get the Z pass, and the scene's compositor shows, per
  pixel, the GPIS image over the scene's render where the GPIS hit is the
  nearer, and the scene's render elsewhere (:func:`composite_tree`).

Where a mesh of the scene is in front of a GPIS object, the holdout leaves
no GPIS coverage and the mesh shows; where a GPIS object is in front, it
shows, over the scene by its coverage.  The meshes shadow the GPIS objects
in a shaded Combined pass (holdouts are black and cast shadows); GPIS
objects cast no shadow on the meshes.
"""

import bpy

from .engine_job import ENGINE_ID
from .scene_reading import renderable_objects

COMPANION_SUFFIX = " GPIS"
HOLDOUTS_SUFFIX = " Holdouts"
# Custom property of a companion scene: the name of the scene it follows; of
# a compositor node group, the scene it composites.
COMPANION_OF = "gpis_companion_of"
COMPOSITE_OF = "gpis_composite_of"
# Custom property of a GPIS object's mesh: the ray visibilities the setup turned off.
HIDDEN_BY_SETUP = "gpis_hidden_rays"
TREE_NAME = "GPIS Composite"
# Ray visibilities a GPIS object's mesh loses in the scene (Cycles' Object > Visibility > Ray).
HIDDEN_RAYS = ("visible_camera", "visible_diffuse", "visible_glossy", "visible_transmission",
               "visible_volume_scatter", "visible_shadow")
RENDER_COPIED = ("resolution_x", "resolution_y", "resolution_percentage", "pixel_aspect_x",
                 "pixel_aspect_y", "fps", "fps_base", "threads_mode", "threads")
SCENE_COPIED = ("frame_start", "frame_end", "frame_step", "frame_current")


def _copy_properties(source, target):
    """Every writable property of a property group (``Scene.gpis_render``)."""
    for prop in source.bl_rna.properties:
        if prop.identifier != "rna_type" and not prop.is_readonly:
            setattr(target, prop.identifier, getattr(source, prop.identifier))


def gpis_objects(scene, renderable=lambda obj: True):
    return [obj for obj in scene.objects if obj.type == "MESH" and obj.gpis.enabled and renderable(obj)]


def companion_scene(scene, renderable=lambda obj: True):
    """The companion scene of ``scene``, made (or refreshed) with its GPIS objects
    and lights and its other meshes as holdouts, of those that ``renderable``
    (``scene_reading.renderable_objects``) says the scene renders."""
    name = scene.name + COMPANION_SUFFIX
    companion = bpy.data.scenes.get(name) or bpy.data.scenes.new(name)
    companion[COMPANION_OF] = scene.name
    companion.render.engine = ENGINE_ID
    for attr in RENDER_COPIED:
        setattr(companion.render, attr, getattr(scene.render, attr))
    for attr in SCENE_COPIED:
        setattr(companion, attr, getattr(scene, attr))
    _copy_properties(scene.gpis_render, companion.gpis_render)
    companion.world = scene.world
    shown = set(gpis_objects(scene, renderable)
                + [o for o in scene.objects if o.type == "LIGHT" and renderable(o)])
    for obj in list(companion.collection.objects):
        # no longer GPIS, no longer rendered, or gone from the scene
        if obj.type in ("MESH", "LIGHT") and obj not in shown:
            companion.collection.objects.unlink(obj)
    linked = set(companion.collection.objects)
    for obj in shown:
        if obj not in linked:
            companion.collection.objects.link(obj)
    if scene.camera is not None and scene.camera not in linked:
        companion.collection.objects.link(scene.camera)
    companion.camera = scene.camera
    view_layer = companion.view_layers[0]
    view_layer.use_pass_z = True
    holdouts = bpy.data.collections.get(name + HOLDOUTS_SUFFIX)
    if holdouts is None:
        holdouts = bpy.data.collections.new(name + HOLDOUTS_SUFFIX)
    if holdouts.name not in companion.collection.children:
        companion.collection.children.link(holdouts)
    meshes = {obj for obj in scene.objects
              if obj.type == "MESH" and not obj.gpis.enabled and renderable(obj)}
    for obj in list(holdouts.objects):
        if obj not in meshes:  # GPIS now, or gone from the scene
            holdouts.objects.unlink(obj)
    held = set(holdouts.objects)
    for obj in meshes - held:
        holdouts.objects.link(obj)
    view_layer.layer_collection.children[holdouts.name].holdout = True
    return companion


def hide_meshes(scene, companion_objects=()):
    """Turn the GPIS objects' meshes invisible to the scene's rays (``HIDDEN_RAYS``),
    noting on each which visibilities were on; a mesh whose GPIS is now off
    gets them back. A mesh that the previous release's setup hid carries no
    note: one that is still in the companion scene as a GPIS object
    (``companion_objects``, read before the refresh) with every ray hidden
    gets them all back."""
    for obj in scene.objects:
        if obj.type != "MESH":
            continue
        if obj.gpis.enabled:
            if HIDDEN_BY_SETUP not in obj:
                obj[HIDDEN_BY_SETUP] = [attr for attr in HIDDEN_RAYS if getattr(obj, attr)]
            for attr in HIDDEN_RAYS:
                setattr(obj, attr, False)
        elif HIDDEN_BY_SETUP in obj:
            for attr in obj[HIDDEN_BY_SETUP]:
                setattr(obj, attr, True)
            del obj[HIDDEN_BY_SETUP]
        elif obj in companion_objects and not any(getattr(obj, attr) for attr in HIDDEN_RAYS):
            for attr in HIDDEN_RAYS:
                setattr(obj, attr, True)


def composite_tree(scene, companion):
    """The scene's compositor: where the GPIS hit is nearer than the scene's own
    render, the GPIS image over it (premultiplied, ``gpis + own (1 - alpha)``), else
    the scene's render. A tree that an earlier setup made for the scene is
    rebuilt in place; any other (the user's) stays in the file, unused, with
    a fake user so that saving keeps it.

    Render Layers (scene) and Render Layers (companion) -> Alpha Over (the GPIS
    image over the scene's) and Z Combine (choosing, by the two Depth passes,
    between the scene's render and that Alpha Over) -> the composite output.
    Z Combine's own *Use Alpha* is not used: it weighs the nearer image by its
    alpha once more, which darkens premultiplied edges.
    """
    tree = scene.compositing_node_group
    if tree is not None and (tree.get(COMPOSITE_OF) == scene.name
                             or (COMPOSITE_OF not in tree and tree.name.startswith(TREE_NAME))):
        # made by an earlier setup (by the previous release, unmarked, under its name)
        tree.nodes.clear()
        tree.interface.clear()
    else:
        if tree is not None:
            tree.use_fake_user = True  # no longer used by the scene: kept when the file is saved
        tree = bpy.data.node_groups.new(TREE_NAME, "CompositorNodeTree")
    tree[COMPOSITE_OF] = scene.name
    tree.interface.new_socket(name="Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    nodes, links = tree.nodes, tree.links
    own = nodes.new("CompositorNodeRLayers")
    own.scene = scene
    own.location = (-500, 200)
    gpis = nodes.new("CompositorNodeRLayers")
    gpis.scene = companion
    gpis.location = (-500, -200)
    over = nodes.new("CompositorNodeAlphaOver")
    over.location = (-150, -100)
    links.new(own.outputs["Image"], over.inputs["Background"])
    links.new(gpis.outputs["Image"], over.inputs["Foreground"])
    combine = nodes.new("CompositorNodeZcombine")
    combine.inputs["Use Alpha"].default_value = False
    combine.inputs["Anti-Alias"].default_value = False
    combine.location = (100, 0)
    links.new(own.outputs["Image"], combine.inputs["A"])
    links.new(own.outputs["Depth"], combine.inputs["Depth A"])
    links.new(over.outputs["Image"], combine.inputs["B"])
    links.new(gpis.outputs["Depth"], combine.inputs["Depth B"])
    output = nodes.new("NodeGroupOutput")
    output.location = (350, 0)
    links.new(combine.outputs["Result"], output.inputs["Image"])
    scene.compositing_node_group = tree
    return tree


@bpy.app.handlers.persistent
def follow_frame(scene, depsgraph=None):
    """``frame_change_pre``: a companion scene renders the frame of its scene
    (Blender renders another scene's Render Layers at that scene's own frame)."""
    for other in bpy.data.scenes:
        if other.get(COMPANION_OF) == scene.name and other.frame_current != scene.frame_current:
            other.frame_current = scene.frame_current


def register_extras():
    if follow_frame not in bpy.app.handlers.frame_change_pre:
        bpy.app.handlers.frame_change_pre.append(follow_frame)


def unregister_extras():
    while follow_frame in bpy.app.handlers.frame_change_pre:
        bpy.app.handlers.frame_change_pre.remove(follow_frame)


class GPIS_OT_composite_setup(bpy.types.Operator):
    """Composite the GPIS objects into this scene's render by depth (a companion
    scene rendered by GPIS, a Z Combine compositor tree)"""

    bl_idname = "gpis.composite_setup"
    bl_label = "Set Up GPIS Composite"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        scene = context.scene
        if scene is None or scene.render.engine == ENGINE_ID:
            cls.poll_message_set("Render the scene with another engine (Cycles, EEVEE) first")
            return False
        return True

    def execute(self, context):
        scene = context.scene
        renderable = renderable_objects(context.view_layer, context.evaluated_depsgraph_get())
        objects = gpis_objects(scene, renderable)
        if not objects:
            self.report({"ERROR"}, f"Scene '{scene.name}' has no renderable mesh with GPIS enabled")
            return {"CANCELLED"}
        if scene.camera is None:
            self.report({"ERROR"}, f"Scene '{scene.name}' has no active camera")
            return {"CANCELLED"}
        existing = bpy.data.scenes.get(scene.name + COMPANION_SUFFIX)
        linked = set(existing.collection.objects) if existing is not None else set()
        companion = companion_scene(scene, renderable)
        hide_meshes(scene, linked)
        context.view_layer.use_pass_z = True
        previous = scene.compositing_node_group
        tree = composite_tree(scene, companion)
        replaced = ""
        if previous is not None and previous != tree:
            replaced = (f"; the compositor's node group '{previous.name}' is kept in the file, "
                        "unused (with a fake user)")
        self.report({"INFO"}, f"GPIS: {len(objects)} object(s) rendered in scene "
                              f"'{companion.name}', composited by depth{replaced}")
        return {"FINISHED"}


CLASSES = (GPIS_OT_composite_setup,)
