"""Figures: bird's-eye views, profiles, explanations, ablation metrics.

Every function builds a `matplotlib.figure.Figure` directly, never through
pyplot, so no GUI backend or screen is ever touched: PNGs are rendered by
Agg, and the process-wide backend (e.g. a notebook's inline one) is left alone.
A notebook shows a returned Figure by evaluating it in a cell.

    from nsjax import viz
    fig = viz.explanation_figure(explanation, sample, plan, chain=describe(explanation))   # one frame, no batch dims
    viz.save_figure(fig, "out/explain.png")                    # atomic; prints what it wrote
    viz.save_figure(viz.metrics_figure({"kbm": [m_seed0, m_seed1]}), "out/ablation.png")

Drawing convention of every bird's-eye view: ego x (forward) points up,
ego y (left) points left; the axes say so.
"""

from nsjax.viz._bev import CATEGORY_COLORS, MAP_STYLES, VizInputError, box_corners, plot_bev, to_page
from nsjax.viz._figure import chain_text, explanation_figure, figure_pixels, save_figure
from nsjax.viz._metrics import (
    MetricsTableError,
    format_metrics_table,
    metrics_figure,
    metrics_table_rows,
    plot_metric_bars,
    plot_metrics_table,
    plot_rule_report,
    summarize_seeds,
)
from nsjax.viz._profiles import (
    finite_difference_acceleration,
    finite_difference_speed,
    implied_steering,
    kbm_speed,
    plot_profiles,
    profiles,
)
from nsjax.viz.config import get_section

__all__ = [
    "CATEGORY_COLORS",
    "MAP_STYLES",
    "MetricsTableError",
    "VizInputError",
    "box_corners",
    "chain_text",
    "explanation_figure",
    "figure_pixels",
    "finite_difference_acceleration",
    "finite_difference_speed",
    "format_metrics_table",
    "get_section",
    "implied_steering",
    "kbm_speed",
    "metrics_figure",
    "metrics_table_rows",
    "plot_bev",
    "plot_metric_bars",
    "plot_metrics_table",
    "plot_profiles",
    "plot_rule_report",
    "profiles",
    "save_figure",
    "summarize_seeds",
    "to_page",
]
