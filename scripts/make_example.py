"""Build ``examples/example.blend``: a GPIS Suzanne seen by a camera.

The mesh is Blender's Suzanne with a Subdivision Surface and a voxel Remesh
modifier (the remesh closes the eyes and makes it one watertight surface, so
its signed distance is well defined); the GPIS prior is a squared exponential
kernel around its signed distance.  A sun light makes the same file render
with Cycles or EEVEE for comparison.

Run with the virtual environment's Python from the repository root::

    .venv/bin/python scripts/make_example.py [--out examples/example.blend]
"""

import argparse
import math
import os
import shutil
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO_ROOT)

from operators import cli, source_extension  # noqa: E402

DEFAULT_OUT = os.path.join(REPO_ROOT, "examples", "example.blend")


def build_scene(bpy):
    """Fill the current (empty) file with the example scene; returns the scene."""
    from mathutils import Vector

    scene = bpy.context.scene
    scene.render.resolution_x = 512
    scene.render.resolution_y = 512
    scene.render.resolution_percentage = 50

    bpy.ops.mesh.primitive_monkey_add(size=2.0, location=(0.0, 0.0, 0.0), rotation=(0.0, 0.0, 0.0))
    suzanne = bpy.context.active_object
    suzanne.name = "Suzanne"
    subdivision = suzanne.modifiers.new("Subdivision", "SUBSURF")
    subdivision.levels = 1
    subdivision.render_levels = 1
    remesh = suzanne.modifiers.new("Remesh", "REMESH")
    remesh.mode = "VOXEL"
    remesh.voxel_size = 0.04
    bpy.ops.object.shade_smooth()

    gpis = suzanne.gpis
    gpis.enabled = True
    gpis.kernel = "SQUARED_EXPONENTIAL"
    gpis.sigma = 0.05
    gpis.lengthscale = 0.1
    gpis.mean_scale = 1.0
    gpis.mean_offset = 0.0
    gpis.color = (0.8, 0.45, 0.25)

    camera_data = bpy.data.cameras.new("Camera")
    camera_data.lens = 50.0
    camera_data.clip_start = 0.1
    camera_data.clip_end = 100.0
    camera = bpy.data.objects.new("Camera", camera_data)
    scene.collection.objects.link(camera)
    camera.location = (1.3, -4.4, 0.7)
    direction = Vector((0.0, 0.0, 0.0)) - camera.location
    camera.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()
    scene.camera = camera

    sun_data = bpy.data.lights.new("Sun", "SUN")
    sun_data.energy = 3.0
    sun = bpy.data.objects.new("Sun", sun_data)
    sun.rotation_euler = (math.radians(40.0), 0.0, math.radians(30.0))
    scene.collection.objects.link(sun)

    settings = scene.gpis_render
    settings.method = "ADAPTIVE"
    settings.samples = 16
    settings.seed = 0
    settings.output_path = "//../renders/example.exr"
    return scene


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=DEFAULT_OUT, help="where to save the .blend")
    args = parser.parse_args(argv)

    user_resources = source_extension.use_private_user_resources()
    try:
        import bpy

        source_extension.enable_from_source()
        bpy.ops.wm.read_homefile(use_empty=True)
        build_scene(bpy)
        out = os.path.abspath(args.out)
        os.makedirs(os.path.dirname(out), exist_ok=True)
        with cli.blender_log_silenced():
            bpy.ops.wm.save_as_mainfile(filepath=out, compress=True)
        print(f"wrote {os.path.relpath(out)}")
    finally:
        shutil.rmtree(user_resources, ignore_errors=True)


if __name__ == "__main__":
    main()
