"""Render the GPIS passes of a .blend file from the command line.

Run from the repository root with the virtual environment's Python::

    .venv/bin/python -m operators.cli render scene.blend --out frame.exr [--samples 64] ...
    .venv/bin/python -m operators.cli render scene.blend --out frames/f_####.exr --frames 1:48
    .venv/bin/python -m operators.cli render scene.blend --samples 256 --sample-range 64:128 \
        --out part.exr
    .venv/bin/python -m operators.cli merge part*.exr --out frame.exr

Blender (the ``bpy`` module) starts with a private, temporary user folder;
the extension is enabled from this source tree through a local extension
repository, the file is opened, the options given override the scene's GPIS
render settings, and ``bpy.ops.gpis.render_passes`` renders and writes the
multilayer OpenEXR file.  One line is printed: size, samples, time, output.
The exit status is 1 when the operator reports an error.

``--frame N`` and ``--frames A:B`` (inclusive) render those frames as the
GPIS render engine does: the scene is evaluated at each frame and the seed
is the frame's (``operators.engine_job.frame_seed``), so frame ``N`` equals the
engine's render of it.  The ``#`` characters of ``--out`` become the frame
number, zero-padded to their count (the scene's current frame without
``--frame``, as F12 names its file); a range needs them.  One line is
printed per frame.  ``--scene NAME`` renders that scene; by default the one
active when the file was saved.

With ``--sample-range START:STOP`` only samples START to STOP - 1 of the
render are taken (``gpis_addon.render.passes.render_passes(sample_range=...)``)
and the file written is a render part: its passes and the exact sums of its
samples (``gpis_addon.render.parts``). ``merge`` adds parts covering all
samples into the frame, the same passes bit for bit as one run; it needs
neither Blender nor the .blend file.

With ``--scheduler tcp://host:8786`` (or the path of a Dask scheduler file)
the SDF grids and the render run on that Dask cluster (the ``distributed``
package is needed here only); the passes are those of a local render.
Ctrl-C cancels the cluster's pieces.
"""

import argparse
import contextlib
import importlib
import io
import os
import shutil
import struct
import sys
import time

from gpis_addon import workers
from gpis_addon.validation import int_at_least
from gpis_addon.render.film import PASSES as PASS_NAMES

from . import source_extension


# Blender's integer settings hold 32-bit values; its resolutions are 4 to 65536
# pixels, its percentage at most 32767 and its threads at most 1024 (values
# beyond would be clamped without a word, so they are refused).
MAX_BLENDER_INT = 2**31 - 1
MIN_RESOLUTION, MAX_RESOLUTION = 4, 65536
MAX_PERCENTAGE = 32767
MAX_PROCESSES = 1024


def _open_unit(text):
    value = float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must lie strictly between 0 and 1, got {text}")
    # Blender keeps the setting as a 32-bit float: 1e-300 would become 0.
    stored = struct.unpack("f", struct.pack("f", value))[0]
    if not 0.0 < stored < 1.0:
        raise argparse.ArgumentTypeError(f"must lie strictly between 0 and 1 as a 32-bit float "
                                         f"(Blender's settings), got {text} (stored as {stored:g})")
    return value


