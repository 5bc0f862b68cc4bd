"""Small scenes for the Blender tests, built with bpy in the current file."""

import bpy
from mathutils import Vector


def add_camera(location=(0.0, -6.0, 0.0), target=(0.0, 0.0, 0.0), lens=50.0,
               resolution=(48, 32), camera_type="PERSP", ortho_scale=4.0):
    """A camera looking at ``target``, made the scene camera."""
    scene = bpy.context.scene
    data = bpy.data.cameras.new("Camera")
    data.type = camera_type
    data.lens = lens
    data.ortho_scale = ortho_scale
    data.clip_start = 0.1
    data.clip_end = 100.0
    camera = bpy.data.objects.new("Camera", data)
    scene.collection.objects.link(camera)
    camera.location = location
    direction = Vector(target) - Vector(location)
    camera.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()
    scene.camera = camera
    bpy.context.view_layer.update()
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    return camera


def add_gpis_uv_sphere(name="Sphere", radius=1.0, location=(0.0, 0.0, 0.0), sigma=0.05,
                       lengthscale=0.2, segments=32, rings=16):
    bpy.ops.mesh.primitive_uv_sphere_add(radius=radius, location=location,
                                         segments=segments, ring_count=rings)
    obj = bpy.context.active_object
    obj.name = name
    obj.gpis.enabled = True
    obj.gpis.sigma = sigma
    obj.gpis.lengthscale = lengthscale
    return obj


def add_gpis_torus(name="Torus", location=(0.0, 0.0, 0.0), rotation=(0.0, 0.0, 0.0),
                   scale=(1.0, 1.0, 1.0), sigma=0.05, lengthscale=0.2, major_segments=32,
                   minor_segments=12, minor_radius=0.35):
    bpy.ops.mesh.primitive_torus_add(major_radius=1.0, minor_radius=minor_radius,
                                     major_segments=major_segments, minor_segments=minor_segments,
                                     location=location, rotation=rotation)
    obj = bpy.context.active_object
    obj.name = name
    obj.scale = scale
    bpy.context.view_layer.update()  # matrix_world follows the new scale
    obj.gpis.enabled = True
    obj.gpis.sigma = sigma
    obj.gpis.lengthscale = lengthscale
    return obj


def set_render(samples=2, passes=("Alpha", "Depth", "Normal"), output_path="", seed=0,
               sdf_resolution=48, method="ADAPTIVE"):
    settings = bpy.context.scene.gpis_render
    settings.samples = samples
    settings.seed = seed
    settings.method = method
    settings.sdf_resolution = sdf_resolution
    settings.output_path = output_path
    for name in ("Alpha", "Depth", "Normal", "Position", "Samples"):
        setattr(settings, "pass_" + name.lower(), name in passes)
    return settings
