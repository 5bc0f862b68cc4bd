"""Render ``examples/example.blend`` with the GPIS engine (F12) and save the README figure.

The figure shows, left to right: the compositor's output (the Render Layers
node's Image, alpha-over a grey background, written by a File Output node),
and the Render Result's Depth and Normal passes as the Image Editor shows
them (Depth mapped from its nearest to its farthest hit, Normal as
``0.5 + 0.5 n``).  Everything is read back from files Blender wrote.

Run with the virtual environment's Python from the repository root::

    .venv/bin/python scripts/f12_figure.py [--size 128] [--samples 8] [--out docs/f12/f12.png]
"""

import argparse
import os
import shutil
import struct
import sys
import tempfile
import time
import zlib

import numpy as np

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO_ROOT)

from operators import cli  # noqa: E402

BACKGROUND = (0.18, 0.18, 0.18, 1.0)
GAP = 4


def read_exr(path):
    """Pass name -> float32 (H, W, C), row 0 at the top, of a multilayer EXR."""
    import OpenEXR

    passes = {}
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        for part in exr.parts:
            for name, channel in part.channels.items():
                pieces = name.split(".")
                pass_name = pieces[1] if len(pieces) == 3 else pieces[0]
                passes.setdefault(pass_name, {})[pieces[-1]] = np.array(channel.pixels)
    order = "RGBAXYZV"
    return {name: np.stack([c[k] for k in sorted(c, key=order.index)], axis=-1)
            for name, c in passes.items()}


def srgb(linear):
    """Linear values in [0, 1] encoded with the sRGB transfer function."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def write_png(path, rgb):
    """An 8-bit RGB PNG of ``rgb`` (H, W, 3) in [0, 1], row 0 at the top."""
    data = np.round(np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)
    raw = b"".join(b"\x00" + row.tobytes() for row in data)

    def chunk(kind, body):
        return (struct.pack(">I", len(body)) + kind + body
                + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF))

    h, w, _ = data.shape
    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    with open(path, "wb") as f:
        f.write(png)


def set_up(bpy, size, samples, folder):
    scene = bpy.context.scene
    scene.render.engine = "GPIS"
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    settings = scene.gpis_render
    settings.samples = samples
    settings.pass_combined = True
    settings.max_bounces = 1
    settings.sdf_resolution = 96
    cli.use_processes(scene, 1)  # the machine is shared
    layer = bpy.context.view_layer
    layer.use_pass_z = layer.use_pass_normal = True
    scene.render.image_settings.media_type = "MULTI_LAYER_IMAGE"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = os.path.join(folder, "render_result.exr")

    tree = bpy.data.node_groups.new("Compositing", "CompositorNodeTree")
    scene.compositing_node_group = tree
    layers = tree.nodes.new("CompositorNodeRLayers")
    over = tree.nodes.new("CompositorNodeAlphaOver")
    over.inputs["Background"].default_value = BACKGROUND
    tree.links.new(layers.outputs["Image"], over.inputs["Foreground"])
    output = tree.nodes.new("CompositorNodeOutputFile")
    output.directory = folder
    output.file_name = "composited"
    output.format.media_type = "MULTI_LAYER_IMAGE"
    output.format.color_depth = "32"
    output.file_output_items.new("RGBA", "Image")
    tree.links.new(over.outputs["Image"], output.inputs["Image"])
    return scene


def figure(folder):
    result = read_exr(os.path.join(folder, "render_result.exr"))
    composited = read_exr(os.path.join(folder, "composited.exr"))["Image"][..., :3]
    alpha = result["Combined"][..., 3]
    hit = alpha > 0
    depth = result["Depth"][..., 0]
    near, far = depth[hit].min(), depth[hit].max()
    shade = np.where(hit, 1.0 - 0.85 * (depth - near) / max(far - near, 1e-12), 0.0)
    depth_rgb = np.repeat(shade[..., None], 3, axis=2)
    normal_rgb = np.where(hit[..., None], 0.5 + 0.5 * result["Normal"], 0.0)
    panels = [srgb(composited), depth_rgb, normal_rgb]
    h = panels[0].shape[0]
    gap = np.ones((h, GAP, 3))
    return np.concatenate([p if k == 0 else np.concatenate([gap, p], axis=1)
                           for k, p in enumerate(panels)], axis=1)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=128, help="image width and height")
    parser.add_argument("--samples", type=int, default=8, help="samples per pixel")
    parser.add_argument("--out", default=os.path.join(REPO_ROOT, "docs", "f12", "f12.png"))
    args = parser.parse_args(argv)
    bpy, user_resources = cli.start_blender()
    folder = tempfile.mkdtemp(prefix="gpis_f12_")
    try:
        with cli.blender_log_silenced():
            bpy.ops.wm.open_mainfile(filepath=os.path.join(REPO_ROOT, "examples", "example.blend"))
        set_up(bpy, args.size, args.samples, folder)
        start, cpu = time.perf_counter(), time.process_time()
        with cli.blender_log_silenced():
            bpy.ops.render.render(write_still=True)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
        out = os.path.abspath(args.out)
        os.makedirs(os.path.dirname(out), exist_ok=True)
        write_png(out, figure(folder))
        print(f"{args.size}x{args.size}, {args.samples} samples: {wall:.1f} s wall, "
              f"{cpu:.1f} s CPU in this process -> {os.path.relpath(out)}")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        shutil.rmtree(user_resources, ignore_errors=True)


if __name__ == "__main__":
    main()
