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


def batch_sample(records: list[dict], indices):
    """A batched `nsjax.types.Sample` (leading S) from per-scene sample records."""
    return schema.sample_from_arrays(
        schema.stack([{k: v for k, v in r.items() if k not in schema.STRING_KEYS} for r in records]),
        np.asarray(indices, np.int32),
    )
