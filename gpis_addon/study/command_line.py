"""``python -m gpis_addon.study``: the error study on a built-in scene, from a shell."""

import argparse
import os
import re
import sys
import time

from .. import validation
from ..folders import FolderError, prepare_folder, remove_created
from .outputs import summary_text, write_outputs
from .run import CLOCKS, REFERENCE_METHODS, StudyOptions, run_study
from .scenes import SCENES


def _numbers(kind):
    def parse(text):
        try:
            return tuple(kind(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") \
                from None
    return parse


def build_parser():
    d = StudyOptions()
    p = argparse.ArgumentParser(
        prog="python -m gpis_addon.study",
        description="MSE against run time of the adaptive and uniform marchers on a built-in "
                    "scene: tables, plot and equal-time ratios.")
    p.add_argument("--scene", choices=sorted(SCENES), default="volumetric",
                   help="; ".join(f"{k}: {v[0]}" for k, v in SCENES.items()))
    p.add_argument("--size", type=int, default=64, help="image width and height in pixels")
    p.add_argument("--out", default=os.path.join("renders", "study"), help="output folder")
    p.add_argument("--samples", type=_numbers(int), default=d.sample_counts,
                   help="comma-separated samples per pixel of the rows (increasing)")
    p.add_argument("--etas", type=_numbers(float), default=d.etas, help="adaptive settings")
    p.add_argument("--n-steps", type=_numbers(int), default=d.n_steps, help="uniform settings")
    p.add_argument("--segment-lengths", type=_numbers(float), default=d.segment_lengths,
                   help="uniform settings with segments of these lengths (in lengthscales) too")
    p.add_argument("--published", type=_numbers(int), default=d.published_n_steps,
                   help="N of the published baseline (fixed segments from the ray's start, "
                        "no band clipping)")
    p.add_argument("--published-segment", type=float, default=d.published_segment,
                   help="its segment length, in lengthscales")
    p.add_argument("--reference-batches", type=int, default=d.reference_batches)
    p.add_argument("--reference-batch-samples", type=int, default=d.reference_batch_samples)
    p.add_argument("--reference-eta", type=float, default=d.reference_eta)
    p.add_argument("--reference-floor", type=float, default=d.reference_floor_fraction,
                   help="step floor of the reference, as a fraction of the lengthscale")
    p.add_argument("--reference-method", choices=REFERENCE_METHODS, default=d.reference_method,
                   help="conservative marcher of the reference (the other checks it on a crop)")
    p.add_argument("--dense-n-steps", type=int, default=d.dense_n_steps,
                   help="points per segment of the dense uniform marcher")
    p.add_argument("--dense-spacing", type=float, default=d.dense_spacing,
                   help="its point spacing, as a fraction of the smallest lengthscale")
    p.add_argument("--crop", type=int, default=d.crop_size,
                   help="side of the crop of the reference check (0: no check)")
    p.add_argument("--budgets", type=_numbers(float), default=None,
                   help="time budgets in seconds (default: log-spaced over the common span)")
    p.add_argument("--clock", choices=CLOCKS, default=d.clock,
                   help="time of the curves and ratios: elapsed or CPU time")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


# The command line's option for each ``StudyOptions`` field (and the scene size),
# so that a refused value is named as the user typed it.
OPTION_OF_FIELD = {
    "sample_counts": "--samples", "etas": "--etas", "n_steps": "--n-steps",
    "segment_lengths": "--segment-lengths", "published_n_steps": "--published",
    "published_segment": "--published-segment", "reference_batches": "--reference-batches",
    "reference_batch_samples": "--reference-batch-samples", "reference_eta": "--reference-eta",
    "reference_floor_fraction": "--reference-floor", "reference_method": "--reference-method",
    "dense_n_steps": "--dense-n-steps", "dense_spacing": "--dense-spacing", "crop_size": "--crop",
    "budgets": "--budgets", "clock": "--clock", "seed": "--seed", "size": "--size",
}


def _in_option_names(message):
    """``message`` with a leading ``StudyOptions`` field name given as its option."""
    match = re.match(r"(\w+)(\[\d+\])?", message)
    if match and match.group(1) in OPTION_OF_FIELD:
        index = f" (value {int(match.group(2)[1:-1]) + 1})" if match.group(2) else ""
        message = OPTION_OF_FIELD[match.group(1)] + index + message[match.end():]
    return message.replace("raise the resolution", "raise --size")


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        options = StudyOptions(
            sample_counts=args.samples, etas=args.etas, n_steps=args.n_steps,
            segment_lengths=args.segment_lengths, published_n_steps=args.published,
            published_segment=args.published_segment,
            reference_batches=args.reference_batches,
            reference_batch_samples=args.reference_batch_samples,
            reference_eta=args.reference_eta, reference_floor_fraction=args.reference_floor,
            reference_method=args.reference_method, dense_n_steps=args.dense_n_steps,
            dense_spacing=args.dense_spacing,
            crop_size=args.crop, budgets=args.budgets, clock=args.clock, seed=args.seed)
        fields, camera = SCENES[args.scene][1](validation.positive_int("size", args.size))
    except ValueError as exc:
        print(f"error: {_in_option_names(str(exc))}", file=sys.stderr)
        return 2

    def report(text):
        if not args.quiet:
            print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)

    title = f"{args.scene}: {SCENES[args.scene][0]}, {args.size} x {args.size}"
    try:
        created = prepare_folder(args.out)
    except FolderError as exc:
        print(f"error: --out: {exc}", file=sys.stderr)
        return 1
    try:
        result = run_study(fields, camera, options, report=report, title=title)
    except ValueError as exc:
        remove_created(created)
        print(f"error: {_in_option_names(str(exc))}", file=sys.stderr)
        return 2
    try:
        paths = write_outputs(result, args.out)
    except OSError as exc:
        print(f"error: cannot write the outputs to {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(summary_text(result))
    print(f"-> {paths['csv']}, {paths['ratios']}, {paths['summary']}"
          + (f", {paths['plot']}" if paths["plot"] else f" ({paths['note']})"))
    return 0
