"""Time the example scene: scene reading, SDF preparation and marching.

Run from the repository root with the virtual environment's Python::

    .venv/bin/python -m operators.bench [--blend examples/example.blend] [--size 512]
        [--samples 16] [--methods adaptive,uniform]

The scene is rendered at ``size x size`` pixels (100 %) with the Alpha,
Depth and Normal passes, once per method, through the same code the render
operator runs (``render_job.read_job``, ``RenderJob.build_fields``,
``render_passes``), and one table row is printed per method.
"""

import argparse
import os
import shutil
import sys
import time

from . import cli

DEFAULT_BLEND = os.path.join("examples", "example.blend")
PASSES = ("Alpha", "Depth", "Normal")


def _row(cells, widths):
    return "| " + " | ".join(str(c).rjust(w) for c, w in zip(cells, widths)) + " |"


def run(args):
    blend = os.path.abspath(args.blend)
    if not os.path.isfile(blend):
        print(f"error: {args.blend}: no such file (run scripts/setup.sh first)", file=sys.stderr)
        return 1
    bpy, user_resources = cli.start_blender()
    try:
        render_job = cli.extension_module("operators.render_job")
        render = cli.extension_module("gpis_addon.render")
        with cli.blender_log_silenced():
            bpy.ops.wm.open_mainfile(filepath=blend)
        scene = bpy.context.scene
        scene.render.resolution_x = scene.render.resolution_y = args.size
        scene.render.resolution_percentage = 100
        settings = scene.gpis_render
        settings.samples = args.samples
        for name, prop in cli.extension_module("operators.properties").PASS_PROPERTIES:
            setattr(settings, prop, name in PASSES)
        settings.output_path = ""

        header = ("method", "setting", "read s", "SDF s", "march s", "total s",
                  "GP samples/ray", "hit rays")
        rows = []
        for method in args.methods:
            settings.method = method.upper()
            start = time.perf_counter()
            job = render_job.read_job(bpy.context)
            read_done = time.perf_counter()
            fields = job.build_fields()
            sdf_done = time.perf_counter()
            result = render.render_passes(fields, job.camera, **job.options.as_kwargs())
            march_done = time.perf_counter()
            stats = result.stats
            setting = (f"eta={job.options.eta:g}" if method == "adaptive"
                       else f"N={job.options.n_steps}")
            rows.append((method, setting, f"{read_done - start:.2f}",
                         f"{sdf_done - read_done:.2f}", f"{march_done - sdf_done:.1f}",
                         f"{march_done - start:.1f}",
                         f"{stats['gp_samples'] / max(stats['rays'], 1):.1f}",
                         f"{stats['hits'] / max(stats['rays'], 1):.1%}"))
        widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
        print(f"{args.blend}: {args.size} x {args.size}, {args.samples} samples per pixel, "
              f"passes {', '.join(PASSES)}, SDF resolution {settings.sdf_resolution}")
        print(_row(header, widths))
        print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
        for r in rows:
            print(_row(r, widths))
        return 0
    finally:
        shutil.rmtree(user_resources, ignore_errors=True)


def _methods(text):
    names = [m.strip() for m in text.split(",") if m.strip()]
    if not names or any(m not in ("adaptive", "uniform") for m in names):
        raise argparse.ArgumentTypeError(f"expected adaptive and/or uniform, got {text!r}")
    return names


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m operators.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--blend", default=DEFAULT_BLEND, help="scene to time")
    parser.add_argument("--size", type=cli.int_at_least(1), default=512, help="image size in pixels")
    parser.add_argument("--samples", type=cli.int_at_least(1), default=16, help="samples per pixel")
    parser.add_argument("--methods", type=_methods, default=["adaptive", "uniform"],
                        help="comma-separated methods to time")
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
