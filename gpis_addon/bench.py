"""Speed of the marchers on the canonical cases: ``python -m gpis_addon.bench``.

For each case (a unit sphere, rays at impact parameter 0.5, three regimes of
the squared-exponential kernel) it marches the same rays with ``adaptive``
(eta = 1e-3), ``adaptive`` pruned to n_max = 16, ``uniform`` at the
baseline's N = 32, and ``uniform`` at the smallest N of a doubling sweep
whose first-hit law is indistinguishable from a dense exact reference (KS
p-value > 0.01, as for adaptive): that N is "uniform at equal accuracy".
Printed per row: GP samples per ray, conditioned samples per second, rays
per second, wall time, KS distance and p-value against the reference, and
the time and sample ratios of uniform-at-equal-accuracy to adaptive.

Uniform runs with N > 64 march fewer rays (their cost is O(N^3) per ray);
their per-ray rates are measured on those rays and scaled, as stated in the
table's ``rays`` column.

``--long-chord`` adds grazing rays (slope 1/10) into the volumetric layer of
a plane (squared exponential, sigma 0.1, lengthscale 0.02, about 1/45 of the
layer's depth at eta = 1e-3): first hits 100-250 lengthscales inside the
band. Adaptive at the default window and uniform at several N and segment
lengths run on the same rays in the same process; rates are CPU time
(``time.process_time``), the reference is exact (circulant embedding at
spacing l/50).

Every march that takes less than ``REPEAT_BELOW`` seconds is timed three
times and the median kept.

Run as a program, the benchmark first re-executes itself with one BLAS
thread and glibc's allocator keeping freed memory
(``gpis_addon.measurement``), so that its times count the marching, not
OpenBLAS's idle threads or the kernel's zeroing of pages.
"""

import argparse
import resource
import time

import numpy as np
from scipy import stats

from .measurement import measuring_process
from .gp import bounds
from .gp.reference import circulant_first_hits, dense_first_hits
from .field import GPIS
from .validation import int_at_least
from .gp.kernels import Matern52, SquaredExponential
from .marching.march import march
from .geometry.means import PlaneSDF, SphereSDF

CASES = {
    "surface (sigma 0.01, l 0.3)": (0.01, 0.3),
    "medium (sigma 0.15, l 0.25)": (0.15, 0.25),
    "volumetric (sigma 0.1, l 0.1)": (0.1, 0.1),
}
IMPACT = 0.5


def dense_reference(kernel, n_draws, seed=17):
    """Exact first hits on the rays of ``rays()`` by joint sampling at spacing l/50."""
    alpha = bounds.C1 * np.sqrt(kernel.variance * kernel.curvature) / kernel.lengthscale[0]
    band = float(bounds.q_eta(1e-12, alpha)) * kernel.sigma
    t0 = 3.0 - np.sqrt(1.0 - IMPACT**2) - band - 0.05
    return dense_first_hits(kernel, lambda t: np.sqrt(IMPACT**2 + (t - 3.0) ** 2) - 1.0, t0, 3.0,
                            kernel.lengthscale[0] / 50.0, n_draws, seed)


LONG_CHORD = dict(sigma=0.1, lengthscale=0.02, slope=0.1, height=0.5, t_max=9.0)


def long_chord(n_rays, n_reference, settings):
    """Adaptive (default window) against uniform settings on the long-chord rays; one row each."""
    c = LONG_CHORD
    kernel = SquaredExponential(c["sigma"], c["lengthscale"])
    field = GPIS(PlaneSDF([0.0, 0.0, 1.0], 0.0), kernel)
    mu = lambda t: c["height"] - c["slope"] * t
    ref = circulant_first_hits(kernel, mu, 0.0, c["t_max"], c["lengthscale"] / 50.0, n_reference,
                               seed=17)
    o = np.tile([0.0, 0.0, c["height"]], (n_rays, 1))
    d = np.tile([np.sqrt(1.0 - c["slope"] ** 2), 0.0, -c["slope"]], (n_rays, 1))
    rows = []
    for name, kw in [("adaptive eta=1e-3", dict(method="adaptive", eta=1e-3))] + settings:
        res, cpu = timed(time.process_time,
                         lambda: march(field, o, d, 0.0, c["t_max"], seed=7, normals=False, **kw))
        stat, p = ks(res.t, ref)
        rows.append((name, res.total_samples / n_rays, res.total_samples / cpu, cpu, stat, p))
    return rows


def rays(n):
    o = np.tile([IMPACT, 0.0, -3.0], (n, 1))
    d = np.tile([0.0, 0.0, 1.0], (n, 1))
    return o, d


def ks(t, ref):
    a = np.where(np.isfinite(t), t, 1e9)
    b = np.where(np.isfinite(ref), ref, 1e9)
    r = stats.ks_2samp(a, b)
    return r.statistic, r.pvalue


