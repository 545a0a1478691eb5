"""Bird's-eye view of one sample and its plan, in the current ego frame.

Drawing convention: ego x (forward) points up the page and ego y (left)
points to the left, as a driver sees the road ahead. The horizontal plot
axis therefore carries y with its direction reversed; tick labels show true
ego-frame metres.
"""

from __future__ import annotations

import numpy as np
from matplotlib import patches

from nsjax import kbm, types, vocab
from nsjax.metrics import EGO_FORWARD_OFFSET, EGO_LENGTH, EGO_WIDTH

CATEGORY_COLORS = {
    "vehicle": "#1f77b4",
    "pedestrian": "#d62728",
    "cyclist": "#ff7f0e",
    "barrier": "#7f7f7f",
    "traffic_cone": "#bcbd22",
    "other": "#9467bd",
}
# (colour, line width, line style, z-order) per map kind.
MAP_STYLES = {
    "lane_centerline": ("#b0b0b0", 0.8, (0, (4, 3)), 1),
    "lane_divider": ("#8c8c8c", 1.0, "-", 1),
    "road_boundary": ("#303030", 1.6, "-", 2),
    "crossing": ("#e6a0c4", 1.2, "-", 1),
}
EGO_COLOR = "#2ca02c"
GT_COLOR = "#000000"
PLAN_COLOR = "#e377c2"
MODE_COLOR = "#17becf"


class VizInputError(ValueError):
    """Input to a plot has the wrong shape or layout; the message names the field."""


def _np(x, dtype=None) -> np.ndarray:
    return np.asarray(x, dtype=dtype)


def check_single(sample: types.Sample | None, plan: types.Plan | None = None) -> None:
    """Raises VizInputError unless `sample` and `plan` (either may be None) describe one frame (no batch dims)."""
    if sample is not None and np.ndim(sample.command) != 0:
        raise VizInputError(
            f"sample.command has shape {np.shape(sample.command)}: plot one sample, e.g. jax.tree.map(lambda x: x[i], batch)"
        )
    if plan is not None and np.ndim(plan.chosen_mode) != 0:
        raise VizInputError(
            f"plan.chosen_mode has shape {np.shape(plan.chosen_mode)}: plot one plan, e.g. jax.tree.map(lambda x: x[i], plan)"
        )


def box_corners(center, size, yaw) -> np.ndarray:
    """(..., 4, 2) corners (x, y) of oriented boxes; center (..., 2), size (..., 2) = (length, width), yaw (...)."""
    center, size, yaw = _np(center, float), _np(size, float), _np(yaw, float)
    half = 0.5 * size
    # Front-left, front-right, rear-right, rear-left in the box frame.
    local = np.stack(
        [
            np.stack([half[..., 0], half[..., 1]], -1),
            np.stack([half[..., 0], -half[..., 1]], -1),
            np.stack([-half[..., 0], -half[..., 1]], -1),
            np.stack([-half[..., 0], half[..., 1]], -1),
        ],
        axis=-2,
    )
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y], -1) + center[..., None, :]


def to_page(xy) -> np.ndarray:
    """Ego-frame (..., 2) (x forward, y left) -> plot coordinates (..., 2) (horizontal y, vertical x).

    The horizontal axis is inverted by `setup_bev_axes`, so +y lands on the left.
    """
    xy = _np(xy, float)
    return xy[..., ::-1]


def _draw_box(ax, corners, *, color, fill_alpha, lw=1.0, ls="-", zorder=3, heading=True, label=None):
    page = to_page(corners)
    ax.add_patch(patches.Polygon(page, closed=True, facecolor=color, alpha=fill_alpha, edgecolor="none", zorder=zorder))
    # Outlines above the trajectories (z 7-9), so a plan never hides what it drives past.
    ax.add_patch(
        patches.Polygon(page, closed=True, fill=False, edgecolor=color, lw=lw, ls=ls, zorder=zorder + 7, label=label)
    )
    if heading:  # a tick from the centre to the front edge shows which way the box faces
        front = 0.5 * (page[0] + page[1])
        centre = page.mean(axis=0)
        ax.plot([centre[0], front[0]], [centre[1], front[1]], color=color, lw=lw, zorder=zorder + 7)


