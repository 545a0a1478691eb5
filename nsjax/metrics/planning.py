"""nuScenes open-loop planning metrics: L2, collision rate and TPC.

One vectorised entry point, `evaluate_planning`, over all N samples at once
(no Python loop over samples). It runs in numpy float64 on the host: an
evaluation is one pass over a split whose size changes from call to call,
so a jitted version would recompile each time (seconds) to save tens of
milliseconds, and float64 keeps the box tests exact. The per-step kernels
in `nsjax.metrics.geometry` are the same code under `jax.jit`.

Protocols (docs/metrics.md; docs/design.md, "Contracts between the parts"):

"stp3" (SparseDrive / MomAD / VAD):
  * samples whose GT future is not valid at every step are skipped;
  * per-step curves e[k] are means over the N evaluated samples;
    "@H s" is mean(e[0 : H/dt]) (a running mean over horizons);
  * collision at step k: the ego box (4.084 x 1.85 m, centre 0.5 m ahead
    along the heading from `trajectory_headings`) overlaps or touches a
    valid GT agent box of step k, and the GT trajectory's box does not;
    rate = count / N (N includes samples whose GT collides), in percent.
"uniad": no sample is skipped; a step whose GT is invalid contributes zero
  to every numerator but its sample stays in the denominator, and "@H s" is
  the single value e[H/dt - 1].

TPC (trajectory prediction consistency), per step the distance between
this sample's plan and a previous plan, aggregated like L2:
"momad": MomAD's code: the previous *evaluated* sample's plan, zeros for
  the first one, never reset at scene boundaries, no ego-motion
  compensation.
"scene": the previous sample of the same scene (none at a scene start),
  its plan moved into the current ego frame with `ego_pose` and shifted
  one step (previous step k+1 and current step k are the same instant,
  consecutive samples being dt apart), so only T-1 steps overlap: "@H s"
  averages the overlapping steps below H, and a "uniad" value at step T-1
  is NaN (and so is the "uniad" tpc_avg that includes it). Samples without a predecessor are left out of the TPC mean.
"Avg" is the mean of the "@H s" values for H in `avg_seconds` (1, 2, 3).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import numpy as np

from nsjax import kbm, vocab
from nsjax.metrics import geometry

PROTOCOLS = ("stp3", "uniad")
TPC_MODES = ("momad", "scene")
AVG_SECONDS = (1, 2, 3)  # s, the horizons averaged into "Avg" by every paper
DT = kbm.DT  # s, nuScenes keyframe interval (declared in nsjax.kbm)


class MetricsInputError(ValueError):
    """Inputs of a metric are malformed; the message names the field and the rule."""


# ----------------------------------------------------------------------------
# Input checks.


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise MetricsInputError(message)


def _as_bool(name: str, x, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(x)
    _check(a.shape == shape, f"{name}: shape {a.shape}, expected {shape}")
    if a.dtype != np.bool_:
        _check(
            np.issubdtype(a.dtype, np.integer) and bool(np.all((a == 0) | (a == 1))),
            f"{name}: dtype {a.dtype}, expected bool (or integer 0/1)",
        )
        a = a.astype(bool)
    return a


def _as_float(name: str, x, ndim: int, last: int | None) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    _check(a.ndim == ndim, f"{name}: shape {a.shape} has {a.ndim} dims, expected {ndim}")
    if last is not None:
        _check(a.shape[-1] == last, f"{name}: shape {a.shape}, last dim must be {last}")
    return a


def _validate(pred, gt, gt_valid, agent_boxes, agent_valid, scene_index, ego_pose, agent_category):
    pred = _as_float("pred", pred, 3, 2)
    n, t, _ = pred.shape
    _check(n > 0 and t > 0, f"pred: shape {pred.shape}, need N > 0 samples and T > 0 steps")
    gt = _as_float("gt", gt, 3, 2)
    _check(gt.shape == pred.shape, f"gt: shape {gt.shape} != pred {pred.shape}")
    gt_valid = _as_bool("gt_valid", gt_valid, (n, t))
    agent_boxes = _as_float("agent_boxes", agent_boxes, 4, 5)
    _check(agent_boxes.shape[:2] == (n, t), f"agent_boxes: shape {agent_boxes.shape}, expected ({n}, {t}, A, 5)")
    a = agent_boxes.shape[2]
    agent_valid = _as_bool("agent_valid", agent_valid, (n, t, a))
    scene = np.asarray(scene_index)
    _check(scene.shape == (n,), f"scene_index: shape {scene.shape}, expected ({n},)")
    _check(np.issubdtype(scene.dtype, np.integer), f"scene_index: dtype {scene.dtype}, expected integer")
    # Each scene's samples must be one contiguous run (ordered by time).
    starts = np.concatenate([[True], scene[1:] != scene[:-1]])
    _check(
        len(np.unique(scene)) == int(starts.sum()),
        "scene_index: samples of a scene must be contiguous (sorted by scene, then time)",
    )
    _check(bool(np.all(np.isfinite(pred))), "pred: non-finite values")
    _check(bool(np.all(np.isfinite(gt[gt_valid]))), "gt: non-finite values at valid steps")
    finite = np.isfinite(agent_boxes).all(axis=-1)
    _check(bool(np.all(finite | ~agent_valid)), "agent_boxes: non-finite values in valid boxes")
    positive = (agent_boxes[..., 2] > 0) & (agent_boxes[..., 3] > 0)
    _check(bool(np.all(positive | ~agent_valid)), "agent_boxes: valid boxes need positive length and width")
    if ego_pose is not None:
        ego_pose = _as_float("ego_pose", ego_pose, 2, 3)
        _check(ego_pose.shape == (n, 3), f"ego_pose: shape {ego_pose.shape}, expected ({n}, 3)")
        _check(bool(np.all(np.isfinite(ego_pose))), "ego_pose: non-finite values")
    if agent_category is not None:
        agent_category = np.asarray(agent_category)
        shape, dtype = agent_category.shape, agent_category.dtype
        _check(shape == (n, t, a), f"agent_category: shape {shape}, expected {(n, t, a)}")
        _check(np.issubdtype(dtype, np.integer), f"agent_category: dtype {dtype}, expected integer")
    return pred, gt, gt_valid, agent_boxes, agent_valid, scene.astype(np.int64), starts, ego_pose, agent_category


def _class_filter(agent_valid, agent_category, classes):
    """Restricts agent_valid to `classes`; returns (mask, provenance label)."""
    if classes is None:
        return agent_valid, "all"
    names = tuple(classes)
    for c in names:
        _check(c in vocab.CATEGORIES, f"classes: unknown category {c!r}; expected names from {list(vocab.CATEGORIES)}")
    if set(names) == set(vocab.CATEGORIES):
        return agent_valid, "all"
    _check(agent_category is not None, f"classes={list(names)} needs agent_category (N, T, A) to filter by")
    keep = np.isin(agent_category, [vocab.CATEGORIES.index(c) for c in names])
    return agent_valid & keep, list(names)


# ----------------------------------------------------------------------------
# Per-sample terms (N, T) and their aggregation.


def hold_last_valid(traj: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N, T, 2) with each invalid step replaced by the last valid position (origin before any)."""
    n, t, _ = traj.shape
    idx = np.where(valid, np.arange(t)[None, :], -1)
    idx = np.maximum.accumulate(idx, axis=1)
    padded = np.concatenate([np.zeros((n, 1, 2)), traj], axis=1)  # index 0 = origin
    return np.take_along_axis(padded, (idx + 1)[..., None], axis=1)