# A march that takes less than this many seconds is timed three times and its
# median kept: the machine's speed drifts by tens of percent over a second.
REPEAT_BELOW = 5.0


def timed(clock, call):
    """``(result, seconds)`` of ``call()`` on ``clock``: the median of three runs
    when one takes less than ``REPEAT_BELOW`` seconds (the calls are
    deterministic: the same seed gives the same result)."""
    start = clock()
    result = call()
    times = [clock() - start]
    if times[0] < REPEAT_BELOW:
        for _ in range(2):
            start = clock()
            call()
            times.append(clock() - start)
    return result, float(np.median(times))


def run(field, n_rays, ref, **kw):
    o, d = rays(n_rays)
    res, wall = timed(time.perf_counter, lambda: march(field, o, d, 0.0, 3.0, seed=7, **kw))
    stat, p = ks(res.t, ref)
    samples = res.total_samples
    return {
        "rays": n_rays,
        "spr": samples / n_rays,
        "sps": samples / wall,
        "rps": n_rays / wall,
        "wall": wall,
        "ks": stat,
        "p": p,
        "truncated": res.n_truncated,
        "pruned": res.n_pruned,
    }


def fmt(name, r, scale):
    wall = r["wall"] * scale
    return (f"| {name:<28} | {r['rays']:>6} | {r['spr']:>8.1f} | {r['sps'] / 1e6:>7.2f} | "
            f"{r['rps'] / 1e3:>8.1f} | {wall:>8.2f} | {r['ks']:.4f} | {r['p']:.3f} |")


def warm_up():
    """March a few rays with every sampler once, so that no timed row pays the
    process's one-off costs (first allocations, first calls)."""
    o, d = rays(2048)
    for kernel in (SquaredExponential(0.1, 0.1), Matern52(0.1, 0.1)):
        field = GPIS(SphereSDF([0, 0, 0], 1.0), kernel)
        march(field, o, d, 0.0, 3.0, seed=1, method="adaptive", eta=1e-3)
        march(field, o, d, 0.0, 3.0, seed=1, method="uniform", n_steps=32)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m gpis_addon.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--rays", type=int_at_least(1), default=65536, help="rays of each canonical case")
    parser.add_argument("--sweep-rays", type=int_at_least(1), default=4096,
                        help="rays of the uniform rows with N > 32 and of the equal-accuracy sweeps")
    parser.add_argument("--reference", type=int_at_least(2), default=20000,
                        help="draws of each exact reference")
    parser.add_argument("--max-n", type=int_at_least(64), default=512,
                        help="largest N of the uniform doubling sweep")
    parser.add_argument("--memory-rays", type=int_at_least(0), default=0,
                        help="also march this many rays with n_max = 16 and report peak memory")
    parser.add_argument("--markov", action=argparse.BooleanOptionalAction, default=True,
                        help="add the Matern 5/2 rows (exact state-space sampler), in CPU time")
    parser.add_argument("--long-chord", type=int_at_least(0), default=0, metavar="RAYS",
                        help="also run the long-chord case on this many rays")
    parser.add_argument("--only-long-chord", action="store_true", help="skip the canonical cases")
    args = parser.parse_args(argv)
    if args.only_long_chord and not args.long_chord:
        parser.error("--only-long-chord needs --long-chord RAYS")
    warm_up()
    if args.long_chord:
        l = LONG_CHORD["lengthscale"]
        settings = [(f"uniform N={n} segment={seg}l", dict(method="uniform", n_steps=n, segment_length=seg * l))
                    for n, seg in [(16, 5), (32, 5), (32, 10), (64, 10), (64, 20)]]
        settings.append(("uniform N=256 (one segment)", dict(method="uniform", n_steps=256)))
        print(f"\n### Long chords: {args.long_chord} rays, CPU time, machine shared\n")
        print("| method | samp/ray | Msamp/s (CPU) | CPU (s) | KS D | KS p |\n|---|---|---|---|---|---|")
        for name, spr, sps, cpu, stat, p in long_chord(args.long_chord, args.reference, settings):
            print(f"| {name} | {spr:.1f} | {sps / 1e6:.2f} | {cpu:.2f} | {stat:.4f} | {p:.3f} |")
    if args.only_long_chord:
        return

    header = ("| method                       |   rays | samp/ray | Msamp/s | krays/s  | wall (s) | KS D   | KS p  |\n"
              "|------------------------------|--------|----------|---------|----------|----------|--------|-------|")
    summary = []
    for case, (sigma, l) in CASES.items():
        kernel = SquaredExponential(sigma, l)
        field = GPIS(SphereSDF([0, 0, 0], 1.0), kernel)
        ref = dense_reference(kernel, args.reference)
        print(f"\n### {case}: {args.rays} rays (wall times scaled to {args.rays} rays)\n")
        print(header)
        ad = run(field, args.rays, ref, method="adaptive", eta=1e-3)
        print(fmt("adaptive eta=1e-3", ad, 1.0))
        pr = run(field, args.rays, ref, method="adaptive", eta=1e-3, n_max=16)
        print(fmt("adaptive eta=1e-3 n_max=16", pr, 1.0))
        u32 = run(field, args.rays, ref, method="uniform", n_steps=32)
        print(fmt("uniform N=32", u32, 1.0))
        matched = None
        n = 64
        while n <= args.max_n:
            r = run(field, args.sweep_rays, ref, method="uniform", n_steps=n)
            scale = args.rays / args.sweep_rays
            print(fmt(f"uniform N={n}", r, scale))
            if r["p"] > 0.01:
                matched = (n, r, scale)
                break
            n *= 2
        if u32["p"] > 0.01:
            matched = (32, u32, 1.0)
        if matched is None:
            summary.append(f"| {case} | > {args.max_n} | - | - |")
        else:
            n, r, scale = matched
            summary.append(f"| {case} | {n} | {r['spr'] / ad['spr']:.1f} | "
                           f"{r['wall'] * scale / ad['wall']:.1f} |")
    print("\n### Uniform at equal accuracy (KS p > 0.01) against adaptive eta=1e-3\n")
    print("| case | uniform N | samples ratio | time ratio |\n|---|---|---|---|")
    for line in summary:
        print(line)

    if args.memory_rays:
        field = GPIS(SphereSDF([0, 0, 0], 1.0), SquaredExponential(0.1, 0.1))
        o, d = rays(args.memory_rays)
        start = time.perf_counter()
        res = march(field, o, d, 0.0, 3.0, seed=1, n_max=16, normals=False)
        wall = time.perf_counter() - start
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(f"\n{args.memory_rays} rays, n_max=16: {wall:.1f} s, "
              f"{res.total_samples / wall / 1e6:.2f} M samples/s, peak RSS {peak:.2f} GiB")

    if args.markov:
        markov_rows(args.rays, args.sweep_rays, args.reference)


