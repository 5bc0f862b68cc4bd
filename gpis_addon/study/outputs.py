"""Outputs of the error-against-run-time study: CSV tables, plot, summary.

The tables are written with the csv module; the plot needs matplotlib
(imported when asked for: ``PlotUnavailable`` says when it is missing).
"""

import csv
import textwrap
import os

import numpy as np

from .statistics import MIN_BATCHES, SAMPLE_AVERAGED, curves_of


class PlotUnavailable(RuntimeError):
    """matplotlib is not installed: no plot (the tables are still written)."""


def headline_ratios(result, pass_name):
    """The ratios of corrected MSE on the study's clock for ``pass_name``."""
    return [r for r in result.ratios if r["pass_name"] == pass_name and r["mse"] == "corrected"
            and r["clock"] == result.clock]


def table_columns(result):
    columns = ["method", "setting", "eta", "n_steps", "segment_lengthscales", "samples", "wall_time_s", "cpu_time_s",
               "gp_samples"]
    for name in result.passes:
        key = name.lower()
        columns += [f"{key}_mse_raw", f"{key}_mse_se", f"{key}_mse"]
        if name not in SAMPLE_AVERAGED:
            columns.append(f"{key}_pixels")
    return columns


RATIO_COLUMNS = ("pass_name", "mse", "clock", "budget_s", "best_adaptive", "adaptive_mse",
                 "best_uniform", "uniform_mse", "uniform_over_adaptive")
PUBLISHED_COLUMNS = ("best_published", "published_mse", "published_over_adaptive")


def ratio_columns(result):
    """The ratio table's columns: the published baseline's when the study ran it."""
    published = any("best_published" in r for r in result.ratios)
    return RATIO_COLUMNS + (PUBLISHED_COLUMNS if published else ())


def _cell(value):
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return value


def write_csv(rows, columns, path):
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_cell(row.get(c)) for c in columns])


def _figure(result):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise PlotUnavailable("matplotlib is not installed, so no plot was made "
                              "(install matplotlib for it); the CSV tables were written") from None
    fig = Figure(figsize=(4.2 * len(result.passes), 3.6), dpi=100)
    FigureCanvasAgg(fig)
    for p, name in enumerate(result.passes):
        ax = fig.add_subplot(1, len(result.passes), p + 1)
        curves = curves_of(result.rows, name, clock=result.clock)
        for method, style in (("adaptive", "-o"), ("uniform", "--s"), ("published", ":^")):
            for label, (times, mses) in curves.get(method, {}).items():
                ax.plot(times, mses, style, markersize=3, label=label)
        for budget in sorted({r["budget_s"] for r in headline_ratios(result, name)}):
            ax.axvline(budget, color="0.7", linewidth=0.8, linestyle=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"{result.clock} time (s)")
        ax.set_ylabel(f"{name} MSE (reference noise removed)")
        ax.grid(True, which="both", linewidth=0.3)
        if p == 0 and ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    if result.title:
        # About 14 characters of 9-point text per inch: wrapped, a long title stays inside the figure.
        width = int(14 * fig.get_figwidth())
        fig.suptitle("\n".join(textwrap.wrap(result.title, width)), fontsize=9)
    fig.tight_layout()
    return fig


def plot_rgba(result):
    """The plot as float32 RGBA (H, W, 4), row 0 at the top; PlotUnavailable without matplotlib."""
    fig = _figure(result)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba(), dtype=np.float32) / 255.0


def write_plot(result, path):
    _figure(result).savefig(path)


def summary_text(result):
    """Markdown: reference, crop check, the table and the equal-time ratios."""
    lines = [f"# {result.title or 'Error against run time'}", ""]
    ref = result.reference
    if ref:
        noise = ", ".join(f"{n} {v:.3g}" for n, v in ref["noise"].items())
        lines.append(f"Reference: {ref['samples']} samples per pixel in {ref['batches']} batches, "
                     f"{ref['marcher']}, {ref['wall_time']:.1f} s, {ref['gp_samples']} GP samples "
                     f"({ref['truncated']} truncated, {ref['pruned']} pruned); mean per-pixel "
                     f"noise variance: {noise}.")
    else:
        lines.append("No reference: the study was stopped before it had "
                     f"{MIN_BATCHES} batches.")
    crop = result.crop
    if crop:
        lines.append("")
        lines.append(f"Crop check: {crop['width']} x {crop['height']} pixels at ({crop['x0']}, "
                     f"{crop['y0']}), {crop['marcher']}, {crop['samples']} samples per pixel, "
                     f"{crop['wall_time']:.1f} s.")
        for name, c in crop["passes"].items():
            if c["raw"] is None:
                lines.append(f"- {name}: no common pixel")
                continue
            z = "" if c["z"] is None else f" (z = {c['z']:.1f})"
            lines.append(f"- {name}: crop MSE {c['raw']:.3g} +- {c['se']:.2g} over {c['pixels']} "
                         f"pixels, expected noise {c['noise']:.3g}, excess {c['excess']:.3g}{z}")
    columns = table_columns(result)
    lines += ["", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in result.rows:
        lines.append("| " + " | ".join(str(_cell(row.get(c))) for c in columns) + " |")
    lines += ["", "Equal-time MSE ratio (best uniform / best adaptive; best published / best "
              "adaptive when the published baseline ran):", ""]
    columns = ratio_columns(result)
    if result.ratios:
        lines += ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
        for r in result.ratios:
            lines.append("| " + " | ".join(str(_cell(r.get(c))) for c in columns) + " |")
    else:
        lines.append("none: no time budget is covered by both methods")
    if result.cancelled:
        lines += ["", "The study was stopped early: the table holds the rows measured."]
    lines.append(f"\nStudy wall time {result.wall_time:.1f} s.")
    return "\n".join(lines) + "\n"


def write_outputs(result, folder):
    """Write the tables, the summary and (with matplotlib) the plot into ``folder``.

    Returns ``{"csv", "ratios", "summary", "plot"}`` paths (``plot`` None
    without matplotlib) and ``"note"``, the reason when there is no plot.
    """
    os.makedirs(folder, exist_ok=True)
    paths = dict(csv=os.path.join(folder, "study.csv"), ratios=os.path.join(folder, "ratios.csv"),
                 summary=os.path.join(folder, "summary.md"), plot=None, note="")
    write_csv(result.rows, table_columns(result), paths["csv"])
    write_csv(result.ratios, ratio_columns(result), paths["ratios"])
    with open(paths["summary"], "w") as f:
        f.write(summary_text(result))
    try:
        write_plot(result, os.path.join(folder, "study.png"))
        paths["plot"] = os.path.join(folder, "study.png")
    except PlotUnavailable as exc:
        paths["note"] = str(exc)
    return paths
