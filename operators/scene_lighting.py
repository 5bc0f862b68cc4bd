"""Read the scene's lights and world for the Combined pass, as Cycles defines them.

Runs on the main thread like ``scene_reading`` and returns plain values:
``gpis_addon.render.lights`` lights, the world's constant radiance and the
``gpis_addon.render.integrator.Shading`` of a render. What each Blender setting
becomes, as measured against Cycles (see ``gpis_addon.render.lights``):

- every light: ``color * energy * 2^exposure``, the colour times the
  blackbody colour when *Use Temperature* is on;
- sun: direction = the object's local +Z, *Angle* its angular diameter;
- point and spot: position, *Radius* (``shadow_soft_size``) and *Soft
  Falloff*; a spot's axis is the local -Z, with *Spot Size* and *Blend*;
- area: the object's matrix (scale included), *Shape*, *Size*, *Size Y*;
- with *Normalize* off, the power of an area light is multiplied by its
  area and that of a point or spot light of radius ``r`` by ``4 pi r^2``,
  as Cycles does;
- portals emit nothing and are skipped.

What cannot be honoured is refused with a ``SceneError`` naming the light
(light node trees, an area *Spread* below 180 degrees, negative power)
or the world (anything but a constant Background or Emission colour).
Lights hidden from rendering or outside the view layer are skipped; the
world is black when the scene has none.
"""

import math

import numpy as np

from ..gpis_addon.render.integrator import Shading
from ..gpis_addon.render.lights import AreaLight, PointLight, SpotLight, SunLight
from ..gpis_addon.validation import ArgumentError
from .properties import MEMORY_MODELS
from .scene_reading import SceneError, renderable_objects

WORLD_SHADERS = ("BACKGROUND", "EMISSION")


def _light_color(light):
    color = np.array(light.color, dtype=np.float64)
    if light.use_temperature:
        color = color * np.array(light.temperature_color, dtype=np.float64)
    return color


# Blender stores angles as float32: the top of a 180 degree slider is
# float32(pi), a little above pi.
_FLOAT32_PI = float(np.float32(math.pi))


def _angle_up_to_pi(value):
    """An angle property in radians, with float32(pi) (the slider's 180 degrees) read as pi."""
    value = float(value)
    return math.pi if math.pi < value <= _FLOAT32_PI else value


def _read_light(obj, light, matrix):
    owner = f"Light '{obj.name}'"
    if light.use_nodes:
        raise SceneError(f"{owner}: light node trees are not supported by the GPIS Combined "
                         "pass (turn off Use Nodes)")
    power = float(light.energy) * 2.0 ** float(light.exposure)
    if not (math.isfinite(power) and power >= 0.0):
        raise SceneError(f"{owner}: the power must be a non-negative number, got {power!r}")
    color = _light_color(light)
    position = matrix[:3, 3]
    if light.type == "SUN":
        return SunLight(matrix[:3, 2], power, color, angle=_angle_up_to_pi(light.angle))
    if light.type == "AREA":
        if light.spread < math.pi - 1e-6:
            raise SceneError(f"{owner}: an area light's Spread below 180 degrees is not "
                             "supported by the GPIS Combined pass")
        area = AreaLight(matrix, power, color, shape=light.shape, size=float(light.size),
                         size_y=float(light.size_y))
        if not light.normalize:
            area = AreaLight(matrix, power * area.area, color, shape=light.shape,
                             size=float(light.size), size_y=float(light.size_y))
        return area
    radius = float(light.shadow_soft_size)
    if not light.normalize and radius > 0.0:
        power *= 4.0 * math.pi * radius * radius
    soft = bool(light.use_soft_falloff)
    if light.type == "POINT":
        return PointLight(position, power, color, radius=radius, soft_falloff=soft)
    if light.type == "SPOT":
        return SpotLight(position, -matrix[:3, 2], power, color, radius=radius,
                         spot_size=_angle_up_to_pi(light.spot_size), spot_blend=float(light.spot_blend),
                         soft_falloff=soft)
    raise SceneError(f"{owner}: unknown light type {light.type!r}")


def read_lights(scene, view_layer, depsgraph):
    """The scene's renderable lights as ``gpis_addon.render.lights`` lights (portals skipped)."""
    lights = []
    renderable = renderable_objects(view_layer, depsgraph)
    for obj in scene.objects:
        if obj.type != "LIGHT" or not renderable(obj):
            continue
        evaluated = obj.evaluated_get(depsgraph)
        light = evaluated.data
        # Cycles' own settings are read on the original: the evaluated copy
        # does not always follow them.
        if light.type == "AREA" and obj.data.cycles.is_portal:
            continue
        try:
            lights.append(_read_light(obj, light, np.array(evaluated.matrix_world, dtype=np.float64)))
        except ArgumentError as exc:
            raise SceneError(f"Light '{obj.name}': {exc}") from None
    return lights


def _input_value(world, node, name):
    socket = node.inputs[name]
    if socket.is_linked:
        raise SceneError(f"World '{world.name}': the {node.name} node's {name} is driven by other "
                         "nodes; the GPIS Combined pass only supports a constant world colour")
    return socket.default_value


def read_world(scene):
    """Constant radiance (3,) of the scene's world: Background colour x strength."""
    world = scene.world
    if world is None:
        return np.zeros(3)
    tree = world.node_tree
    if tree is None:
        return np.array(world.color, dtype=np.float64)
    outputs = [n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputWorld"]
    active = [n for n in outputs if n.is_active_output] or outputs
    if not active or not active[0].inputs["Surface"].is_linked:
        return np.zeros(3)
    node = active[0].inputs["Surface"].links[0].from_node
    if node.type not in WORLD_SHADERS:
        raise SceneError(f"World '{world.name}': the GPIS Combined pass only supports a constant "
                         f"Background colour, the world's surface is a {node.name} node")
    color = np.array(_input_value(world, node, "Color")[:3], dtype=np.float64)
    strength = float(_input_value(world, node, "Strength"))
    radiance = color * strength
    if not (np.all(np.isfinite(radiance)) and np.all(radiance >= 0.0)):
        raise SceneError(f"World '{world.name}': the background must be a non-negative colour, "
                         f"got {radiance.tolist()}")
    return radiance


def read_shading(scene, view_layer, depsgraph, objects):
    """The ``Shading`` of the Combined pass: object materials, lights, world, settings."""
    settings = scene.gpis_render
    max_bounces = int(settings.max_bounces)
    if max_bounces < 0:
        raise SceneError(f"GPIS render settings: Max Bounces must be >= 0, got {max_bounces}")
    return Shading(materials=[obj.material for obj in objects],
                   lights=read_lights(scene, view_layer, depsgraph), world=read_world(scene),
                   max_bounces=max_bounces, memory_model=MEMORY_MODELS[settings.memory_model])
