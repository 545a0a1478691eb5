"""The one place a simulated planning sample is cut: a logged record re-expressed in the simulated ego frame.

`sample_record` takes the store record of the current keyframe (in the
logged ego's frame) and returns a record of the same keys in the frame of
the *simulated* ego: the agents, the GT boxes and the map move by the rigid
transform from the logged to the simulated pose, the ego history comes from
the simulated past, the ego status from the simulated state. Keys it does
not know (a field added to the schema later, e.g. timestamps of the history)
are copied unchanged, which is right for every frame-free field.
"""

from __future__ import annotations

import numpy as np

from nsjax import vocab
from nsjax.data import schema
from nsjax.sim import frames


def _points(record, key, valid, log_pose, sim_pose):
    out = frames.change_frame(np.asarray(record[key], np.float64), log_pose, sim_pose)
    return np.where(np.asarray(valid, bool)[..., None], out, 0.0).astype(np.float32)


def _yaw(record, key, valid, log_pose, sim_pose):
    out = frames.wrap(np.asarray(record[key], np.float64) + log_pose[2] - sim_pose[2])
    return np.where(np.asarray(valid, bool), out, 0.0).astype(np.float32)


def sample_record(
    record: dict, sim_pose, history_pose, history_valid, speed: float, acceleration: float, yaw_rate: float
) -> dict:
    """The record of the current keyframe as seen from the simulated ego.

    Args:
      record: store record (keys of `nsjax.data.schema`) of the logged keyframe.
      sim_pose: (3,) global (x, y, yaw) of the simulated ego.
      history_pose: (H, 3) global poses of the simulated ego at -H*dt ... -dt
        (before the simulation started: the logged ones).
      history_valid: (H,) bool.
      speed, acceleration, yaw_rate: the simulated ego status (m/s, m/s^2, rad/s).
    Returns:
      a record dict with the same keys.
    """
    log_pose = np.asarray(record["ego_pose"], np.float64)
    sim_pose = np.asarray(sim_pose, np.float64)
    out = dict(record)
    out["ego_pose"] = sim_pose.copy()
    hv = np.asarray(history_valid, bool)
    hist = np.asarray(history_pose, np.float64)
    out["ego_history.xy"] = np.where(hv[:, None], frames.to_local(hist[:, :2], sim_pose), 0.0).astype(np.float32)
    out["ego_history.yaw"] = np.where(hv, frames.wrap(hist[:, 2] - sim_pose[2]), 0.0).astype(np.float32)
    out["ego_history.valid"] = hv.copy()
    out["ego_state.speed"] = np.asarray(speed, np.float32)
    out["ego_state.acceleration"] = np.asarray(acceleration, np.float32)
    out["ego_state.yaw_rate"] = np.asarray(yaw_rate, np.float32)
    out["ego_state.valid"] = np.asarray(True)
    out["future.xy"] = _points(record, "future.xy", record["future.valid"], log_pose, sim_pose)
    out["future.yaw"] = _yaw(record, "future.yaw", record["future.valid"], log_pose, sim_pose)
    out["agents.boxes.center"] = _points(record, "agents.boxes.center", record["agents.valid"], log_pose, sim_pose)
    out["agents.boxes.yaw"] = _yaw(record, "agents.boxes.yaw", record["agents.valid"], log_pose, sim_pose)
    vel = frames.rotate(np.asarray(record["agents.velocity"], np.float64), log_pose[2] - sim_pose[2])
    out["agents.velocity"] = np.where(np.asarray(record["agents.valid"], bool)[:, None], vel, 0.0).astype(np.float32)
    out["future_boxes.center"] = _points(
        record, "future_boxes.center", record["future_boxes.valid"], log_pose, sim_pose
    )
    out["future_boxes.yaw"] = _yaw(record, "future_boxes.yaw", record["future_boxes.valid"], log_pose, sim_pose)
    out["map.points"] = _points(record, "map.points", record["map.valid"], log_pose, sim_pose)
    return out


def route_command(logged_pose: np.ndarray, sim_xy, speed: float) -> int:
    """The nuScenes command (`vocab.command_from_lateral_offset`) of the simulated ego from the logged route
    at its own place.

    The route is the polyline of the log's keyframe poses (K, 3) global (x, y, yaw). The ego's place is its
    projection onto it; the command's point lies ahead of that place along the route by the distance the
    log covered in its next COMMAND_STEPS keyframes from there, or by the ego's own `speed` (m/s) over that
    time where that is further; its lateral offset is taken in the log's frame at the place (so the ego's
    own offset from the log's path does not read as a turn). At a logged pose at the logged speed this is
    the store's command (the rule on the 3 s future); an ego that falls behind or runs ahead of the log gets
    the route where it is, not where the log was at the same time (the command the log had 3 s before a
    junction it reached earlier is no instruction for an ego 20 m short of it; NAVSIM's commands come
    from the route at the ego's position), and a faster one hears of a turn as early in time as the log did."""
    pose = np.asarray(logged_pose, np.float64)
    xy = pose[:, :2]
    if len(xy) == 1:
        return vocab.COMMANDS.index("straight")
    seg = np.diff(xy, axis=0)  # (K-1, 2)
    length = np.linalg.norm(seg, axis=1)
    arc = np.r_[0.0, np.cumsum(length)]  # (K,) m along the route at each keyframe
    rel = np.asarray(sim_xy, np.float64)[:2] - xy[:-1]
    t = np.clip((rel * seg).sum(1) / np.maximum(length**2, 1e-12), 0.0, 1.0)
    j = int(np.argmin(np.linalg.norm(rel - t[:, None] * seg, axis=1)))
    s = arc[j] + t[j] * length[j]
    # the log's time at the place: of keyframes standing at it, the last (where the log moves off)
    frame = float(np.interp(s, arc, np.arange(len(arc)))) if arc[-1] > arc[0] else 0.0
    at = np.flatnonzero(np.abs(arc - s) < 1e-6)
    if len(at):
        frame = float(at[-1])
    ahead_logged = float(np.interp(min(frame + vocab.COMMAND_STEPS, len(arc) - 1), np.arange(len(arc)), arc)) - s
    ahead = max(ahead_logged, max(float(speed), 0.0) * vocab.COMMAND_STEPS * vocab.KEYFRAME_DT)
    target = np.array([np.interp(min(s + ahead, arc[-1]), arc, xy[:, k]) for k in range(2)])
    base = xy[j] + t[j] * seg[j]
    yaw = pose[int(round(frame)), 2]
    lateral = -np.sin(yaw) * (target[0] - base[0]) + np.cos(yaw) * (target[1] - base[1])
    return int(vocab.command_from_lateral_offset(lateral))


def batch_sample(records: list[dict], indices):
    """A batched `nsjax.types.Sample` (leading S) from per-scene sample records."""
    return schema.sample_from_arrays(
        schema.stack([{k: v for k, v in r.items() if k not in schema.STRING_KEYS} for r in records]),
        np.asarray(indices, np.int32),
    )
