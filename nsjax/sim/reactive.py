"""Reactive agents (`nsjax sim --reactive`): each logged vehicle keeps its logged path but brakes for the ego.

The store has no track ids, so `associate` links each keyframe's agents to
the next keyframe's by predicted position (position + velocity x 0.5 s,
same category, within `MATCH_GATE`; an optimal assignment). A vehicle or
cyclist seen on at least two keyframes and moving (logged speed above
`MOVING_SPEED` somewhere) becomes a reactive agent that moves along the
polyline of its logged positions. Its acceleration is the smaller of
  - following its log: the logged acceleration + `LOG_GAIN` x (logged arc length - own)
    + (logged speed - own speed) / 1 s;
  - where the ego's box centre lies within `PATH_CORRIDOR` of the agent's
    path ahead of it and closer than IDM's desired gap s*: the IDM of the
    synthetic generator (nsjax/data/synthetic.py `idm_accel`) with the ego
    as the leader (desired speed: the logged one);
so without the ego in its way it replays the log, and it never runs ahead
of it. Everything else is replayed from the log.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely
from scipy.optimize import linear_sum_assignment

from nsjax import vocab
from nsjax.data.synthetic_sim import A_MAX, B_COMFORT, HEADWAY, MIN_GAP, idm_accel
from nsjax.metrics.geometry import EGO_LENGTH
from nsjax.sim import frames
from nsjax.sim.dynamics import SIM_DT

MATCH_GATE = 2.5  # m between a predicted and an observed agent position
MOVING_SPEED = 0.5  # m/s
PATH_CORRIDOR = 2.0  # m, lateral distance of the ego from an agent's path for the agent to follow it
LOOK_AHEAD = 60.0  # m along the path
LOG_GAIN = 1.0  # 1/s^2
REACTIVE_CATEGORIES = tuple(vocab.CATEGORIES.index(c) for c in ("vehicle", "cyclist"))


def associate(scene) -> np.ndarray:
    """(K, A) int track id of every agent slot (-1 where invalid)."""
    k, a = scene.agent_valid.shape
    ids = np.full((k, a), -1, np.int64)
    nxt = 0
    for j in np.flatnonzero(scene.agent_valid[0]):
        ids[0, j], nxt = nxt, nxt + 1
    for f in range(1, k):
        prev, cur = np.flatnonzero(scene.agent_valid[f - 1]), np.flatnonzero(scene.agent_valid[f])
        if len(prev) and len(cur):
            pred = scene.agent_boxes[f - 1, prev, :2] + vocab.KEYFRAME_DT * scene.agent_velocity[f - 1, prev]
            cost = np.linalg.norm(pred[:, None] - scene.agent_boxes[f, cur, :2][None], axis=-1)
            cost = np.where(scene.agent_category[f - 1, prev][:, None] == scene.agent_category[f, cur][None], cost, 1e6)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols):
                if cost[r, c] <= MATCH_GATE:
                    ids[f, cur[c]] = ids[f - 1, prev[r]]
        for j in cur:
            if ids[f, j] < 0:
                ids[f, j], nxt = nxt, nxt + 1
    return ids


@dataclasses.dataclass
class Track:
    """One reactive agent: its logged path and its state."""

    frames: np.ndarray  # (n,) keyframes it is seen on
    slots: np.ndarray  # (n,) its agent slot on each
    path: shapely.LineString
    s_log: np.ndarray  # (n,) arc length at each keyframe
    v_log: np.ndarray  # (n,) m/s logged speed
    length: float
    s: float = 0.0
    v: float = 0.0

    def logged(self, t_frame: float) -> tuple[float, float]:
        return float(np.interp(t_frame, self.frames, self.s_log)), float(np.interp(t_frame, self.frames, self.v_log))


def tracks(scene) -> list[Track]:
    ids = associate(scene)
    out = []
    for tid in np.unique(ids[ids >= 0]):
        f, slot = np.nonzero(ids == tid)
        if len(f) < 2 or scene.agent_category[f[0], slot[0]] not in REACTIVE_CATEGORIES:
            continue
        xy = scene.agent_boxes[f, slot, :2]
        step = np.linalg.norm(np.diff(xy, axis=0), axis=-1)
        v_log = np.linalg.norm(scene.agent_velocity[f, slot], axis=-1)
        if v_log.max() < MOVING_SPEED or step.sum() < 1.0:
            continue
        s_log = np.r_[0.0, np.cumsum(step)]
        # extended 50 m along its last heading: braking can only shorten its run, a log can end mid-way
        heading = scene.agent_boxes[f[-1], slot[-1], 4]
        last = xy[-1] - xy[-2] if step[-1] > 1e-3 else np.array([np.cos(heading), np.sin(heading)])
        ext = xy[-1] + 50.0 * last / max(np.linalg.norm(last), 1e-9)
        out.append(
            Track(
                frames=f.astype(np.float64),
                slots=slot,
                path=shapely.LineString(np.vstack([xy, ext])),
                s_log=s_log,
                v_log=v_log,
                length=float(scene.agent_boxes[f[0], slot[0], 2]),
            )
        )
    return out


def desired_gap(v: float, dv: float) -> float:
    """IDM's desired gap s* (m) at speed v and closing speed dv (the synthetic generator's constants)."""
    return MIN_GAP + max(0.0, v * HEADWAY + v * dv / (2 * np.sqrt(A_MAX * B_COMFORT)))


class ReactiveAgents:
    """The reactive agents of one scene, stepped at 10 Hz beside the ego."""

    def __init__(self, scene, start: int):
        self.scene = scene
        self.tracks = tracks(scene)
        for t in self.tracks:
            t.s, t.v = t.logged(start)

    def step(self, time_frames: float, ego: np.ndarray) -> None:
        """Advances every track SIM_DT; `time_frames` the current time in keyframes, ego (4,) global state."""
        ego_point = shapely.Point(ego[:2])
        for t in self.tracks:
            if time_frames < t.frames[0] or time_frames > t.frames[-1]:
                t.s, t.v = t.logged(time_frames + SIM_DT / vocab.KEYFRAME_DT)
                continue
            s_log, v_log = t.logged(time_frames)
            _, v_next = t.logged(time_frames + SIM_DT / vocab.KEYFRAME_DT)
            # the log's own acceleration, plus corrections of the position and speed errors
            a = (v_next - v_log) / SIM_DT + LOG_GAIN * (s_log - t.s) + (v_log - t.v) / 1.0
            s_ego = t.path.project(ego_point)
            if 0.0 < s_ego - t.s < LOOK_AHEAD and t.path.interpolate(s_ego).distance(ego_point) < PATH_CORRIDOR:
                gap = s_ego - t.s - 0.5 * (t.length + EGO_LENGTH)
                if gap < desired_gap(t.v, t.v - ego[2]):  # closer than IDM wants: IDM takes over
                    a = min(a, idm_accel(t.v, max(v_log, t.v, 0.1), gap, t.v - ego[2]))
            t.v = max(t.v + a * SIM_DT, 0.0)
            t.s = t.s + t.v * SIM_DT

    def snapshot(self, frame: int, tau: float):
        """Agents of keyframe `frame`'s slots, `tau` s after it: the logged ones moved on at their velocity, the
        reactive ones at their state. boxes (A, 5), velocity (A, 2), global."""
        frame = min(frame, len(self.scene) - 1)
        boxes = self.scene.agent_boxes[frame].copy()
        vel = self.scene.agent_velocity[frame].copy()
        boxes[:, :2] += vel * tau
        for t in self.tracks:
            hit = np.flatnonzero(t.frames == frame)
            if not len(hit):
                continue
            j = t.slots[hit[0]]
            p = np.asarray(t.path.interpolate(t.s).coords[0])
            q = np.asarray(t.path.interpolate(t.s + 0.5).coords[0])
            yaw = float(np.arctan2(q[1] - p[1], q[0] - p[0])) if np.linalg.norm(q - p) > 1e-6 else boxes[j, 4]
            boxes[j, :2], boxes[j, 4] = p, yaw
            vel[j] = t.v * np.array([np.cos(yaw), np.sin(yaw)])
        return boxes, vel


def record_with_agents(record: dict, boxes: np.ndarray, velocity: np.ndarray) -> dict:
    """The store record with its agents replaced by global `boxes` / `velocity` (expressed in the record's frame)."""
    pose = np.asarray(record["ego_pose"], np.float64)
    valid = np.asarray(record["agents.valid"], bool)
    out = dict(record)
    out["agents.boxes.center"] = np.where(valid[:, None], frames.to_local(boxes[:, :2], pose), 0.0).astype(np.float32)
    out["agents.boxes.yaw"] = np.where(valid, frames.wrap(boxes[:, 4] - pose[2]), 0.0).astype(np.float32)
    out["agents.velocity"] = np.where(valid[:, None], frames.rotate(velocity, -pose[2]), 0.0).astype(np.float32)
    return out