def _passes(text):
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    unknown = [name for name in names if name not in PASS_NAMES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated list of {', '.join(PASS_NAMES)}, got {text!r}")
    return names


def _resolution(text):
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (MIN_RESOLUTION <= width <= MAX_RESOLUTION and MIN_RESOLUTION <= height <= MAX_RESOLUTION):
        raise argparse.ArgumentTypeError(f"expected sizes of {MIN_RESOLUTION} to {MAX_RESOLUTION} "
                                         f"pixels (Blender's range), got {text!r}")
    return width, height


def _frame_range(text):
    try:
        first, last = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FIRST:LAST, got {text!r}") from None
    if last < first:
        raise argparse.ArgumentTypeError(f"the last frame comes before the first in {text!r}")
    return range(first, last + 1)


def frame_output(path, frame):
    """``path`` with its last run of ``#`` replaced by ``frame``, zero-padded to its length
    (as Blender numbers its output files); unchanged without ``#``."""
    end = path.rfind("#")
    if end < 0:
        return path
    start = end
    while start > 0 and path[start - 1] == "#":
        start -= 1
    return f"{path[:start]}{frame:0{end + 1 - start}d}{path[end + 1:]}"


# Seconds to wait for the Dask scheduler to answer.
SCHEDULER_TIMEOUT = 30


def _sample_range(text):
    try:
        start, stop = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP, got {text!r}") from None
    if not 0 <= start < stop:
        raise argparse.ArgumentTypeError(f"expected 0 <= START < STOP, got {text!r}")
    return start, stop


def add_render_overrides(parser):
    """Options overriding ``Scene.gpis_render`` and the render size."""
    parser.add_argument("--samples", type=int_at_least(1), help="samples per pixel")
    parser.add_argument("--method", choices=("adaptive", "uniform"), help="marching method")
    parser.add_argument("--eta", type=_open_unit, help="adaptive step failure probability, in (0, 1)")
    parser.add_argument("--n-steps", type=int_at_least(2), help="uniform: points per segment")
    parser.add_argument("--n-max", type=int_at_least(0),
                        help="conditioning window: each value is conditioned on this many "
                             "previous values of its ray (0 = the default window, 8 to 11 values)")
    parser.add_argument("--seed", type=int_at_least(0, MAX_BLENDER_INT), help="random seed")
    parser.add_argument("--passes", type=_passes,
                        help=f"comma-separated passes among {', '.join(PASS_NAMES)}")
    parser.add_argument("--resolution", type=_resolution,
                        help="render size, WIDTHxHEIGHT, before the scene's resolution percentage "
                             "(see --percentage)")
    parser.add_argument("--percentage", type=int_at_least(1, MAX_PERCENTAGE),
                        help="resolution percentage")
    parser.add_argument("--sdf-resolution", type=int_at_least(24),
                        help="mesh signed distance grid resolution")
    parser.add_argument("--processes", type=int_at_least(1, MAX_PROCESSES),
                        help="worker processes (default: the scene's Performance > Threads)")


def apply_render_overrides(scene, args):
    settings = scene.gpis_render
    for option, prop in (("samples", "samples"), ("eta", "eta"), ("n_steps", "n_steps"),
                         ("n_max", "n_max"), ("seed", "seed"),
                         ("sdf_resolution", "sdf_resolution")):
        value = getattr(args, option)
        if value is None:
            continue
        flag = f"--{option.replace('_', '-')}"
        try:
            setattr(settings, prop, value)
        except (TypeError, ValueError):  # beyond what the setting's type holds
            raise SystemExit(f"error: {flag} {value}: more than Blender's setting can hold") from None
        if isinstance(value, int) and getattr(settings, prop) != value:  # clamped to the setting's range
            rna = settings.bl_rna.properties[prop]
            raise SystemExit(f"error: {flag} {value}: outside the setting's range "
                             f"{rna.hard_min} to {rna.hard_max}")
    if args.method is not None:
        settings.method = args.method.upper()
    if args.passes is not None:
        for name, prop in extension_module("operators.properties").PASS_PROPERTIES:
            setattr(settings, prop, name in args.passes)
    if args.resolution is not None:
        scene.render.resolution_x, scene.render.resolution_y = args.resolution
    if args.percentage is not None:
        scene.render.resolution_percentage = args.percentage
    if args.processes is not None:
        use_processes(scene, args.processes)


def use_processes(scene, processes):
    """Run the scene's jobs in ``processes`` worker processes (Performance > Threads, Fixed)."""
    scene.render.threads_mode = "FIXED"
    scene.render.threads = processes


@contextlib.contextmanager
def blender_log_silenced(enabled=True):
    """Send standard output (Blender's log lines and reports) to the null device."""
    if not enabled:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def start_blender():
    """Import ``bpy`` with private user resources and enable the extension from source.

    Returns ``(bpy, user_resources_folder)``; remove the folder when done.
    """
    user_resources = source_extension.use_private_user_resources()
    import bpy

    source_extension.enable_from_source()
    return bpy, user_resources


def extension_module(name):
    """A submodule of the enabled extension, e.g. ``extension_module("gpis_addon.render.exr")``."""
    return importlib.import_module(f"{source_extension.MODULE_NAME}.{name}")


def output_file(path, blend=None):
    """The absolute path of the OpenEXR file ``--out`` names (``.exr`` added to a
    name without it, as the render operator does; ``//`` is the folder of the
    ``blend`` file, as in Blender), or None after an error line when it names
    no file: empty, or a folder."""
    if not path.strip():
        print("error: --out is empty; give the OpenEXR file to write", file=sys.stderr)
        return None
    if path.startswith("//"):
        if blend is None:
            print(f"error: --out {path}: // is the folder of a .blend file, and merge has none",
                  file=sys.stderr)
            return None
        path = os.path.join(os.path.dirname(blend), path[2:])
    if path.endswith(("/", os.sep)) or os.path.isdir(path):
        print(f"error: --out {path}: is a folder; give the OpenEXR file to write in it "
              "(e.g. frame.exr)", file=sys.stderr)
        return None
    out = os.path.abspath(path)
    return out if out.lower().endswith(".exr") else out + ".exr"


def render(args):
    blend = os.path.abspath(args.blend)
    if not os.path.isfile(blend):
        print(f"error: {args.blend}: no such file", file=sys.stderr)
        return 1
    out = output_file(args.out, blend)
    if out is None:
        return 1
    frames = [args.frame] if args.frame is not None else args.frames
    client = dask_client(args.scheduler) if args.scheduler is not None else None
    bpy, user_resources = start_blender()
    try:
        try:
            with blender_log_silenced(not args.verbose):
                bpy.ops.wm.open_mainfile(filepath=blend)
        except RuntimeError as exc:  # not a .blend file, or a damaged one
            print(f"error: {args.blend}: {str(exc).removeprefix('Error: ').strip()}", file=sys.stderr)
            return 1
        if args.scene is not None:
            chosen = bpy.data.scenes.get(args.scene)
            if chosen is None:
                names = ", ".join(repr(s.name) for s in bpy.data.scenes)
                print(f"error: --scene {args.scene}: {args.blend} has no such scene (it has {names})",
                      file=sys.stderr)
                return 1
            bpy.context.window.scene = chosen
        scene = bpy.context.scene
        apply_render_overrides(scene, args)
        if frames is None:  # the scene's current frame, whose number fills any # as F12 does
            return render_frame(bpy, args, scene, frame_output(out, scene.frame_current),
                                args.blend, client)
        frame_seed = extension_module("operators.engine_job").frame_seed
        seed = scene.gpis_render.seed
        for frame in frames:
            scene.frame_set(frame)
            scene.gpis_render.seed = frame_seed(seed, frame)
            status = render_frame(bpy, args, scene, frame_output(out, frame),
                                  f"{args.blend} frame {frame}", client)
            if status:
                return status
        return 0
    finally:
        if client is not None:
            client.close()
        shutil.rmtree(user_resources, ignore_errors=True)


def render_frame(bpy, args, scene, out, label, client=None):
    """Render the scene's current frame into ``out``; print one line, return the exit status.

    A sample range or a Dask ``client`` renders here (``render_in_process``),
    otherwise the render operator does."""
    scene.gpis_render.output_path = out
    start = time.perf_counter()
    if args.sample_range is not None or client is not None:
        with blender_log_silenced(not args.verbose):
            result = render_in_process(bpy, args, out, client)
        if result is None:
            return 1
    else:
        try:
            # Blender prints an operator's Python traceback before handing it back
            # as this RuntimeError, whose text holds it: one error line is enough.
            with blender_log_silenced(not args.verbose), contextlib.redirect_stderr(io.StringIO()):
                bpy.ops.gpis.render_passes()
        except RuntimeError as exc:
            if "KeyboardInterrupt" in str(exc):  # Ctrl-C, which Blender hands back as an error
                raise KeyboardInterrupt from None
            print(f"error: {str(exc).removeprefix('Error: ').strip()}", file=sys.stderr)
            return 1
    elapsed = time.perf_counter() - start
    attributes = extension_module("gpis_addon.render.exr").read_exr_attributes(out)
    settings = scene.gpis_render
    width = scene.render.resolution_x * scene.render.resolution_percentage // 100
    height = scene.render.resolution_y * scene.render.resolution_percentage // 100
    which = (f" (samples {args.sample_range[0]} to {args.sample_range[1] - 1} of "
             f"{settings.samples})" if args.sample_range is not None else "")
    print(f"{label}: {width}x{height}, {attributes['gpis/samples']} samples per pixel{which}, "
          f"{settings.method.lower()}, {elapsed:.1f} s -> {os.path.relpath(out)}")
    return 0


def dask_client(address):
    """A ``distributed.Client`` of the scheduler at ``address`` (an address or a
    scheduler file); SystemExit with a message when it cannot be had."""
    try:
        return workers.connect_scheduler(address, SCHEDULER_TIMEOUT)
    except workers.SchedulerError as exc:
        raise SystemExit(f"error: {exc}") from None


def _progress_bar():
    """A progress callback drawing a bar on standard error when it is a terminal, else None."""
    if not sys.stderr.isatty():
        return None

    def show(fraction):
        filled = int(40 * fraction)
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (40 - filled)}] {100 * fraction:5.1f}%")
        if fraction >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()
        return True
    return show


