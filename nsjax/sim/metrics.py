"""Closed-loop scores after NAVSIM's PDM score (docs/closed_loop.md gives every definition and threshold).

Per scene, on the 10 Hz simulated ego and the logged agents (each keyframe's
boxes moved on by their velocity between keyframes):
  no_at_fault_collision (NC): 0 if the ego box hits a vehicle, pedestrian or
    cyclist while moving, unless the other hit it from behind; 0.5 for such a
    hit on a static object (barrier, cone, other); else 1. Only each agent's
    first contact is judged (agents linked across keyframes by
    `nsjax.sim.reactive.associate`). The minimum over the run.
  drivable_area_compliance (DAC): 1 if all four ego box corners stay on the
    drivable area (`nsjax.sim.world.drivable_area`) at every step, else 0;
    None when the store has no map.
  ego_progress (EP): distance made along the logged route over the log's own,
    capped to [0, 1]; 1 when the log itself moves less than `MIN_PROGRESS`.
  time_to_collision (TTC): 0 if, at any step where the ego moves, projecting
    the ego and the agents ahead at constant velocity for up to `TTC_HORIZON`
    makes the ego box hit an agent ahead of it that it does not already touch; else 1.
  comfort (C): 1 if nuPlan's bounds on longitudinal acceleration, lateral
    acceleration, yaw rate, yaw acceleration, longitudinal jerk and jerk
    magnitude hold at every step (Savitzky-Golay filters as NAVSIM's), else 0.
  score = NC * DAC * (5 TTC + 5 EP + 2 C) / 12 (DAC left out where None).
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy.signal import savgol_filter

from nsjax import vocab
from nsjax.kbm import WHEELBASE
from nsjax.metrics.geometry import EGO_FORWARD_OFFSET, EGO_LENGTH, EGO_WIDTH, boxes_intersect
from nsjax.sim import frames
from nsjax.sim.reactive import associate
from nsjax.sim.dynamics import SIM_DT, SUBSTEPS

STOPPED_SPEED = 0.05  # m/s: below it the ego is stationary (not at fault, no TTC)
MIN_PROGRESS = 5.0  # m: a log moving less than this leaves progress undefined (EP = 1), as NAVSIM
TTC_HORIZON = 1.0  # s
TTC_STEP = 0.1  # s between projections
STATIC_CATEGORIES = ("barrier", "traffic_cone", "other")
STATIC_COLLISION_SCORE = 0.5  # NAVSIM's multiplier for hitting a static object
# nuPlan's ego_is_comfortable bounds
COMFORT_BOUNDS = {
    "min_lon_accel": -4.05,  # m/s^2
    "max_lon_accel": 2.40,  # m/s^2
    "max_abs_lat_accel": 4.89,  # m/s^2
    "max_abs_yaw_rate": 0.95,  # rad/s
    "max_abs_yaw_accel": 1.93,  # rad/s^2
    "max_abs_lon_jerk": 4.13,  # m/s^3
    "max_abs_jerk": 8.37,  # m/s^3
}
# Savitzky-Golay windows (samples at 10 Hz) of NAVSIM's comfort metrics (an even 8 rounded to odd 7)
ACCEL_WINDOW = 7
JERK_WINDOW = 15
YAW_WINDOW = 5
KEYS = ("no_at_fault_collision", "drivable_area_compliance", "ego_progress", "time_to_collision", "comfort", "score")


def ego_boxes(ego: np.ndarray) -> np.ndarray:
    """(N, 5) ego boxes (x, y, length, width, yaw) of the (N, 4) states, centre ahead of the reference point."""
    c = ego[:, :2] + EGO_FORWARD_OFFSET * np.stack([np.cos(ego[:, 3]), np.sin(ego[:, 3])], axis=-1)
    return np.concatenate(
        [c, np.full((len(ego), 1), EGO_LENGTH), np.full((len(ego), 1), EGO_WIDTH), ego[:, 3:4]], axis=-1
    )


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(..., 4, 2) corners of (..., 5) boxes."""
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], np.float64) * 0.5
    local = half * boxes[..., None, 2:4]
    return frames.rotate(local, boxes[..., None, 4]) + boxes[..., None, 0:2]