def _cpu_run(field, o, d, t0, t1, ref, **kw):
    """One march timed in CPU seconds (``time.process_time``), with its KS test."""
    res, cpu = timed(time.process_time, lambda: march(field, o, d, t0, t1, seed=7, **kw))
    stat, p = ks(res.t, ref)
    return {"rays": o.shape[0], "spr": res.total_samples / o.shape[0], "cpu": cpu,
            "sps": res.total_samples / cpu, "ks": stat, "p": p, "sampler": res.sampler}


def _cpu_fmt(name, r, n_rays):
    return (f"| {name:<34} | {r['sampler']:<8} | {r['rays']:>6} | {r['spr']:>8.1f} | {r['sps'] / 1e6:>7.2f} | "
            f"{r['cpu'] * n_rays / r['rays']:>8.2f} | {r['ks']:.4f} | {r['p']:.3f} |")


CPU_HEADER = ("| method                             | sampler  |   rays | samp/ray | Msamp/s | cpu (s)  | KS D   | KS p  |\n"
              "|------------------------------------|----------|--------|----------|---------|----------|--------|-------|")

MARKOV_LONG_CHORD = (0.05, 0.02, 150.0)


def long_chord_case(sigma, l, chord):
    """A plane crossed at a shallow angle so that ~``chord`` lengthscales of the ray lie in the band."""
    alpha = bounds.C1 * np.sqrt(sigma**2 * Matern52.curvature) / l
    band = float(bounds.q_eta(1e-12, alpha)) * sigma
    s = 2.0 * band / (chord * l)
    h0 = band + 0.05
    direction = np.array([np.sqrt(1.0 - s * s), 0.0, -s])
    return np.array([0.0, 0.0, h0]), direction, (h0 - band) / s, (h0 + band) / s, (lambda t: h0 - s * t)