def render_in_process(bpy, args, out, executor=None):
    """Render the scene here (on ``executor`` if given) into ``out``: a part
    file with ``args.sample_range``, else the frame. None on a scene error."""
    render_job = extension_module("operators.render_job")
    scene_reading = extension_module("operators.scene_reading")
    render_operator = extension_module("operators.render_operator")
    try:
        job = render_job.read_job(bpy.context)
        job.executor = executor
        options = {} if args.sample_range is None else {"sample_range": args.sample_range}
        result = job.run(progress=_progress_bar(), **options)
    except scene_reading.SceneError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None
    os.makedirs(os.path.dirname(out), exist_ok=True)
    attributes = render_operator.exr_attributes(job, result)
    if args.sample_range is not None:
        parts = extension_module("gpis_addon.render.parts")
        parts.write_part(out, result.passes, result.sums, attributes=attributes)
    else:
        exr = extension_module("gpis_addon.render.exr")
        exr.write_multilayer_exr(out, result.passes, attributes=attributes)
    return result


def build_parser():
    parser = argparse.ArgumentParser(prog="python -m operators.cli",
                                     description="Render GPIS passes with the bpy module.")
    commands = parser.add_subparsers(dest="command", required=True)
    render_parser = commands.add_parser("render", help="render a .blend file's GPIS passes")
    render_parser.add_argument("blend", help="the .blend file")
    render_parser.add_argument("--out", required=True, help="the multilayer OpenEXR file to write")
    render_parser.add_argument("--scene", help="the scene to render (default: the one active "
                                               "when the file was saved)")
    render_parser.add_argument("--verbose", action="store_true",
                               help="show Blender's own log lines and the operator's report")
    frames = render_parser.add_mutually_exclusive_group()
    frames.add_argument("--frame", type=int,
                        help="render this frame, with the seed the GPIS engine gives it")
    frames.add_argument("--frames", type=_frame_range, metavar="FIRST:LAST",
                        help="render these frames (inclusive) into --out, whose # become "
                             "the frame number")
    add_render_overrides(render_parser)
    render_parser.add_argument("--sample-range", type=_sample_range, metavar="START:STOP",
                               help="render samples START to STOP-1 of --samples only, into a "
                                    "part file for 'merge'")
    render_parser.add_argument("--scheduler", metavar="ADDRESS",
                               help="run on the Dask cluster of this scheduler "
                                    "(tcp://host:8786, or a scheduler file)")
    merge_parser = commands.add_parser(
        "merge", help="add render parts (render --sample-range) into the full frame")
    merge_parser.add_argument("parts", nargs="+", help="the part files (OpenEXR)")
    merge_parser.add_argument("--out", required=True, help="the multilayer OpenEXR file to write")
    return parser


