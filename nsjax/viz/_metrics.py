"""Side-by-side metrics of ablation variants (L2 / Col. / TPC at 1, 2, 3 s and Avg.), spread over seeds.

Input everywhere: `results = {variant: [metrics of seed 0, metrics of seed 1, ...]}`
where each metrics dict has the keys of `nsjax.metrics.evaluate_planning`
("l2_1s", ..., "col_avg", "tpc_avg"); a single dict counts as one seed.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

METRICS = ("l2", "col", "tpc")
HORIZONS = ("1s", "2s", "3s", "avg")
METRIC_LABELS = {"l2": "L2 (m)", "col": "Col. (%)", "tpc": "TPC (m)"}
HORIZON_LABELS = {"1s": "1s", "2s": "2s", "3s": "3s", "avg": "Avg."}


class MetricsTableError(ValueError):
    """The results to tabulate are malformed; the message names the variant, seed and key."""


def _seeds(results: dict) -> dict[str, list[dict]]:
    if not isinstance(results, dict) or not results:
        raise MetricsTableError("results must be a non-empty dict {variant: [metrics per seed]}")
    out = {}
    for name, runs in results.items():
        runs = [runs] if isinstance(runs, dict) else list(runs)
        if not runs:
            raise MetricsTableError(f"variant {name!r} has no seeds")
        out[str(name)] = runs
    return out


def summarize_seeds(results: dict, *, metrics=METRICS, horizons=HORIZONS) -> dict:
    """{variant: {"l2_1s": {"mean", "std", "n"}, ...}}: std is the sample std over seeds (ddof 1; 0 for one seed)."""
    summary = {}
    for name, runs in _seeds(results).items():
        row = {}
        for metric in metrics:
            for h in horizons:
                key = f"{metric}_{h}"
                vals = []
                for i, run in enumerate(runs):
                    if key not in run:
                        raise MetricsTableError(f"variant {name!r}, seed {i}: metrics lack key {key!r}")
                    v = run[key]
                    vals.append(math.nan if v is None else float(v))
                v = np.asarray(vals)
                row[key] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "n": len(v)}
        summary[name] = row
    return summary


def _cell(entry: dict, digits: int) -> str:
    if not math.isfinite(entry["mean"]):
        return "n/a"
    if entry["n"] > 1:
        return f"{entry['mean']:.{digits}f}\u00b1{entry['std']:.{digits}f}"
    return f"{entry['mean']:.{digits}f}"


def metrics_table_rows(results: dict, *, metrics=METRICS, horizons=HORIZONS, digits: int = 2):
    """(header, rows): header ["variant", "L2 (m) 1s", ...]; rows [[variant (n seeds), "0.31±0.02", ...]]."""
    summary = summarize_seeds(results, metrics=metrics, horizons=horizons)
    header = ["variant"] + [f"{METRIC_LABELS.get(m, m)} {HORIZON_LABELS.get(h, h)}" for m in metrics for h in horizons]
    rows = []
    for name, row in summary.items():
        n = next(iter(row.values()))["n"]
        rows.append([f"{name} (n={n})"] + [_cell(row[f"{m}_{h}"], digits) for m in metrics for h in horizons])
    return header, rows


def format_metrics_table(results: dict, **kw) -> str:
    """The table as aligned text (the layout of the paper's Table 1), mean\u00b1std over seeds."""
    header, rows = metrics_table_rows(results, **kw)
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt(header), "-" * len(fmt(header))] + [fmt(r) for r in rows])


