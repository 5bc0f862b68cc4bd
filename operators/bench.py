"""Time the example scene: scene reading, SDF preparation and marching.

Run from the repository root with the virtual environment's Python::

    .venv/bin/python -m operators.bench [--blend examples/example.blend] [--size 512]
        [--samples 16] [--methods adaptive,uniform] [--repeat 1] [--combined [--bounces 4]]
        [--processes N] [--scheduler tcp://host:8786 | --local-cluster N]

The scene is rendered at ``size x size`` pixels (100 %) with the Alpha,
Depth and Normal passes, once per method and run, through the same code the render
operator runs (``render_job.read_job``, ``RenderJob.build_fields``,
``render_passes``), and one table row is printed per method and run.
Every run builds its signed distance grids, as the first render of a scene
does (later renders reuse them, ``gpis_addon.geometry.sdf_cache``).
``--repeat N`` runs the methods in turn N times (adaptive, uniform,
adaptive, ...) and adds the median times per method and, run by run, each
method's ratio to the first: a shared machine's speed can drift by a third within
minutes, and a ratio of two runs made minutes apart can be off by as much. With
``--combined`` the passes are Alpha, Combined and CombinedError under the
scene's lights with up to ``--bounces`` bounces, and a second table gives,
per method and bounce, the rays marched and their GP samples per ray, and
the work the path tracer skipped. The render uses as many worker processes
as the scene's Performance > Threads gives (all cores when it is Auto), or
``--processes``; "march CPU s" adds up the CPU time of all of them.

With ``--scheduler`` (a Dask scheduler's address or file) or
``--local-cluster N`` (a ``distributed.LocalCluster`` of N worker processes,
one thread each, started here) the pieces run on that cluster instead, and
"march CPU s" is the CPU time of its workers. A last table gives the pieces
sent (with ``--pieces`` also without a cluster), the mean wall time per piece (march s x workers / pieces), and the
bytes that cross the network: the task sent once per worker, one piece
(the jittered positions of its tiles: 65536 rays, or with ``--combined``
the runs of ``gpis_addon.render.passes.shaded_rays_per_batch``) and one piece's result.
"""

import argparse
import contextlib
import os
import pickle
import shutil
import statistics
import sys
import time

from . import cli

DEFAULT_BLEND = os.path.join("examples", "example.blend")
PASSES = ("Alpha", "Depth", "Normal")
COMBINED_PASSES = ("Alpha", "Combined", "CombinedError")
SKIPPED = ("shadow_rays_skipped", "environment_rays_skipped", "roulette_terminated",
           "shadow_marches_saved")