def previous_evaluated(evaluated: np.ndarray) -> np.ndarray:
    """(N,) index of the last evaluated sample before each one, -1 if none."""
    n = evaluated.shape[0]
    idx = np.where(evaluated, np.arange(n), -1)
    last = np.maximum.accumulate(idx)
    return np.concatenate([[-1], last[:-1]])


def to_current_frame(plan_prev: np.ndarray, pose_prev: np.ndarray, pose_cur: np.ndarray) -> np.ndarray:
    """Moves (N, T, 2) points from the frames of poses `pose_prev` (N, 3) into those of `pose_cur` (N, 3)."""
    c, s = np.cos(pose_prev[:, 2])[:, None], np.sin(pose_prev[:, 2])[:, None]
    gx = pose_prev[:, 0:1] + c * plan_prev[..., 0] - s * plan_prev[..., 1]
    gy = pose_prev[:, 1:2] + s * plan_prev[..., 0] + c * plan_prev[..., 1]
    dx, dy = gx - pose_cur[:, 0:1], gy - pose_cur[:, 1:2]
    c, s = np.cos(pose_cur[:, 2])[:, None], np.sin(pose_cur[:, 2])[:, None]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def _tpc_terms(pred, evaluated, step_mask, starts, ego_pose, tpc_mode):
    """Per-sample TPC distances (N, K), their mask (N, K) and the sample set (N,)."""
    if tpc_mode == "momad":
        prev = previous_evaluated(evaluated)
        prev_plan = np.where((prev >= 0)[:, None, None], pred[np.maximum(prev, 0)], 0.0)
        dist = np.linalg.norm(pred - prev_plan, axis=-1)
        return dist, step_mask, evaluated
    _check(ego_pose is not None, 'ego_pose: required (N, 3) global x, y, yaw for tpc_mode="scene"')
    has_prev = ~starts
    prev = np.maximum(np.arange(pred.shape[0]) - 1, 0)
    moved = to_current_frame(pred[prev], ego_pose[prev], ego_pose)
    dist = np.linalg.norm(pred[:, :-1] - moved[:, 1:], axis=-1)  # (N, T-1)
    members = evaluated & has_prev
    return dist, step_mask[:, :-1] & members[:, None], members