def setup_bev_axes(ax, *, forward=(-12.0, 48.0), lateral=25.0) -> None:
    """Limits, equal aspect, inverted y (left on the left) and axis labels that say so."""
    ax.set_xlim(lateral, -lateral)  # inverted: +y (left) on the left of the page
    ax.set_ylim(*forward)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("y (m), ego left  \u2190  |  \u2192 ego right")
    ax.set_ylabel("x (m), ego forward \u2191")
    ax.grid(True, lw=0.3, alpha=0.5)


def draw_map(ax, polylines: types.Polylines) -> set[str]:
    """Map polylines styled by `vocab.MAP_KINDS`; returns the kinds drawn."""
    points, valid, kind = _np(polylines.points, float), _np(polylines.valid, bool), _np(polylines.kind, int)
    drawn = set()
    for p in range(points.shape[0]):
        if not valid[p].any():
            continue
        name = vocab.MAP_KINDS[kind[p]] if 0 <= kind[p] < vocab.NUM_MAP_KINDS else "lane_divider"
        color, lw, ls, z = MAP_STYLES[name]
        # Invalid vertices split the line instead of joining across a gap.
        xy = np.where(valid[p][:, None], points[p], np.nan)
        page = to_page(xy)
        ax.plot(page[:, 0], page[:, 1], color=color, lw=lw, ls=ls, zorder=z, label=None if name in drawn else name)
        drawn.add(name)
    return drawn


def draw_agents(ax, boxes: types.Boxes, category, *, alpha=0.35, ls="-", lw=1.0, label_suffix="", zorder=3) -> set[str]:
    """Oriented boxes coloured by `vocab.CATEGORIES`; returns the categories drawn."""
    valid = _np(boxes.valid, bool)
    corners = box_corners(boxes.center, boxes.size, boxes.yaw)
    category = _np(category, int)
    drawn = set()
    for i in np.flatnonzero(valid):
        name = vocab.CATEGORIES[category[i]] if 0 <= category[i] < vocab.NUM_CATEGORIES else "other"
        label = None if name in drawn else name + label_suffix
        _draw_box(
            ax, corners[i], color=CATEGORY_COLORS[name], fill_alpha=alpha, lw=lw, ls=ls, zorder=zorder, label=label
        )
        drawn.add(name)
    return drawn


def draw_velocities(ax, agents: types.Agents, *, seconds: float = 1.0) -> None:
    """Arrows from each agent's centre to where it is after `seconds` at its velocity."""
    valid = _np(agents.valid, bool)
    c = _np(agents.boxes.center, float)[valid]
    v = _np(agents.velocity, float)[valid] * seconds
    moving = np.hypot(v[:, 0], v[:, 1]) > 0.25  # m: shorter arrows are noise
    for ci, vi in zip(c[moving], v[moving]):
        a, b = to_page(ci), to_page(vi)
        ax.annotate(
            "",
            xy=(a[0] + b[0], a[1] + b[1]),
            xytext=(a[0], a[1]),
            arrowprops=dict(arrowstyle="->", color="#555555", lw=0.8),
            zorder=4,
        )


def draw_ego(ax) -> None:
    """The ego box of the collision metric (centre EGO_FORWARD_OFFSET ahead of the plan origin)."""
    corners = box_corners([EGO_FORWARD_OFFSET, 0.0], [EGO_LENGTH, EGO_WIDTH], 0.0)
    _draw_box(ax, corners, color=EGO_COLOR, fill_alpha=0.6, lw=1.5, zorder=6, label="ego")


