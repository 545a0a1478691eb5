"""The explanation figure (BEV | profiles | reasoning chain) and atomic figure saving."""

from __future__ import annotations

import os
import pathlib
import textwrap

from matplotlib.figure import Figure

from nsjax import types
from nsjax.viz._bev import plot_bev
from nsjax.viz._profiles import plot_profiles
from nsjax.viz.config import get_section


def _wrap(lines: list[str], width: int) -> list[str]:
    out = []
    for line in lines:
        indent = len(line) - len(line.lstrip(" "))
        out += textwrap.wrap(line, width=width, subsequent_indent=" " * (indent + 2)) or [""]
    return out


def chain_text(chain: list[str], *, width: int = 78, max_lines: int = 64) -> str:
    """The reasoning chain's lines (`nsjax.evaluate.explain.describe`) wrapped to `width`, at most `max_lines` lines."""
    lines = _wrap(list(chain), width)
    if len(lines) > max_lines:
        lines = lines[: max_lines - 1] + [f"... ({len(lines) - max_lines + 1} more lines in the JSON)"]
    return "\n".join(lines)


def explanation_figure(
    explanation: dict, sample: types.Sample, plan: types.Plan, *, chain: list[str], config=None
) -> Figure:
    """BEV (left), speed/acceleration/steering profiles (middle), the reasoning chain in words (right).

    Args:
      explanation: `nsjax.evaluate.explain.build_explanation` output for this frame.
      sample, plan: the frame (no batch dims).
      chain: the reasoning chain in words, one line per entry (`nsjax.evaluate.explain.describe(explanation)`).
      config: the `viz` config section (default `nsjax.viz.get_section()`).
    Returns a matplotlib Figure (not attached to any screen); save it with `save_figure`.
    """
    c = config if config is not None else get_section()
    fig = Figure(figsize=tuple(c.explanation_size), dpi=c.dpi)
    grid = fig.add_gridspec(
        3, 3, width_ratios=(1.1, 1.0, 1.35), left=0.04, right=0.995, top=0.93, bottom=0.07, wspace=0.22, hspace=0.28
    )
    ax_bev = fig.add_subplot(grid[:, 0])
    axes = [fig.add_subplot(grid[i, 1]) for i in range(3)]
    for ax in axes[1:]:
        ax.sharex(axes[0])
    ax_text = fig.add_subplot(grid[:, 2])
    ax_text.axis("off")

    w, dec = explanation["arbitration"]["winner"], explanation["arbitration"]["decision"]
    step = c.future_box_step
    plot_bev(
        ax_bev,
        sample,
        plan,
        future_box_step=None if step is None else int(step),
        forward=tuple(c.bev_forward),
        lateral=float(c.bev_lateral),
        dt=float(explanation["frame"]["dt"]),
        title=f"bird's-eye view, ego frame (command {explanation['frame']['command']})",
    )
    plot_profiles(axes, plan, sample, explanation["frame"]["dt"], has_kbm=explanation["controls"]["has_kbm"])
    ax_text.text(
        0.0,
        1.0,
        chain_text(chain, width=int(c.text_wrap), max_lines=int(c.text_lines)),
        transform=ax_text.transAxes,
        va="top",
        ha="left",
        family="monospace",
        fontsize=7.6,
    )
    fig.suptitle(
        f"{explanation['token']}: decision {dec['action']}/{dec['speed']} [{dec['tier']}] "
        f"by {w['source']}; b_v = {explanation['decision_embedding']['velocity_bias']:+.2f} m/s",
        fontsize=12,
    )
    return fig


def figure_pixels(fig: Figure) -> tuple[int, int]:
    """(width, height) in pixels that `save_figure` writes for `fig`."""
    w, h = fig.get_size_inches() * fig.dpi
    return int(round(w)), int(round(h))


def save_figure(fig: Figure, path, *, quiet: bool = False) -> pathlib.Path:
    """Writes `fig` atomically (temporary file + rename) in the format of the path's suffix; prints what it wrote."""
    path = pathlib.Path(path)
    fmt = path.suffix.lstrip(".").lower()
    if not fmt:
        raise ValueError(f"save_figure: {path} has no suffix naming the format (e.g. .png, .pdf, .svg)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        # No bbox_inches="tight": the saved size must be the figure's size.
        fig.savefig(tmp, format=fmt, dpi=fig.dpi)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    if not quiet:
        w, h = figure_pixels(fig)
        print(f"wrote {path} ({w} x {h} px, {path.stat().st_size / 1024:.0f} KiB)")
    return path