def plot_metrics_table(ax, results: dict, *, metrics=METRICS, horizons=HORIZONS, digits: int = 2, title=None):
    """Draws the variants x (metric, horizon) table on `ax` (axis hidden); returns (header, rows) drawn."""
    header, rows = metrics_table_rows(results, metrics=metrics, horizons=horizons, digits=digits)
    ax.axis("off")
    # Two header lines: metric over horizon, so the columns stay narrow.
    col_labels = ["variant"] + [
        f"{METRIC_LABELS.get(m, m)}\n{HORIZON_LABELS.get(h, h)}" for m in metrics for h in horizons
    ]
    table = ax.table(cellText=rows, colLabels=col_labels, loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(8)
    table.scale(1.0, 1.9)
    table.auto_set_column_width(list(range(len(col_labels))))
    for (r, _), cell in table.get_celld().items():
        if r == 0:
            cell.set_facecolor("#e8e8e8")
    if title:
        ax.set_title(title, fontsize=10)
    return header, rows


def plot_metric_bars(axes, results: dict, *, metrics=METRICS, horizons=HORIZONS):
    """One Axes per metric: bars per horizon, one per variant, with the seeds' std as error bars.

    Returns {metric: [BarContainer per variant]}.
    """
    if len(axes) != len(metrics):
        raise ValueError(f"plot_metric_bars needs one Axes per metric ({len(metrics)}); got {len(axes)}")
    summary = summarize_seeds(results, metrics=metrics, horizons=horizons)
    names = list(summary)
    width = 0.8 / len(names)
    x = np.arange(len(horizons))
    drawn = {}
    for ax, metric in zip(axes, metrics):
        drawn[metric] = []
        for j, name in enumerate(names):
            mean = [summary[name][f"{metric}_{h}"]["mean"] for h in horizons]
            std = [summary[name][f"{metric}_{h}"]["std"] for h in horizons]
            n = summary[name][f"{metric}_{horizons[0]}"]["n"]
            bars = ax.bar(
                x + (j - (len(names) - 1) / 2) * width,
                mean,
                width,
                yerr=std if n > 1 else None,
                capsize=3,
                label=name,
                color=f"C{j}",
            )
            drawn[metric].append(bars)
        ax.set_xticks(x, [HORIZON_LABELS.get(h, h) for h in horizons])
        ax.set_ylabel(METRIC_LABELS.get(metric, metric))
        ax.grid(True, axis="y", lw=0.3, alpha=0.5)
    axes[0].legend(fontsize=8)
    return drawn


def metrics_figure(results: dict, *, title: str | None = None, dpi: int = 100) -> Figure:
    """The table above bar plots of L2, Col. and TPC (error bars: std over seeds)."""
    fig = Figure(figsize=(14.0, 7.5), dpi=dpi)
    grid = fig.add_gridspec(
        2, 3, height_ratios=(1.0, 1.5), left=0.06, right=0.98, top=0.9, bottom=0.07, hspace=0.25, wspace=0.25
    )
    plot_metrics_table(fig.add_subplot(grid[0, :]), results)
    plot_metric_bars([fig.add_subplot(grid[1, i]) for i in range(3)], results)
    n = {name: len(runs) for name, runs in _seeds(results).items()}
    fig.suptitle(
        title or f"ablation variants (mean \u00b1 std over seeds: {', '.join(f'{k} {v}' for k, v in n.items())})",
        fontsize=11,
    )
    return fig


def plot_rule_report(ax, report: dict, *, fields=("fired", "won", "overridden")):
    """Horizontal bars per axiom: % of frames where it fired, won, was overridden (`explain.rule_report`).

    Returns {field: BarContainer}.
    """
    for f in ("frames", "axioms"):
        if f not in report:
            raise MetricsTableError(f"rule report lacks field {f!r}")
    n = max(int(report["frames"]), 1)
    names = list(report["axioms"])
    y = np.arange(len(names))
    height = 0.8 / len(fields)
    drawn = {}
    for j, field in enumerate(fields):
        pct = [100.0 * report["axioms"][a][field] / n for a in names]
        drawn[field] = ax.barh(y + (j - (len(fields) - 1) / 2) * height, pct, height, label=field, color=f"C{j}")
    ax.set_yticks(y, names)
    ax.invert_yaxis()  # first axiom on top
    ax.set_xlabel(f"% of {report['frames']} frames")
    ax.grid(True, axis="x", lw=0.3, alpha=0.5)
    ax.legend(fontsize=8, loc="lower right")
    return drawn