def _curve(values: np.ndarray, mask: np.ndarray, members: np.ndarray) -> np.ndarray:
    """Per-step mean over the member samples; masked steps count in the denominator."""
    count = int(members.sum())
    if count == 0:
        return np.full(values.shape[1], np.nan)
    return np.where(mask, values, 0.0).sum(axis=0) / count


def _steps_in(seconds: float, dt: float) -> int:
    return int(math.floor(seconds / dt + 1e-9))


def _at_horizon(curve: np.ndarray, steps: int, protocol: str) -> float:
    if protocol == "uniad":
        return float(curve[steps - 1]) if steps <= len(curve) else math.nan
    part = curve[: min(steps, len(curve))]
    return float(part.mean()) if len(part) else math.nan


def _summarise(name: str, curve, horizons, avg_seconds, dt, protocol, scale=1.0) -> dict:
    out = {}
    for h in horizons:
        out[f"{name}_{h}s"] = scale * _at_horizon(curve, _steps_in(h, dt), protocol)
    picked = [out[f"{name}_{h}s"] for h in avg_seconds if h in horizons]
    out[f"{name}_avg"] = float(np.mean(picked)) if picked else math.nan
    return out


def evaluate_planning(
    pred,
    gt,
    gt_valid,
    agent_boxes,
    agent_valid,
    scene_index,
    *,
    protocol: str = "stp3",
    tpc_mode: str = "momad",
    ego_pose=None,
    dt: float = DT,
    agent_category=None,
    classes: Sequence[str] | None = None,
    avg_seconds: Sequence[int] = AVG_SECONDS,
    ego_length: float = geometry.EGO_LENGTH,
    ego_width: float = geometry.EGO_WIDTH,
    ego_forward_offset: float = geometry.EGO_FORWARD_OFFSET,
    stationary_distance: float = geometry.STATIONARY_DISTANCE,
) -> dict:
    """L2, collision rate and TPC of N plans on the nuScenes open-loop protocol.

    Args:
      pred: (N, T, 2) planned positions, m, in each sample's current ego
        frame (x forward, y left); step k is time (k+1)*dt.
      gt: (N, T, 2) ground-truth future positions, same frame.
      gt_valid: (N, T) bool.
      agent_boxes: (N, T, A, 5) GT agent boxes (x, y, length, width, yaw) at
        future step k, in the sample's current ego frame.
      agent_valid: (N, T, A) bool.
      scene_index: (N,) int; a scene's samples are contiguous, ordered by time.
      protocol: "stp3" or "uniad" (module docstring).
      tpc_mode: "momad" or "scene" (module docstring).
      ego_pose: (N, 3) global x, y (m), yaw (rad); needed by tpc_mode="scene".
      dt: s per step.
      agent_category: (N, T, A) int codes of `vocab.CATEGORIES`; needed only
        when `classes` selects a subset.
      classes: category names whose boxes count as obstacles; None = all.
      avg_seconds: horizons (s) averaged into the "_avg" values.
      ego_length, ego_width: m, the ego box.
      ego_forward_offset: m, box centre ahead of the trajectory point.
      stationary_distance: m, below this first-to-last distance the heading is
        straight ahead.

    Returns:
      dict of floats `l2_{h}s` (m), `col_{h}s` (%), `tpc_{h}s` (m) for every
      whole second h <= T*dt, `l2_avg`, `col_avg`, `tpc_avg`; `per_step`
      (the per-step curves before the horizon aggregation); `per_frame`
      ({"collided": (N, T) bool, the plan's box hits an agent the GT's does not
      at that step, False where not evaluated}: which frames the collision rate
      counts, for reports that show them); `provenance`.

    Raises:
      MetricsInputError (a ValueError) naming the field and rule at fault.
    """
    with jax.named_scope("evaluate_planning"):
        _check(protocol in PROTOCOLS, f"protocol: {protocol!r}, expected one of {list(PROTOCOLS)}")
        _check(tpc_mode in TPC_MODES, f"tpc_mode: {tpc_mode!r}, expected one of {list(TPC_MODES)}")
        _check(dt > 0, f"dt: {dt}, must be > 0 s")
        pred, gt, gt_valid, agent_boxes, agent_valid, scene, starts, ego_pose, agent_category = _validate(
            pred, gt, gt_valid, agent_boxes, agent_valid, scene_index, ego_pose, agent_category
        )
        n, t, _ = pred.shape
        horizons = list(range(1, _steps_in(t * dt, 1.0) + 1))
        _check(bool(horizons), f"pred: T={t} steps of dt={dt} s cover no whole second")
        obstacles, classes_used = _class_filter(agent_valid, agent_category, classes)

        if protocol == "stp3":
            evaluated = gt_valid.all(axis=1)
            step_mask = np.broadcast_to(evaluated[:, None], (n, t))
        else:
            evaluated = np.ones(n, dtype=bool)
            step_mask = gt_valid
        num_eval = int(evaluated.sum())
        _check(num_eval > 0, "gt_valid: no sample has a fully valid GT future; nothing to evaluate")

        l2 = np.linalg.norm(pred - gt, axis=-1)
        # Only evaluated samples need the box tests (skipped ones never count).
        box_kw = dict(
            length=ego_length,
            width=ego_width,
            forward_offset=ego_forward_offset,
            stationary_distance=stationary_distance,
        )
        rows = np.flatnonzero(evaluated)
        both = np.stack([pred[rows], hold_last_valid(gt[rows], gt_valid[rows])])  # (2, n_eval, T, 2)
        hits = geometry.trajectory_collisions(both, agent_boxes[rows], obstacles[rows], **box_kw)
        pred_col = np.zeros((n, t), dtype=bool)
        gt_col = np.zeros((n, t), dtype=bool)
        pred_col[rows], gt_col[rows] = hits[0], hits[1]
        collided = pred_col & ~gt_col

        tpc, tpc_mask, tpc_members = _tpc_terms(pred, evaluated, step_mask, starts, ego_pose, tpc_mode)

        curves = {
            "l2": _curve(l2, step_mask, evaluated),
            "col": _curve(collided.astype(np.float64), step_mask, evaluated),
            "tpc": _curve(tpc, tpc_mask, tpc_members),
        }
        result: dict = {}
        result.update(_summarise("l2", curves["l2"], horizons, avg_seconds, dt, protocol))
        result.update(_summarise("col", curves["col"], horizons, avg_seconds, dt, protocol, scale=100.0))
        result.update(_summarise("tpc", curves["tpc"], horizons, avg_seconds, dt, protocol))
        result["per_step"] = {
            "time_s": [dt * (k + 1) for k in range(t)],
            "l2": curves["l2"].tolist(),
            "col": (100.0 * curves["col"]).tolist(),
            "tpc": curves["tpc"].tolist(),
        }
        result["per_frame"] = {"collided": collided & step_mask}
        result["provenance"] = {
            "protocol": protocol,
            "tpc_mode": tpc_mode,
            "num_samples": n,
            "samples_evaluated": num_eval,
            "samples_skipped": n - num_eval,
            "tpc_samples": int(tpc_members.sum()),
            "gt_collision_steps": int((gt_col & step_mask).sum()),
            "ego_box": {
                "length_m": ego_length,
                "width_m": ego_width,
                "forward_offset_m": ego_forward_offset,
                "stationary_distance_m": stationary_distance,
            },
            "classes": classes_used,
            "dt_s": dt,
            "horizons_s": horizons,
            "avg_seconds": [h for h in avg_seconds if h in horizons],
            "num_agents": int(agent_boxes.shape[2]),
        }
        return result
