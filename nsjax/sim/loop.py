"""The closed loop: replan every 0.5 s from the simulated ego, follow the plan at 10 Hz, for every scene at once.

Each scene starts at its first keyframe whose 2 s of ego history are all
in the log and runs to its last keyframe. At every replanning step the
simulator cuts one sample per scene from the simulated pose
(`nsjax.sim.sample.sample_record`), the policy plans (the planner policy
decides with the reasoning engine first, per scene on the host), and
`nsjax.sim.dynamics.track_interval` moves every scene's ego through the
bicycle model in one jitted, vmapped call. Scenes that have reached their
last keyframe stop moving; the others go on. With `perception`
(`nsjax.sim.perception.SimPerception`) the policy sees each sample's agents
through the noise model; the world and the metrics keep the true ones.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np

from nsjax import kbm, vocab
from nsjax.sim import dynamics, frames, reactive as reactive_lib
from nsjax.sim.sample import sample_record
from nsjax.sim.world import LoggedScene, SimInputError


@runtime_checkable
class Policy(Protocol):
    """What the closed loop drives (as nuPlan's AbstractPlanner): `plan(records)` takes one sample record per
    scene, in that scene's simulated ego frame (`nsjax.sim.sample.sample_record`), and returns (S, T, 2) plans,
    point k at (k + 1) * vocab.KEYFRAME_DT s, and one decision label per scene (None where it does not decide).
    The policies are `nsjax.sim.policies.POLICIES`."""

    name: str

    def plan(self, records: list) -> tuple[np.ndarray, list]: ...


@runtime_checkable
class MapReadingPolicy(Policy, Protocol):
    """A policy that reads the scenes (their maps) once before the first step (pdm-closed's drivable area)."""

    def start(self, scenes: list) -> None: ...


@dataclasses.dataclass
class Rollout:
    """One simulated scene.

    Attributes:
      scene_token: the scene.
      start, stop: first and last keyframe index simulated (the ego is at keyframe `stop` at the end).
      ego: (N + 1, 4) global (x, y, v, yaw) at 10 Hz from the start keyframe.
      controls: (N, 2) (a, delta) applied over each 0.1 s.
      plans: (steps, T, 2) global plan of every replanning step.
      decisions: per replanning step, the decision label (None when the policy does not decide).
      agent_boxes, agent_velocity: (N + 1, A, 5) / (N + 1, A, 2) global agents at every 10 Hz step in
        the slots of the current keyframe, with reactive agents (None when replayed from the log).
    """

    scene_token: str
    start: int
    stop: int
    ego: np.ndarray
    controls: np.ndarray
    plans: np.ndarray
    decisions: list
    agent_boxes: np.ndarray | None = None
    agent_velocity: np.ndarray | None = None


def start_frame(scene: LoggedScene) -> int:
    """The first keyframe with the whole ego history in the log (the first frame when none has it)."""
    for i, r in enumerate(scene.records):
        if np.asarray(r["ego_history.valid"], bool).all():
            return i
    return 0


def simulate(scenes: list[LoggedScene], policy: Policy, *, reactive: bool = False, perception=None, progress=None
             ) -> list[Rollout]:  # fmt: skip
    """Runs `policy` closed-loop on every scene, batched; `reactive`: vehicles brake for the ego
    (`nsjax.sim.reactive`); `perception`: what the policy sees of the agents (`nsjax.sim.perception`; None:
    the true agents); `progress(step, steps)` is called per replanning step."""
    if not scenes:
        raise SimInputError("no scenes to simulate")
    if isinstance(policy, MapReadingPolicy):
        policy.start(scenes)
    starts = [start_frame(s) for s in scenes]
    steps = [len(s) - 1 - st for s, st in zip(scenes, starts)]
    for s, n in zip(scenes, steps):
        if n < 1:
            raise SimInputError(f"scene {s.scene_token}: {len(s)} keyframes leave no replanning step after the 2 s history")
    num_hist = scenes[0].records[0]["ego_history.valid"].shape[0]
    pose = np.stack([s.ego_pose[st] for s, st in zip(scenes, starts)])
    speed = np.array([s.ego_speed[st] for s, st in zip(scenes, starts)])
    accel = np.array([float(s.records[st]["ego_state.acceleration"]) for s, st in zip(scenes, starts)])
    yaw_rate = np.array([float(s.records[st]["ego_state.yaw_rate"]) for s, st in zip(scenes, starts)])
    # No control applied yet: the tracker's rate limits start from its own first command. (Starting them
    # from the logged acceleration imported its noise: ScenarioNet's is a finite difference of 10 Hz
    # velocities, -22 to 15 m/s^2 on mini keyframes, and the ramp away from it broke the jerk bound at t = 0.)
    last_control = np.full((len(scenes), 2), np.nan)
    history = [[(s.ego_pose[f], f >= 0) for f in range(st - num_hist, st)] for s, st in zip(scenes, starts)]
    ego = [[np.r_[p[:2], v, p[2]]] for p, v in zip(pose, speed)]
    controls, plans, decisions = [[] for _ in scenes], [[] for _ in scenes], [[] for _ in scenes]
    total = max(steps)
    agents = [reactive_lib.ReactiveAgents(s, st) for s, st in zip(scenes, starts)] if reactive else None
    snapshots = [[a.snapshot(st, 0.0)] for a, st in zip(agents, starts)] if reactive else None
    for n in range(total):
        frame = [min(st + n, len(s) - 1) for s, st in zip(scenes, starts)]
        logged = [s.records[f] for s, f in zip(scenes, frame)]
        if reactive:
            logged = [reactive_lib.record_with_agents(r, *a.snapshot(f, 0.0)) for r, a, f in zip(logged, agents, frame)]
        records = [
            sample_record(logged[i], pose[i], np.stack([h[0] for h in history[i][-num_hist:]]),
                          np.array([h[1] for h in history[i][-num_hist:]]), speed[i], accel[i], yaw_rate[i])
            for i in range(len(scenes))
        ]
        if perception is not None:  # a finished scene's plan is discarded: it keeps its true sample
            records = [perception.perceive(scenes[i], frame[i], n, r) if n < steps[i] else r for i, r in enumerate(records)]
        plan, labels = policy.plan(records)
        states, ctrl = (np.asarray(x, np.float64) for x in dynamics.track_interval(speed, last_control, plan))
        for i in range(len(scenes)):
            if n >= steps[i]:
                continue
            xy = frames.to_global(states[i, :, :2], pose[i])
            yaw = frames.wrap(states[i, :, 3] + pose[i, 2])
            new_states = np.concatenate([xy, states[i, :, 2:3], yaw[:, None]], axis=-1)
            ego[i] += list(new_states)
            if reactive:
                for j in range(dynamics.SUBSTEPS):
                    agents[i].step(frame[i] + j * dynamics.SIM_DT / vocab.KEYFRAME_DT, new_states[j])
                    m = n * dynamics.SUBSTEPS + j + 1
                    snapshots[i].append(agents[i].snapshot(starts[i] + m // dynamics.SUBSTEPS, (m % dynamics.SUBSTEPS) * dynamics.SIM_DT))
            controls[i] += list(ctrl[i])
            plans[i].append(frames.to_global(plan[i], pose[i]))
            decisions[i].append(labels[i])
            history[i].append((pose[i].copy(), True))
            pose[i] = np.r_[xy[-1], yaw[-1]]
            speed[i] = states[i, -1, 2]
            accel[i] = ctrl[i, -1, 0]
            last_control[i] = ctrl[i, -1]
            yaw_rate[i] = speed[i] * np.tan(ctrl[i, -1, 1]) / kbm.WHEELBASE
        if progress is not None:
            progress(n + 1, total)
    out = [
        Rollout(scene_token=s.scene_token, start=st, stop=st + n, ego=np.stack(e), controls=np.stack(c),
                plans=np.stack(p), decisions=d)
        for s, st, n, e, c, p, d in zip(scenes, starts, steps, ego, controls, plans, decisions)
    ]
    if reactive:
        for r, snap in zip(out, snapshots):
            r.agent_boxes = np.stack([b for b, _ in snap])
            r.agent_velocity = np.stack([v for _, v in snap])
    return out
