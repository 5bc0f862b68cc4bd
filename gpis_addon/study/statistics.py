"""Statistics of the error-against-run-time study (``gpis_addon.study``).

MSE of a pass against the reference, the reference's noise from its
batches, and the equal-time comparison of MSE curves.
"""

import math

import numpy as np

from ..validation import ArgumentError

# Passes averaged over all camera samples; Depth is averaged over the hits.
SAMPLE_AVERAGED = frozenset({"Alpha", "Combined"})
# Batches needed to estimate a variance from their spread.
MIN_BATCHES = 2


def squared_error_mse(x, ref, mask=None):
    """``(mse, standard error, pixels)`` of ``x`` against ``ref`` (H, W, C).

    The per-pixel error is the channel mean of ``(x - ref)^2``; the MSE is its
    mean over the pixels of ``mask`` (all when None) and the standard error
    its sample standard deviation over ``sqrt(pixels)``. ``(None, None, 0)``
    when the mask is empty.
    """
    x = np.asarray(x, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if x.shape != ref.shape:
        raise ArgumentError(f"x and ref must have the same shape, got {x.shape} and {ref.shape}")
    per_pixel = ((x - ref) ** 2).reshape(x.shape[0], x.shape[1], -1).mean(axis=2)
    values = per_pixel.ravel() if mask is None else per_pixel[np.asarray(mask, dtype=bool)]
    n = values.size
    if n == 0:
        return None, None, 0
    se = float(values.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0
    return float(values.mean()), se, n


def weighted_mean_and_variance(values, weights):
    """Weighted mean over batches and its linearised variance, per pixel.

    ``values`` (K, H, W, C), ``weights`` (K, H, W). Returns ``(mean, var,
    batches)`` with ``mean = sum w x / sum w`` (0 where ``sum w = 0``),
    ``var = K'/(K'-1) sum w^2 (x - mean)^2 / (sum w)^2`` averaged over the
    channels (0 where ``K' < 2``) and ``K'`` the batches with ``w > 0``.
    """
    x = np.asarray(values, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    total = w.sum(axis=0)
    safe = np.where(total > 0, total, 1.0)
    mean = np.einsum("khw,khwc->hwc", w, x) / safe[..., None]
    mean[total <= 0] = 0.0
    spread = (w * w)[..., None] * (x - mean[None]) ** 2
    spread = np.where((w > 0)[..., None], spread, 0.0).sum(axis=0).mean(axis=-1)
    batches = np.count_nonzero(w > 0, axis=0)
    factor = np.where(batches >= 2, batches / np.maximum(batches - 1, 1), 0.0)
    return mean, factor * spread / safe**2, batches


def _checked_curve(times, mses):
    t = np.asarray(times, dtype=np.float64)
    m = np.asarray(mses, dtype=np.float64)
    if t.ndim != 1 or t.shape != m.shape or t.size == 0:
        raise ArgumentError("times and mses must be 1-D arrays of the same, non-zero length")
    if np.any(~np.isfinite(t)) or np.any(t <= 0) or np.any(np.diff(t) <= 0):
        raise ArgumentError("times must be positive, finite and strictly increasing")
    if np.any(~np.isfinite(m)) or np.any(m <= 0):
        raise ArgumentError("mses must be positive and finite")
    return t, m


def interpolate_log_curve(times, mses, budget):
    """MSE of a curve at ``budget``: log-MSE linear in log-time, no extrapolation.

    ``times`` strictly increasing, ``mses`` > 0; None outside
    ``[times[0], times[-1]]``.
    """
    t, m = _checked_curve(times, mses)
    if not t[0] <= budget <= t[-1]:
        return None
    return float(np.exp(np.interp(math.log(budget), np.log(t), np.log(m))))


def within_budget(times, mses, budget):
    """MSE a setting reaches within ``budget``: interpolated on its curve
    (``interpolate_log_curve``), its last MSE when the curve ends before the
    budget (the run fits in it), None when even its first row takes longer."""
    t, m = _checked_curve(times, mses)
    if budget > t[-1]:
        return float(m[-1])
    return interpolate_log_curve(t, m, budget)


def best_at(curves, budget):
    """``(label, mse)`` of the setting with the lowest MSE within ``budget``, or None.

    ``curves`` maps labels to ``(times, mses)``; see ``within_budget``.
    """
    best = None
    for label, (times, mses) in curves.items():
        value = within_budget(times, mses, budget)
        if value is not None and (best is None or value < best[1]):
            best = (label, value)
    return best


def default_budgets(adaptive, uniform, n):
    """``n`` log-spaced budgets spanning the times both methods' curves cover."""
    if not adaptive or not uniform:
        return ()
    lo = max(min(t[0] for t, _ in adaptive.values()), min(t[0] for t, _ in uniform.values()))
    hi = min(max(t[-1] for t, _ in adaptive.values()), max(t[-1] for t, _ in uniform.values()))
    if not lo <= hi:
        return ()
    if n == 1 or lo == hi:
        return (float(math.sqrt(lo * hi)),)
    return tuple(float(b) for b in np.geomspace(lo, hi, n))


def equal_time_ratios(adaptive, uniform, budgets, published=None):
    """Best adaptive and best uniform curve at each budget, and their MSE ratio.

    Returns one dict per budget where both methods have a setting that fits in it:
    ``budget_s``, ``best_adaptive``, ``adaptive_mse``, ``best_uniform``,
    ``uniform_mse``, ``uniform_over_adaptive``. With ``published`` curves, the
    same against the best of them: ``best_published``, ``published_mse`` and
    ``published_over_adaptive`` (None where none fits in the budget).
    """
    out = []
    for budget in budgets:
        a, u = best_at(adaptive, budget), best_at(uniform, budget)
        if a is None or u is None:
            continue
        row = dict(budget_s=float(budget), best_adaptive=a[0], adaptive_mse=a[1],
                   best_uniform=u[0], uniform_mse=u[1], uniform_over_adaptive=u[1] / a[1])
        if published:
            p = best_at(published, budget)
            row.update(best_published=p and p[0], published_mse=p and p[1],
                       published_over_adaptive=p and p[1] / a[1])
        out.append(row)
    return out


def curves_of(rows, pass_name, kind="corrected", clock="wall"):
    """Per method, ``{setting label: (times, mses)}`` from the table's rows.

    ``kind`` "corrected" or "raw", ``clock`` "wall" or "cpu" (the rows'
    ``wall_time_s`` or ``cpu_time_s``); rows whose MSE is missing or <= 0 are
    left out, and so are settings with no row left. The published baseline
    has its curves under "published" when the rows hold it.
    """
    key = pass_name.lower() + ("_mse" if kind == "corrected" else "_mse_raw")
    curves = {"adaptive": {}, "uniform": {}}
    for row in rows:
        value = row.get(key)
        if value is None or not value > 0:
            continue
        times, mses = curves.setdefault(row["method"], {}).setdefault(row["setting"], ([], []))
        times.append(row[f"{clock}_time_s"])
        mses.append(value)
    return curves
