"""Bird's-eye animation of one simulated scene (GIF, matplotlib's PillowWriter), one frame per replanning step.

Drawn: the drivable area (grey), the logged ego path (dashed) and the logged
ego box (outline), the simulated ego box (blue) with its 10 Hz trail and its
current plan (orange), the logged agents (red: vehicles, pedestrians and
cyclists; brown: static objects), and the step's time and decision.
`save_png` draws the same in one still of the whole rollout (a run's report
page shows it where no GIF was made: ~0.3 s a scene instead of ~10 s).
"""

from __future__ import annotations

import pathlib
import tempfile

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import shapely  # noqa: E402
from matplotlib import animation  # noqa: E402
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402

from nsjax import io, vocab  # noqa: E402
from nsjax.sim import metrics  # noqa: E402
from nsjax.sim.dynamics import SIM_DT, SUBSTEPS  # noqa: E402

VIEW = 40.0  # m, half-width of the view around the simulated ego
STATIC = [vocab.CATEGORIES.index(c) for c in metrics.STATIC_CATEGORIES]


def _polygons(geometry):
    if geometry is None:
        return []
    parts = getattr(geometry, "geoms", [geometry])
    return [np.asarray(p.exterior.coords) for p in parts if isinstance(p, shapely.Polygon) and not p.is_empty]


def save_gif(scene, rollout, path, *, fps: int = 4, dpi: int = 70) -> pathlib.Path:
    """Writes the animation of `rollout` (of `scene`) to `path` and returns it."""
    path = pathlib.Path(path)
    fig, ax = plt.subplots(figsize=(5, 5))
    for ring in _polygons(scene.drivable):
        ax.add_patch(PolygonPatch(ring, closed=True, facecolor="0.88", edgecolor="0.75", lw=0.5, zorder=0))
    logged = scene.ego_pose[rollout.start : rollout.stop + 1]
    ax.plot(logged[:, 0], logged[:, 1], "k--", lw=0.8, zorder=1, label="logged ego")
    (trail,) = ax.plot([], [], color="tab:blue", lw=1.2, zorder=3, label="simulated ego")
    (plan_line,) = ax.plot([], [], "o-", color="tab:orange", ms=2.5, lw=1.0, zorder=4, label="plan")
    dynamic = []
    title = ax.set_title("", fontsize=8)
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=6)
    boxes, _, valid, category = metrics.agents_at_sim_steps(scene, rollout.start, len(rollout.ego))

    def draw(k):
        for p in dynamic:
            p.remove()
        dynamic.clear()
        m = k * SUBSTEPS
        ego = rollout.ego[m]
        trail.set_data(rollout.ego[: m + 1, 0], rollout.ego[: m + 1, 1])
        if k < len(rollout.plans):
            plan = np.concatenate([ego[None, :2], rollout.plans[k]], axis=0)
            plan_line.set_data(plan[:, 0], plan[:, 1])
        for corners, colour in ((metrics.box_corners(metrics.ego_boxes(rollout.ego[m : m + 1]))[0], "tab:blue"),):
            dynamic.append(ax.add_patch(PolygonPatch(corners, closed=True, facecolor=colour, alpha=0.8, zorder=5)))
        log_pose = scene.ego_pose[min(rollout.start + k, len(scene) - 1)]
        log_box = metrics.box_corners(metrics.ego_boxes(np.r_[log_pose[:2], 0.0, log_pose[2]][None]))[0]
        dynamic.append(ax.add_patch(PolygonPatch(log_box, closed=True, fill=False, edgecolor="k", lw=0.8, zorder=5)))
        for b, c in zip(boxes[m][valid[m]], category[m][valid[m]]):
            colour = "tab:brown" if c in STATIC else "tab:red"
            dynamic.append(
                ax.add_patch(PolygonPatch(metrics.box_corners(b), closed=True, facecolor=colour, alpha=0.6, zorder=2))
            )
        ax.set_xlim(ego[0] - VIEW, ego[0] + VIEW)
        ax.set_ylim(ego[1] - VIEW, ego[1] + VIEW)
        decision = rollout.decisions[k] if k < len(rollout.decisions) and rollout.decisions[k] else ""
        title.set_text(
            f"{scene.scene_token[:8]}  t = {k * vocab.KEYFRAME_DT:4.1f} s  v = {ego[2]:4.1f} m/s  {decision}"
        )
        return []

    anim = animation.FuncAnimation(fig, draw, frames=len(rollout.plans) + 1, blit=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch:  # matplotlib writes a GIF only to a named .gif file
        drawn = pathlib.Path(scratch) / "anim.gif"
        anim.save(drawn, writer=animation.PillowWriter(fps=fps), dpi=dpi)
        io.write_bytes(path, drawn.read_bytes())
    plt.close(fig)
    return path


def save_png(scene, rollout, path, *, mark_s: float | None = None, dpi: int = 70) -> pathlib.Path:
    """A still of the whole rollout, for a report page without the (slower) GIF: the drivable area, the logged
    ego path, the simulated path, the ego and the logged agents at `mark_s` (s from the start; an event such as
    the first at-fault contact, drawn as a red star) or at the end, and the plan made just before then."""
    path = pathlib.Path(path)
    n = len(rollout.ego) - 1
    m = n if mark_s is None else int(np.clip(round(mark_s / SIM_DT), 0, n))
    fig, ax = plt.subplots(figsize=(5, 5))
    for ring in _polygons(scene.drivable):
        ax.add_patch(PolygonPatch(ring, closed=True, facecolor="0.88", edgecolor="0.75", lw=0.5, zorder=0))
    logged = scene.ego_pose[rollout.start : rollout.stop + 1]
    ax.plot(logged[:, 0], logged[:, 1], "k--", lw=0.8, zorder=1, label="logged ego")
    ax.plot(rollout.ego[:, 0], rollout.ego[:, 1], color="tab:blue", lw=1.2, zorder=3, label="simulated ego")
    k = min(m // SUBSTEPS, len(rollout.plans) - 1)
    if k >= 0:
        ax.plot(
            rollout.plans[k][:, 0],
            rollout.plans[k][:, 1],
            "o-",
            color="tab:orange",
            ms=2.5,
            lw=1.0,
            zorder=4,
            label="plan",
        )
    boxes, _, valid, category = metrics.agents_at_sim_steps(scene, rollout.start, len(rollout.ego))
    for b, c in zip(boxes[m][valid[m]], category[m][valid[m]]):
        colour = "tab:brown" if c in STATIC else "tab:red"
        ax.add_patch(PolygonPatch(metrics.box_corners(b), closed=True, facecolor=colour, alpha=0.6, zorder=2))
    ego = rollout.ego[m]
    ax.add_patch(
        PolygonPatch(
            metrics.box_corners(metrics.ego_boxes(rollout.ego[m : m + 1]))[0],
            closed=True,
            facecolor="tab:blue",
            alpha=0.8,
            zorder=5,
        )
    )
    if mark_s is not None:
        ax.plot([ego[0]], [ego[1]], marker="*", color="red", ms=14, zorder=6, label=f"event at {mark_s:.1f} s")
    xy = np.concatenate([rollout.ego[:, :2], logged[:, :2]])
    lo, hi = xy.min(0) - 15.0, xy.max(0) + 15.0
    half = max(hi - lo) / 2
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=6)
    when = "end" if mark_s is None else f"t = {mark_s:.1f} s"
    ax.set_title(f"{scene.scene_token[:8]}  {n * SIM_DT:.1f} s simulated, agents at {when}", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    io.atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=dpi))
    plt.close(fig)
    return path