def markov_rows(n_rays, sweep_rays, n_ref):
    """Matern 5/2 through the exact state-space sampler against the Cholesky sampler and uniform.

    All rows of a table are measured in one process, back to back, in CPU
    time. First the canonical cases (unit sphere, impact 0.5); then a long
    chord: fine fuzz (sigma 0.05, l 0.02) over a plane crossed at a shallow
    angle, ~150 lengthscales inside the band, where uniform is swept over
    N and ``segment_length`` and the fastest setting whose first-hit law
    matches the dense reference (KS p > 0.01, on ``sweep_rays`` rays like
    the adaptive row it is compared with) is "best uniform".
    """
    summary = []
    for case, (sigma, l) in CASES.items():
        kernel = Matern52(sigma, l)
        field = GPIS(SphereSDF([0, 0, 0], 1.0), kernel)
        ref = dense_reference(kernel, n_ref)
        o, d = rays(n_rays)
        print(f"\n### Matern 5/2, {case}: {n_rays} rays, CPU time\n")
        print(CPU_HEADER)
        mk = _cpu_run(field, o, d, 0.0, 3.0, ref, method="adaptive", eta=1e-3)
        print(_cpu_fmt("adaptive eta=1e-3", mk, n_rays))
        ch = _cpu_run(field, o, d, 0.0, 3.0, ref, method="adaptive", eta=1e-3, markov=False)
        print(_cpu_fmt("adaptive eta=1e-3, markov=False", ch, n_rays))
        u32 = _cpu_run(field, o, d, 0.0, 3.0, ref, method="uniform", n_steps=32)
        print(_cpu_fmt("uniform N=32", u32, n_rays))
        summary.append(f"| {case} | {mk['sps'] / 1e6:.2f} | {ch['sps'] / 1e6:.2f} | {ch['cpu'] / mk['cpu']:.1f} |")
    print("\n### Matern 5/2 canonical cases: state-space against Cholesky sampler (same run)\n")
    print("| case | Markov Msamp/s | Cholesky Msamp/s | CPU ratio |\n|---|---|---|---|")
    for line in summary:
        print(line)

    sigma, l, chord = MARKOV_LONG_CHORD
    kernel = Matern52(sigma, l)
    field = GPIS(PlaneSDF([0.0, 0.0, 1.0], 0.0), kernel)
    origin, direction, t_in, t_end, mu = long_chord_case(sigma, l, chord)
    t = np.arange(t_in, t_end, l / 25.0)
    cov = kernel.variance * kernel.phi(np.abs(t[:, None] - t[None, :]) / l)
    vals, vecs = np.linalg.eigh(cov)
    factor = vecs * np.sqrt(np.maximum(vals, 0.0))
    rng = np.random.default_rng(17)
    ref = []
    for lo in range(0, n_ref, 2000):
        m = min(2000, n_ref - lo)
        f = mu(t)[:, None] + factor @ rng.standard_normal((t.size, m))
        change = np.signbit(f[1:]) != np.signbit(f[:-1])
        k = np.argmax(change, axis=0)
        cols = np.arange(m)
        fa, fb = f[k, cols], f[k + 1, cols]
        ref.append(np.where(change.any(axis=0), t[k] + fa / (fa - fb) * (t[k + 1] - t[k]), np.inf))
    ref = np.concatenate(ref)
    o, d = np.tile(origin, (n_rays, 1)), np.tile(direction, (n_rays, 1))
    print(f"\n### Matern 5/2 long chord (sigma {sigma}, l {l}, ~{chord:.0f} l in the band): "
          f"{n_rays} rays, CPU time scaled to them\n")
    print(CPU_HEADER)
    mk = _cpu_run(field, o, d, 0.0, t_end, ref, method="adaptive", eta=1e-3)
    print(_cpu_fmt("adaptive eta=1e-3", mk, n_rays))
    # The equal-accuracy comparison runs every method on the same number of
    # rays, so that each KS test has the same power.
    o, d = o[:sweep_rays], d[:sweep_rays]
    mk_sweep = _cpu_run(field, o, d, 0.0, t_end, ref, method="adaptive", eta=1e-3)
    print(_cpu_fmt("adaptive eta=1e-3", mk_sweep, n_rays))
    ch = _cpu_run(field, o, d, 0.0, t_end, ref, method="adaptive", eta=1e-3, markov=False)
    print(_cpu_fmt("adaptive eta=1e-3, markov=False", ch, n_rays))
    best = None
    for seg in (5.0, 10.0, 20.0):
        for n in (8, 16, 32, 64):
            r = _cpu_run(field, o, d, 0.0, t_end, ref, method="uniform", n_steps=n, segment_length=seg * l)
            print(_cpu_fmt(f"uniform N={n} segment={seg:g} l", r, n_rays))
            cost = r["cpu"] / r["rays"]
            if r["p"] > 0.01 and (best is None or cost < best[0]):
                best = (cost, n, seg)
    if best is None:
        print("\nno uniform setting of the sweep matched the reference (KS p > 0.01)")
    else:
        cost, n, seg = best
        print(f"\nbest uniform at equal accuracy ({sweep_rays} rays each): N={n}, segment {seg:g} l; "
              f"CPU per ray {cost * 1e6:.1f} us against {mk['cpu'] / mk['rays'] * 1e6:.1f} us for adaptive "
              f"(state-space, KS p = {mk_sweep['p']:.3f} on the same rays): {cost / (mk['cpu'] / mk['rays']):.1f}x")


if __name__ == "__main__":
    measuring_process()
    main()
