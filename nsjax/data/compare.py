"""Driving statistics of a sample store and their distance between stores (`nsjax data compare`).

Per frame with a complete future (every `future.valid`), in the ego frame of
the current keyframe:
  speed        m/s, ego speed over the last history step: |xy[-1]| / -time[-1]
               (the last history pose is at -dt, the current one at the origin);
  standing     1 if that speed is below `STANDING_SPEED` (the share of frames
               standing still is its mean);
  accel        m/s^2, mean acceleration over the future: the speed of the last
               future step minus that of the first, over the time between the
               two steps' midpoints;
  lateral      m, |y| of the future pose at 3 s (future step 6 at 2 Hz);
  turning      1 if |lateral| > `LATERAL_TURN` (its mean: the share of frames
               that leave the lane within 3 s: turns, lane changes, nudges);
  yaw_rate     rad/s, |heading change| over the 3 s future / 3 s;
  agents_<c>   agents of class c (vocab.CATEGORIES) within the store's agent
               range at the current keyframe (only for stores with agents).
Quantiles are over those frames; the distance between two stores is the 1-D
Wasserstein distance W1 of each statistic's empirical distributions.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from nsjax import io, vocab
from nsjax.data import store as store_lib
from nsjax.data.schema import DataError

STANDING_SPEED = 0.5  # m/s: below it a frame counts as standing still
LATERAL_TURN = 2.0  # m: |lateral offset at 3 s| above it counts as leaving the lane
LATERAL_STEP = 5  # future index of the pose at 3 s (2 Hz, 0-based)
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
CONTINUOUS = ("speed", "accel", "lateral", "yaw_rate")  # statistics whose histograms are plotted
SHARES = ("standing", "turning")
HIST_RANGES = {"speed": (0.0, 16.0), "accel": (-3.0, 3.0), "lateral": (0.0, 12.0), "yaw_rate": (0.0, 0.5)}
UNITS = {"speed": "m/s", "accel": "m/s^2", "lateral": "m", "yaw_rate": "rad/s"}
_KEYS = ("ego_history.xy", "ego_history.time", "ego_history.valid", "future.xy", "future.yaw", "future.time",
         "future.valid", "agents.valid", "agents.category")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class StoreStats:
    """Per-frame statistics of one store.

    Attributes:
      name: a label (the store's directory name).
      values: {statistic: (N,) float64} over the N frames with a complete
        future and a valid last history step; agent counts only when the
        store has agents.
    """

    name: str
    values: dict


def frame_statistics(arrays: dict) -> dict:
    """{statistic: (N,)} from stacked record arrays (leading dim N frames); drops incomplete frames."""
    fut_valid = arrays["future.valid"].astype(bool)
    hist_valid = arrays["ego_history.valid"].astype(bool)
    t_future = arrays["future.time"].shape[-1]
    if t_future <= LATERAL_STEP:
        raise DataError(f"future has {t_future} steps; the statistics need the pose at 3 s (step {LATERAL_STEP + 1})")
    keep = fut_valid.all(-1) & hist_valid[:, -1]
    hist_xy, hist_t = arrays["ego_history.xy"][keep, -1], arrays["ego_history.time"][keep, -1]
    fut_xy, fut_t, fut_yaw = arrays["future.xy"][keep], arrays["future.time"][keep], arrays["future.yaw"][keep]
    speed = np.linalg.norm(hist_xy, axis=-1) / np.maximum(-hist_t, 1e-3)
    pts = np.concatenate([np.zeros_like(fut_xy[:, :1]), fut_xy], axis=1)  # the current pose, then the future
    times = np.concatenate([np.zeros_like(fut_t[:, :1]), fut_t], axis=1)
    step_dt = np.maximum(np.diff(times, axis=1), 1e-3)
    step_speed = np.linalg.norm(np.diff(pts, axis=1), axis=-1) / step_dt
    mid = 0.5 * (times[:, 1:] + times[:, :-1])
    accel = (step_speed[:, -1] - step_speed[:, 0]) / np.maximum(mid[:, -1] - mid[:, 0], 1e-3)
    lateral = np.abs(fut_xy[:, LATERAL_STEP, 1])
    yaw_rate = np.abs(np.arctan2(np.sin(fut_yaw[:, LATERAL_STEP]), np.cos(fut_yaw[:, LATERAL_STEP]))) / np.maximum(
        fut_t[:, LATERAL_STEP], 1e-3
    )
    out = {"speed": speed, "standing": (speed < STANDING_SPEED).astype(np.float64), "accel": accel, "lateral": lateral,
           "turning": (lateral > LATERAL_TURN).astype(np.float64), "yaw_rate": yaw_rate}  # fmt: skip
    if arrays["agents.valid"].shape[-1] > 0:
        valid = arrays["agents.valid"][keep].astype(bool)
        cat = arrays["agents.category"][keep]
        for code, name in enumerate(vocab.CATEGORIES):
            out[f"agents_{name}"] = (valid & (cat == code)).sum(-1).astype(np.float64)
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


def store_statistics(path, *, scenes=None) -> StoreStats:
    """StoreStats of the store at `path`; `scenes`: keep only frames whose scene_token is in it."""
    store = store_lib.open_store(path)
    if len(store) == 0:
        raise DataError(f"{path}: the store has no samples")
    records = store.records(np.arange(len(store)))
    if scenes is not None:
        records = [r for r in records if str(r["scene_token"]) in scenes]
        if not records:
            raise DataError(f"{path}: no sample of the scenes {sorted(scenes)}")
    arrays = {k: np.stack([r[k] for r in records]) for k in _KEYS}
    values = frame_statistics(arrays)
    if len(values["speed"]) == 0:
        raise DataError(f"{path}: no frame with a complete future")
    return StoreStats(store_label(path), values)


def store_label(path) -> str:
    """A store's directory name, or its parent's for the `.../NAME/store` layout the training inputs use."""
    p = pathlib.Path(path).resolve()
    return p.parent.name if p.name == "store" else p.name


def wasserstein_1d(a, b) -> float:
    """W1 between the empirical distributions of samples a and b: the integral of |F_a - F_b|."""
    a, b = np.sort(np.asarray(a, np.float64)), np.sort(np.asarray(b, np.float64))
    if len(a) == 0 or len(b) == 0:
        raise ValueError("wasserstein_1d needs two non-empty samples")
    grid = np.concatenate([a, b])
    grid.sort()
    cdf_a = np.searchsorted(a, grid[:-1], side="right") / len(a)
    cdf_b = np.searchsorted(b, grid[:-1], side="right") / len(b)
    return float(np.sum(np.abs(cdf_a - cdf_b) * np.diff(grid)))


def summary(stats: StoreStats) -> dict:
    """{statistic: {"mean", "q05".."q95", "n"}} of one store."""
    out = {}
    for k, v in stats.values.items():
        q = np.quantile(v, QUANTILES)
        out[k] = {
            "mean": float(v.mean()),
            "n": int(len(v)),
            **{f"q{round(p * 100):02d}": float(x) for p, x in zip(QUANTILES, q)},
        }
    return out


def compare(a: StoreStats, b: StoreStats) -> dict:
    """{statistic: W1(a, b)} over the statistics both stores have."""
    return {k: wasserstein_1d(a.values[k], b.values[k]) for k in a.values if k in b.values}


def format_table(stats: list[StoreStats], pairs=None) -> str:
    """A markdown table: one row per statistic, one column per store, then one W1 column per pair (i, j) of
    store indices (default: every store against the first)."""
    pairs = [(i, 0) for i in range(1, len(stats))] if pairs is None else list(pairs)
    sums = [summary(s) for s in stats]
    head = (
        "| statistic | "
        + " | ".join(s.name for s in stats)
        + " | "
        + " | ".join(f"W1 {stats[i].name} vs {stats[j].name}" for i, j in pairs)
        + " |"
    )
    lines = [head, "|" + "---|" * (1 + len(stats) + len(pairs))]
    keys = list(dict.fromkeys(k for s in stats for k in s.values))  # every statistic any store has, first seen first
    for k in keys:
        if k in SHARES:
            cells = [f"{100 * s[k]['mean']:.1f} %" if k in s else "-" for s in sums]
            label = {"standing": f"frames standing still (< {STANDING_SPEED:g} m/s)",
                     "turning": f"frames with \\|lateral at 3 s\\| > {LATERAL_TURN:g} m"}[k]  # fmt: skip
        elif k.startswith("agents_"):
            cells = [f"{s[k]['mean']:.2f} (median {s[k]['q50']:.0f})" if k in s else "-" for s in sums]
            label = f"{k[len('agents_') :]} agents per frame, mean"
        else:
            cells = [
                " / ".join(f"{s[k][q]:.2f}" for q in ("q05", "q25", "q50", "q75", "q95")) if k in s else "-"
                for s in sums
            ]
            label = f"{k} ({UNITS[k]}), 5 / 25 / 50 / 75 / 95 %"
        dists = [f"{wasserstein_1d(stats[i].values[k], stats[j].values[k]):.3f}" if k in stats[i].values and k in stats[j].values else "-"
                 for i, j in pairs]  # fmt: skip
        lines.append(f"| {label} | " + " | ".join(cells) + " | " + " | ".join(dists) + " |")
    lines.append("| frames | " + " | ".join(str(len(s.values["speed"])) for s in stats) + " |" + " |" * len(pairs))
    return "\n".join(lines)


def plot_histograms(stats: list[StoreStats], path) -> pathlib.Path:
    """Overlaid density histograms of CONTINUOUS (and agent counts when all stores have them) as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agents = dict.fromkeys(k for s in stats for k in s.values if k.startswith("agents_"))
    keys = list(CONTINUOUS) + [k for k in agents if any(k in s.values and s.values[k].max() > 0 for s in stats)]
    cols = 4
    rows = (len(keys) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    for ax, k in zip(axes.flat, keys):
        if k in HIST_RANGES:
            bins = np.linspace(*HIST_RANGES[k], 41)
        else:
            top = max(float(s.values[k].max()) for s in stats if k in s.values)
            bins = np.arange(-0.5, top + 1.5, max(1.0, np.ceil((top + 1) / 40)))
        for s in stats:
            if k not in s.values:
                ax.plot([], [], label=s.name)  # keeps each store's colour the same in every panel
                continue
            ax.hist(
                np.clip(s.values[k], bins[0], bins[-1]),
                bins=bins,
                density=True,
                histtype="step",
                linewidth=1.5,
                label=s.name,
            )
        ax.set_title(k + (f" ({UNITS[k]})" if k in UNITS else " (per frame)"), fontsize=9)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    io.atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=80))
    plt.close(fig)
    return path