def merge(args):
    """Merge the part files ``args.parts`` into ``args.out``; 1 when they do not make a frame."""
    from gpis_addon.render.exr import write_multilayer_exr
    from gpis_addon.render.parts import PartError, merge_parts

    missing = [p for p in args.parts if not os.path.isfile(p)]
    if missing:
        print(f"error: {missing[0]}: no such file", file=sys.stderr)
        return 1
    start = time.perf_counter()
    try:
        passes, attributes = merge_parts(args.parts)
    except PartError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    out = output_file(args.out)
    if out is None:
        return 1
    try:
        os.makedirs(os.path.dirname(out), exist_ok=True)
        write_multilayer_exr(out, passes, attributes=attributes)
    except (OSError, RuntimeError) as exc:  # RuntimeError: OpenEXR could not write it
        print(f"error: {args.out}: cannot be written ({exc})", file=sys.stderr)
        return 1
    height, width = next(iter(passes.values())).shape[:2]
    print(f"{len(args.parts)} parts: {width}x{height}, {attributes['gpis/samples']} samples per "
          f"pixel, {time.perf_counter() - start:.1f} s -> {os.path.relpath(out)}")
    return 0


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "merge":
        return merge(args)
    if args.frames is not None and len(args.frames) > 1 and "#" not in args.out:
        parser.error("--frames needs # in --out for the frame number (e.g. frame_####.exr)")
    try:
        return render(args)
    except KeyboardInterrupt:  # Ctrl-C, wherever it comes
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