def _line(ax, xy, valid=None, *, start_origin=True, **kw):
    xy = _np(xy, float)
    if valid is not None:
        xy = np.where(_np(valid, bool)[:, None], xy, np.nan)
    if start_origin:  # plans and GT start at the ego-frame origin (t = 0)
        xy = np.concatenate([np.zeros((1, 2)), xy], axis=0)
    page = to_page(xy)
    return ax.plot(page[:, 0], page[:, 1], **kw)


def plot_bev(
    ax,
    sample: types.Sample,
    plan: types.Plan | None = None,
    *,
    future_box_step: int | None = None,
    forward: tuple[float, float] = (-12.0, 48.0),
    lateral: float = 25.0,
    show_modes: bool = True,
    show_velocities: bool = True,
    dt: float = kbm.DT,
    title: str | None = None,
    legend: bool = True,
):
    """Bird's-eye view of one frame: map, agents, ego, GT future, every mode and the chosen plan.

    Args:
      ax: a matplotlib Axes.
      sample: one `types.Sample` (no batch dims; numpy or jax leaves).
      plan: one `types.Plan` or None: every mode faint, the chosen mode bold.
      future_box_step: draw the GT boxes of future step k (time (k+1) dt) dashed; None for none.
      forward: m, (min, max) ego x shown, drawn upward.
      lateral: m, |ego y| shown; +y (left) is drawn to the left.
      show_modes: draw all M modes faintly.
      show_velocities: an arrow per moving agent to its position 1 s ahead.
      dt: s per future step (labels the future boxes' time).
    Returns the Axes.
    """
    check_single(sample, plan)
    setup_bev_axes(ax, forward=forward, lateral=lateral)
    draw_map(ax, sample.map)
    draw_agents(ax, sample.agents.boxes, sample.agents.category)
    if show_velocities:
        draw_velocities(ax, sample.agents)
    if future_box_step is not None:
        t = _np(sample.future_boxes.valid).shape[0]
        if not -t <= future_box_step < t:
            raise VizInputError(f"future_box_step={future_box_step} out of range for future_boxes with T={t}")
        k = future_box_step % t
        fb = sample.future_boxes
        pick = types.Boxes(center=_np(fb.center)[k], size=_np(fb.size)[k], yaw=_np(fb.yaw)[k], valid=_np(fb.valid)[k])
        # Future GT boxes carry no category in the sample: draw them in one neutral colour.
        for j, i in enumerate(np.flatnonzero(_np(pick.valid, bool))):
            corners = box_corners(pick.center[i], pick.size[i], pick.yaw[i])
            _draw_box(
                ax,
                corners,
                color="#444444",
                fill_alpha=0.0,
                lw=0.8,
                ls="--",
                zorder=2,
                heading=False,
                label=f"GT boxes at t={(k + 1) * dt:g} s" if j == 0 else None,
            )
    draw_ego(ax)
    hist = sample.ego_history
    _line(
        ax,
        hist.xy,
        hist.valid,
        start_origin=False,
        color=GT_COLOR,
        lw=1.0,
        ls=":",
        marker=".",
        ms=3,
        zorder=7,
        label="ego history",
    )
    fut = sample.future
    _line(ax, fut.xy, fut.valid, color=GT_COLOR, lw=2.0, marker="o", ms=3.5, zorder=8, label="GT future")
    if plan is not None:
        modes = _np(plan.modes, float)
        chosen_mode = int(_np(plan.chosen_mode))
        if show_modes:
            for m in range(modes.shape[0]):
                if m == chosen_mode:
                    continue
                _line(
                    ax,
                    modes[m],
                    color=MODE_COLOR,
                    lw=0.7,
                    alpha=0.35,
                    zorder=8,
                    label="other modes" if m == (1 if chosen_mode == 0 else 0) else None,
                )
        _line(ax, plan.chosen, color=PLAN_COLOR, lw=3.0, marker="o", ms=4, zorder=9, label=f"plan (mode {chosen_mode})")
    if title:
        ax.set_title(title)
    if legend:  # below the axes, clear of the scene
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), fontsize=7, framealpha=0.85, ncol=4)
    return ax