def agents_at_sim_steps(scene, start: int, num: int):
    """Logged agents at each of `num` 10 Hz steps from keyframe `start`: boxes (num, A, 5), velocity
    (num, A, 2), valid (num, A), category (num, A); between keyframes each box moves at its velocity."""
    m = np.arange(num)
    f = np.minimum(start + m // SUBSTEPS, len(scene) - 1)
    tau = np.where(start + m // SUBSTEPS <= len(scene) - 1, (m % SUBSTEPS) * SIM_DT, 0.0)
    boxes = scene.agent_boxes[f].copy()
    boxes[..., :2] += scene.agent_velocity[f] * tau[:, None, None]
    return boxes, scene.agent_velocity[f], scene.agent_valid[f], scene.agent_category[f]


def _in_ego_frame(ego_box: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, A, 2) points relative to the (N, 5) ego box centres, in the ego's heading frame."""
    return frames.rotate(points - ego_box[:, None, 0:2], -ego_box[:, None, 4])


def first_contacts(contact: np.ndarray, track_ids: np.ndarray | None) -> np.ndarray:
    """(N, A) contacts that are the first with their agent (NAVSIM classifies each agent's first contact only):
    a contact with a track already touched at an earlier step is dropped. Without ids every contact counts."""
    if track_ids is None:
        return contact
    first = np.zeros_like(contact)
    seen: set = set()
    for t in range(contact.shape[0]):
        for a in np.flatnonzero(contact[t]):
            tid = int(track_ids[t, a])
            if tid not in seen:
                first[t, a] = True
        seen.update(int(track_ids[t, a]) for a in np.flatnonzero(contact[t]))
    return first


def collisions(ego, boxes, velocity, valid, category, track_ids=None):
    """(N, A) at-fault multipliers (1 = no at-fault collision) and (N, A) contact of every pair; with
    `track_ids` (N, A) only each agent's first contact is judged."""
    eb = ego_boxes(ego)
    contact = boxes_intersect(eb[:, None, :], boxes) & valid
    judged = first_contacts(contact, track_ids)
    rel = _in_ego_frame(eb, boxes[..., :2])
    from_behind = rel[..., 0] < -0.5 * EGO_LENGTH
    moving = ego[:, 2] > STOPPED_SPEED
    at_fault = judged & moving[:, None] & ~from_behind
    static = np.isin(category, [vocab.CATEGORIES.index(c) for c in STATIC_CATEGORIES])
    return np.where(at_fault, np.where(static, STATIC_COLLISION_SCORE, 0.0), 1.0), contact


def time_to_collision_ok(ego, boxes, velocity, valid, contact) -> bool:
    """Whether no constant-velocity projection within TTC_HORIZON brings the moving ego onto an agent ahead."""
    eb = ego_boxes(ego)
    heading = np.stack([np.cos(ego[:, 3]), np.sin(ego[:, 3])], axis=-1)
    ahead = _in_ego_frame(eb, boxes[..., :2])[..., 0] > 0.0
    candidates = valid & ~contact & ahead & (ego[:, 2] > STOPPED_SPEED)[:, None]
    for dt in np.arange(1, round(TTC_HORIZON / TTC_STEP) + 1) * TTC_STEP:
        e = eb.copy()
        e[:, :2] += heading * ego[:, 2:3] * dt
        b = boxes.copy()
        b[..., :2] += velocity * dt
        if (boxes_intersect(e[:, None, :], b) & candidates).any():
            return False
    return True


def drivable_compliance(ego, drivable) -> tuple[float | None, float | None, float | None]:
    """(DAC in {0, 1}, fraction of steps with all corners on the drivable area, the time in s of the first step
    with a corner off it, None if none); (None, None, None) without a map. The time is what a report marks."""
    if drivable is None:
        return None, None, None
    corners = box_corners(ego_boxes(ego))
    inside = shapely.contains_xy(drivable, corners[..., 0].ravel(), corners[..., 1].ravel()).reshape(corners.shape[:2])
    ok = inside.all(axis=1)
    first_exit = None if ok.all() else round(float(np.argmin(ok)) * SIM_DT, 3)
    return float(ok.all()), float(ok.mean()), first_exit


def ego_progress(ego, logged_xy) -> tuple[float, float, float]:
    """(EP, simulated progress m, logged progress m) along the logged route polyline."""
    route = shapely.LineString(logged_xy) if len(logged_xy) >= 2 and np.ptp(logged_xy, axis=0).max() > 0 else None
    log_len = 0.0 if route is None else float(route.length)
    if route is None or log_len < MIN_PROGRESS:
        sim = 0.0 if route is None else float(route.project(shapely.Point(ego[-1, :2])))
        return 1.0, sim, log_len
    sim = float(route.project(shapely.Point(ego[-1, :2]))) - float(route.project(shapely.Point(ego[0, :2])))
    return float(np.clip(sim / log_len, 0.0, 1.0)), sim, log_len


def _savgol(y, window: int, order: int, deriv: int = 0):
    """The Savitzky-Golay filter of y (..., N) along its last axis (a window longer than the series shrinks)."""
    n = y.shape[-1]
    w = min(window, n - (1 - n % 2))  # odd, at most the series
    if w <= order:
        return np.gradient(y, SIM_DT, axis=-1) if deriv == 1 else (np.zeros_like(y) if deriv else y)
    return savgol_filter(y, w, order, deriv=deriv, delta=SIM_DT, mode="interp", axis=-1)


def comfort_extremes(ego, controls, *, wheelbase: float = WHEELBASE) -> dict:
    """The extreme value (...,) of every comfort quantity of the (..., N + 1, 4) states and the (..., N, 2)
    controls that produced them (`comfort`); leading dims are independent trajectories."""
    v, yaw = ego[..., 2], np.unwrap(ego[..., 3], axis=-1)
    control = np.concatenate([controls[..., :1, :], controls], axis=-2)  # state k was reached under control k - 1
    lon_acc = _savgol(control[..., 0], ACCEL_WINDOW, 2)
    lat_acc = _savgol(v * v * np.tan(control[..., 1]) / wheelbase, ACCEL_WINDOW, 2)
    lon_jerk = _savgol(lon_acc, JERK_WINDOW, 2, deriv=1)
    jerk = _savgol(np.hypot(lon_acc, lat_acc), JERK_WINDOW, 2, deriv=1)
    yaw_rate = _savgol(yaw, YAW_WINDOW, 2, deriv=1)
    yaw_acc = _savgol(yaw, YAW_WINDOW, 3, deriv=2)
    return {"min_lon_accel": lon_acc.min(-1), "max_lon_accel": lon_acc.max(-1),
            "max_abs_lat_accel": np.abs(lat_acc).max(-1), "max_abs_yaw_rate": np.abs(yaw_rate).max(-1),
            "max_abs_yaw_accel": np.abs(yaw_acc).max(-1), "max_abs_lon_jerk": np.abs(lon_jerk).max(-1),
            "max_abs_jerk": np.abs(jerk).max(-1)}  # fmt: skip


def within_comfort(ext: dict):
    """(...,) bool: every extreme of `comfort_extremes` within nuPlan's bounds."""
    ok = True
    for k in COMFORT_BOUNDS:
        ok = ok & _within_bound(ext, k)
    return ok


def failed_comfort_bounds(ext: dict) -> list[str]:
    """The names of the `COMFORT_BOUNDS` that one trajectory's extremes (`comfort_extremes`, scalars) break."""
    return [k for k in COMFORT_BOUNDS if not bool(_within_bound(ext, k))]


def _within_bound(ext: dict, name: str):
    bound = COMFORT_BOUNDS[name]
    return ext[name] >= bound if name.startswith("min") else ext[name] <= bound


def comfort(ego, controls, *, wheelbase: float = WHEELBASE) -> tuple[float, dict]:
    """(C in {0, 1}, the extreme value of every comfort quantity) of the (N + 1, 4) states and the (N, 2)
    controls that produced them. As NAVSIM: the accelerations (the applied ones; lateral = v * yaw rate)
    are smoothed with a Savitzky-Golay filter (`ACCEL_WINDOW`), jerks are its derivative (`JERK_WINDOW`),
    yaw rate and yaw acceleration the filter's derivatives of the heading (`YAW_WINDOW`)."""
    if len(controls) == 0:
        return 1.0, {}
    ext = {k: float(v) for k, v in comfort_extremes(ego, controls, wheelbase=wheelbase).items()}
    return float(within_comfort(ext)), ext


def scene_track_ids(scene) -> np.ndarray:
    """(K, A) track id of every agent slot (`nsjax.sim.reactive.associate`), cached on the scene."""
    if scene.track_ids is None:
        scene.track_ids = associate(scene)
    return scene.track_ids


def combined_score(nc, dac, ttc, ep, c):
    """The score of the module docstring from its sub-scores (scalars or arrays): NC * DAC * (5 TTC + 5 EP + 2 C)
    / 12, DAC left out where None."""
    return nc * (1.0 if dac is None else dac) * (5 * ttc + 5 * ep + 2 * c) / 12


def score_scene(scene, rollout) -> dict:
    """Every sub-score of one simulated scene, and the evidence behind them."""
    ego = rollout.ego
    boxes, velocity, valid, category = agents_at_sim_steps(scene, rollout.start, len(ego))
    if getattr(rollout, "agent_boxes", None) is not None:  # reactive agents: where they really were
        boxes, velocity = rollout.agent_boxes, rollout.agent_velocity
    m = np.arange(len(ego))
    track_ids = scene_track_ids(scene)[np.minimum(rollout.start + m // SUBSTEPS, len(scene) - 1)]
    multipliers, contact = collisions(ego, boxes, velocity, valid, category, track_ids)
    nc = float(multipliers.min()) if multipliers.size else 1.0
    ttc = float(time_to_collision_ok(ego, boxes, velocity, valid, contact))
    dac, dac_fraction, first_exit = drivable_compliance(ego, scene.drivable)
    ep, sim_progress, log_progress = ego_progress(ego, scene.ego_pose[rollout.start : rollout.stop + 1, :2])
    c, extremes = comfort(ego, rollout.controls)
    score = combined_score(nc, dac, ttc, ep, c)
    driven = float(np.linalg.norm(np.diff(ego[:, :2], axis=0), axis=-1).sum())
    at_fault_steps = (multipliers < 1).any(axis=1)
    return {
        "scene_token": scene.scene_token,
        "start_frame": rollout.start,
        "stop_frame": rollout.stop,
        "simulated_seconds": round((len(ego) - 1) * SIM_DT, 3),
        "no_at_fault_collision": nc,
        "drivable_area_compliance": dac,
        "drivable_area_step_fraction": dac_fraction,
        "first_drivable_area_exit_s": first_exit,
        "ego_progress": ep,
        "time_to_collision": ttc,
        "comfort": c,
        "score": score,
        "progress_m": sim_progress,
        "logged_progress_m": log_progress,
        "driven_m": driven,
        "at_fault_collisions": int((multipliers < 1).sum()),  # agents hit at fault (each judged once)
        "first_at_fault_collision_s": None
        if not at_fault_steps.any()
        else round(float(np.argmax(at_fault_steps)) * SIM_DT, 3),
        "comfort_extremes": extremes,
    }


def aggregate(per_scene: list[dict]) -> dict:
    """Means over scenes (DAC over the scenes that have a map; None when none has), collisions per km."""
    out = {"scenes": len(per_scene)}
    for k in KEYS:
        vals = [s[k] for s in per_scene if s[k] is not None]
        out[k] = float(np.mean(vals)) if vals else None
    km = sum(s["driven_m"] for s in per_scene) / 1000.0
    n = sum(s["at_fault_collisions"] for s in per_scene)
    out["at_fault_collisions"] = n
    out["driven_km"] = km
    out["at_fault_collisions_per_km"] = n / km if km > 0 else None
    out["score_excludes_drivable_area"] = any(s["drivable_area_compliance"] is None for s in per_scene)
    out["per_scene"] = per_scene
    return out