def _cpu_seconds():
    """CPU seconds of this process and of its finished children (the render's workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _row(cells, widths):
    return "| " + " | ".join(str(c).rjust(w) for c, w in zip(cells, widths)) + " |"


def run(args):
    blend = os.path.abspath(args.blend)
    if not os.path.isfile(blend):
        print(f"error: {args.blend}: no such file (run scripts/setup.sh first)", file=sys.stderr)
        return 1
    bpy, user_resources = cli.start_blender()
    with contextlib.ExitStack() as stack:
        client = _client(stack, args)
        try:
            return _run(bpy, args, client)
        finally:
            shutil.rmtree(user_resources, ignore_errors=True)


def _client(stack, args):
    """The Dask client of ``--scheduler`` or of a new ``--local-cluster``, or None."""
    if args.scheduler is not None:
        return stack.enter_context(cli.dask_client(args.scheduler))
    if args.local_cluster is None:
        return None
    import dask
    import distributed
    workers = cli.extension_module("gpis_addon.workers")
    stack.enter_context(dask.config.set(workers.DASK_WORKER_CONFIG))
    cluster = stack.enter_context(distributed.LocalCluster(
        n_workers=args.local_cluster, processes=True, threads_per_worker=1,
        dashboard_address=None, scheduler_port=0, silence_logs=40))
    client = stack.enter_context(distributed.Client(cluster))
    client.wait_for_workers(args.local_cluster)
    return client


def _cluster_cpu_seconds(client):
    def cpu():
        t = os.times()
        return t.user + t.system
    return sum(client.run(cpu).values())


def _transfer_row(method, render, fields, job, result, march_seconds):
    """Pieces, mean wall time per piece and the bytes crossing to and from the workers."""
    names = list(job.options.passes)
    task = (fields, job.camera, job.shading)
    shading = job.shading
    tile_size = render._tile_size(shading is not None)
    n_pixels = job.camera.width * job.camera.height
    tiles = [slice(lo, min(lo + tile_size, n_pixels)) for lo in range(0, n_pixels, tile_size)]
    batches = list(render._batches((0, job.options.samples), tiles, render._rays_per_batch(
        None, shading is not None, job.options.workers)))
    march_args = dict(method=job.options.method, eta=job.options.eta,
                      n_steps=job.options.n_steps, n_max=job.options.n_max,
                      normals="Normal" in names or shading is not None)
    piece = next(render._pieces(job.camera, job.options.seed, batches[:1], tiles, tile_size,
                                render._starts_of(job.camera, fields, march_args)))
    one = render._render_tiles(render.Scene(fields), job.camera, names, job.options.seed,
                               march_args, shading, frozenset(), piece)
    pieces = len(batches)
    slots = result.stats["workers"]
    return (method, pieces, f"{march_seconds * slots / pieces:.2f}",
            f"{len(pickle.dumps(task, protocol=pickle.HIGHEST_PROTOCOL)) / 2**20:.2f}",
            f"{len(pickle.dumps(piece, protocol=pickle.HIGHEST_PROTOCOL)) / 2**10:.0f}",
            f"{len(pickle.dumps(one, protocol=pickle.HIGHEST_PROTOCOL)) / 2**10:.0f}")


def _run(bpy, args, client):
    render_job = cli.extension_module("operators.render_job")
    render = cli.extension_module("gpis_addon.render.passes")
    with cli.blender_log_silenced():
        bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.blend))
    scene = bpy.context.scene
    scene.render.resolution_x = scene.render.resolution_y = args.size
    scene.render.resolution_percentage = 100
    settings = scene.gpis_render
    settings.samples = args.samples
    passes = COMBINED_PASSES if args.combined else PASSES
    for name, prop in cli.extension_module("operators.properties").PASS_PROPERTIES:
        setattr(settings, prop, name in passes)
    settings.output_path = ""
    settings.max_bounces = args.bounces
    if args.processes is not None:
        cli.use_processes(scene, args.processes)
    shaded = {}
    show_pieces = args.pieces or client is not None

    header = ("method", "setting", "workers", "read s", "SDF s", "march s", "march CPU s",
              "total s", "GP samples/ray", "hit rays")
    rows = []
    transfers = []
    times = {method: [] for method in args.methods}
    for method in [m for _ in range(args.repeat) for m in args.methods]:
        settings.method = method.upper()
        render_job.SDF_GRIDS.clear()  # every run builds its grids, as a first render does
        start = time.perf_counter()
        job = render_job.read_job(bpy.context)
        read_done = time.perf_counter()
        job.executor = client
        fields = job.build_fields()
        sdf_done = time.perf_counter()
        cpu = _cpu_seconds if client is None else lambda: _cluster_cpu_seconds(client)
        cpu_start = cpu()
        result = render.render_passes(fields, job.camera, shading=job.shading,
                                      executor=client, **job.options.as_kwargs())
        march_done = time.perf_counter()
        march_cpu = cpu() - cpu_start
        if show_pieces:
            transfers.append(_transfer_row(method, render, fields, job, result,
                                           march_done - sdf_done))
        stats = result.stats
        if job.shading is not None:
            shaded[method] = (stats, job.shading)
        setting = (f"eta={job.options.eta:g}" if method == "adaptive"
                   else f"N={job.options.n_steps}")
        times[method].append((march_done - sdf_done, march_done - start))
        rows.append((method, setting, stats["workers"], f"{read_done - start:.2f}",
                     f"{sdf_done - read_done:.2f}", f"{march_done - sdf_done:.1f}",
                     f"{march_cpu:.1f}",
                     f"{march_done - start:.1f}",
                     f"{stats['gp_samples'] / max(stats['rays'], 1):.1f}",
                     f"{stats['hits'] / max(stats['rays'], 1):.1%}"))
    print(f"{args.blend}: {args.size} x {args.size}, {args.samples} samples per pixel, "
          f"passes {', '.join(passes)}, SDF resolution {settings.sdf_resolution}")
    _print_table(header, rows)
    if args.repeat > 1:
        _print_medians(times)
    if shaded:
        _print_shading(shaded)
    if show_pieces:
        print(f"\npieces on {'the built-in worker processes' if client is None else 'Dask'}")
        _print_table(("method", "pieces", "wall s/piece", "task MiB", "piece KiB",
                      "result KiB"), transfers)
    return 0


def _print_medians(times):
    """Median march and total times per method, and each method's ratio to the
    first one run by run (the runs took turns, so a drift of the machine's
    speed moves both sides of a ratio alike)."""
    methods = list(times)
    runs = len(times[methods[0]])
    print(f"\nmedians of {runs} runs, the methods in turn")
    _print_table(("method", "march s", "total s"),
                 [(m, *(f"{statistics.median(r[i] for r in times[m]):.1f}" for i in (0, 1)))
                  for m in methods])
    first = methods[0]
    for other in methods[1:]:
        parts = []
        for i, what in enumerate(("march", "total")):
            ratios = [b[i] / a[i] for a, b in zip(times[first], times[other])]
            parts.append(f"{what} {statistics.median(ratios):.2f} ({min(ratios):.2f} to {max(ratios):.2f})")
        print(f"{other} / {first}, run by run: median " + ", ".join(parts))


def _print_table(header, rows):
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    print(_row(header, widths))
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in rows:
        print(_row(r, widths))


def _print_shading(shaded):
    """Rays and GP samples per ray of every stage of the path tracer, and the work skipped."""
    stats, shading = next(iter(shaded.values()))
    print(f"\nCombined: {len(shading.lights)} light(s), max bounces {shading.max_bounces}, "
          f"memory {shading.memory_model}; bounce k = rays leaving hit k - 1, "
          "shadow k = shadow rays of hit k")
    header = ("method", "stage", "rays", "GP samples/ray")
    rows = []
    for method, (stats, shading) in shaded.items():
        secondary = sum(stats[k] for k in ("shadow_samples", "bounce_samples",
                                           "environment_samples"))
        primary = stats["gp_samples"] - secondary
        rows.append((method, "camera", stats["rays"], f"{primary / max(stats['rays'], 1):.1f}"))
        for k in range(shading.max_bounces + 1):
            for kind in ("bounce", "shadow"):
                key = f"{kind}{k}"
                if f"{key}_rays" in stats and stats[f"{key}_rays"]:
                    rows.append((method, f"{kind} {k}", stats[f"{key}_rays"],
                                 f"{stats[key + '_samples'] / stats[key + '_rays']:.1f}"))
        if stats["environment_rays"]:
            rows.append((method, "environment", stats["environment_rays"],
                         f"{stats['environment_samples'] / stats['environment_rays']:.1f}"))
    _print_table(header, rows)
    for method, (stats, _) in shaded.items():
        print(f"{method}: skipped " + ", ".join(f"{k} {stats[k]}" for k in SKIPPED))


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
    parser.add_argument("--repeat", type=cli.int_at_least(1), default=1,
                        help="runs of every method, in turn; with more than one, the medians and "
                             "the ratios run by run are printed too")
    parser.add_argument("--combined", action="store_true",
                        help="time the Combined pass under the scene's lights")
    parser.add_argument("--bounces", type=cli.int_at_least(0), default=4,
                        help="max bounces of the Combined pass")
    parser.add_argument("--processes", type=cli.int_at_least(1), default=None,
                        help="worker processes (default: the scene's Performance > Threads)")
    parser.add_argument("--pieces", action="store_true",
                        help="also print the pieces' wall time and sizes (always with a cluster)")
    cluster = parser.add_mutually_exclusive_group()
    cluster.add_argument("--scheduler", metavar="ADDRESS",
                         help="run the pieces on this Dask scheduler's cluster")
    cluster.add_argument("--local-cluster", type=cli.int_at_least(1), metavar="N",
                         help="run the pieces on a Dask LocalCluster of N worker processes")
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
