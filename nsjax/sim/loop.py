"""The closed loop: replan every keyframe from the simulated ego, follow the plan at 10 Hz, all scenes at once.

Each scene starts at its first keyframe whose 2 s of ego history are all
in the log and runs to its last keyframe, one replanning step per keyframe
(`vocab.KEYFRAME_DT`). Each scene's state is a `SceneState`. At every step the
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
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from nsjax import kbm, vocab
from nsjax.sim import dynamics, frames, reactive as reactive_lib
from nsjax.sim.sample import route_command, sample_record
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
      ego: (N + 1, 4) global (x m, y m, v m/s, yaw rad) at 10 Hz from the start keyframe.
      controls: (N, 2) (a m/s^2, delta rad) applied over each 0.1 s.
      plans: (steps, T, 2) m, the global plan of every replanning step.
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


class PastPose(NamedTuple):
    """One keyframe of the simulated ego's history: the policy sees the last `num_history` of them."""

    pose: np.ndarray  # (3,) global x m, y m, yaw rad
    valid: bool  # False before the log begins


class AgentSnapshot(NamedTuple):
    """The reactive agents at one 10 Hz step, in the slots of the current keyframe."""

    boxes: np.ndarray  # (A, 5) global (x m, y m, length m, width m, yaw rad)
    velocity: np.ndarray  # (A, 2) m/s global


@dataclasses.dataclass
class SceneState:
    """Where one scene's simulation stands between two replanning steps (as Waymax's SimulatorState, one scene).

    The loop changes it in one place, `advance`; everything else reads it.

    Attributes:
      scene: the logged scene simulated.
      start: first keyframe simulated (`start_frame`).
      steps: replanning steps the scene runs (to its last keyframe); at step n >= steps it is finished.
      pose: (3,) global (x m, y m, yaw rad) of the simulated ego now.
      speed: m/s, acceleration: m/s^2, yaw_rate: rad/s of the simulated ego now (the logged ones at the start).
      last_control: (2,) (a m/s^2, delta rad) applied last; NaN before the first, so the tracker's rate limits
        start from its own first command. (Starting them from the logged acceleration imported its noise:
        ScenarioNet's is a finite difference of 10 Hz velocities, -22 to 15 m/s^2 on mini keyframes, and the
        ramp away from it broke the jerk bound at t = 0.)
      history: the ego pose at every past keyframe, oldest first (the logged ones before the start).
      ego: (4,) global (x, y, v, yaw) at every 10 Hz step from the start.
      controls: (2,) (a, delta) applied over every 0.1 s.
      plans: (T, 2) global plan of every replanning step.
      decisions: the decision label of every replanning step (None when the policy does not decide).
      agents: the reactive agents (None when the agents are replayed from the log).
      agent_snapshots: the reactive agents at every 10 Hz step from the start (empty when replayed).
    """

    scene: LoggedScene
    start: int
    steps: int
    pose: np.ndarray
    speed: float
    acceleration: float
    yaw_rate: float
    last_control: np.ndarray
    history: list[PastPose]
    ego: list[np.ndarray]
    controls: list[np.ndarray] = dataclasses.field(default_factory=list)
    plans: list[np.ndarray] = dataclasses.field(default_factory=list)
    decisions: list = dataclasses.field(default_factory=list)
    agents: reactive_lib.ReactiveAgents | None = None
    agent_snapshots: list[AgentSnapshot] = dataclasses.field(default_factory=list)

    def frame(self, step: int) -> int:
        """The logged keyframe of replanning step `step` (the last one once the scene is finished)."""
        return min(self.start + step, len(self.scene) - 1)

    def finished(self, step: int) -> bool:
        return step >= self.steps


def initial_state(scene: LoggedScene, num_history: int, *, reactive: bool) -> SceneState:
    """The state at the scene's start keyframe: the logged ego, its logged history, the logged agents."""
    start = start_frame(scene)
    steps = len(scene) - 1 - start
    if steps < 1:
        raise SimInputError(
            f"scene {scene.scene_token}: {len(scene)} keyframes leave no replanning step after the 2 s history"
        )
    pose = scene.ego_pose[start].copy()
    speed = scene.ego_speed[start]
    record = scene.records[start]
    agents = reactive_lib.ReactiveAgents(scene, start) if reactive else None
    return SceneState(
        scene=scene, start=start, steps=steps, pose=pose, speed=speed,
        acceleration=float(record["ego_state.acceleration"]), yaw_rate=float(record["ego_state.yaw_rate"]),
        last_control=np.full(2, np.nan),
        history=[PastPose(scene.ego_pose[f], f >= 0) for f in range(start - num_history, start)],
        ego=[np.r_[pose[:2], speed, pose[2]]],
        agents=agents,
        agent_snapshots=[AgentSnapshot(*agents.snapshot(start, 0.0))] if reactive else [],
    )  # fmt: skip


def observe(state: SceneState, step: int, num_history: int) -> dict:
    """The sample record the policy plans from at `step`, in the simulated ego's frame (true agents)."""
    logged = state.scene.records[state.frame(step)]
    if state.agents is not None:
        logged = reactive_lib.record_with_agents(logged, *state.agents.snapshot(state.frame(step), 0.0))
    past = state.history[-num_history:]
    record = sample_record(
        logged,
        state.pose,
        np.stack([p.pose for p in past]),
        np.array([p.valid for p in past]),
        state.speed,
        state.acceleration,
        state.yaw_rate,
    )
    # the command of the route where the simulated ego is, not where the log was at this time
    record["command"] = np.asarray(route_command(state.scene.ego_pose, state.pose[:2], state.speed), np.int32)
    return record


def advance(state: SceneState, step: int, plan: np.ndarray, tracked: np.ndarray, controls: np.ndarray, label) -> None:
    """Moves the scene on by one replanning interval.

    Args:
      plan: (T, 2) the policy's plan in the ego frame at the start of the interval.
      tracked: (SUBSTEPS, 4) (x, y, v, yaw) the tracker reached in that frame at every 10 Hz substep.
      controls: (SUBSTEPS, 2) (a, delta) it applied.
      label: the policy's decision label (None when it does not decide).
    """
    xy = frames.to_global(tracked[:, :2], state.pose)
    yaw = frames.wrap(tracked[:, 3] + state.pose[2])
    new_states = np.concatenate([xy, tracked[:, 2:3], yaw[:, None]], axis=-1)
    state.ego += list(new_states)
    if state.agents is not None:
        step_agents(state, step, new_states)
    state.controls += list(controls)
    state.plans.append(frames.to_global(plan, state.pose))
    state.decisions.append(label)
    state.history.append(PastPose(state.pose.copy(), True))
    state.pose = np.r_[xy[-1], yaw[-1]]
    state.speed = tracked[-1, 2]
    state.acceleration = controls[-1, 0]
    state.last_control = controls[-1]
    state.yaw_rate = state.speed * np.tan(controls[-1, 1]) / kbm.WHEELBASE


def step_agents(state: SceneState, step: int, new_states: np.ndarray) -> None:
    """The reactive agents follow the ego's (SUBSTEPS, 4) global states of this interval, one 10 Hz step each."""
    for j in range(dynamics.SUBSTEPS):
        state.agents.step(state.frame(step) + j * dynamics.SIM_DT / vocab.KEYFRAME_DT, new_states[j])
        m = step * dynamics.SUBSTEPS + j + 1
        at = state.agents.snapshot(state.start + m // dynamics.SUBSTEPS, (m % dynamics.SUBSTEPS) * dynamics.SIM_DT)
        state.agent_snapshots.append(AgentSnapshot(*at))


def rollout_of(state: SceneState) -> Rollout:
    """The finished scene's record of what happened."""
    reactive = state.agents is not None
    return Rollout(
        scene_token=state.scene.scene_token, start=state.start, stop=state.start + state.steps,
        ego=np.stack(state.ego), controls=np.stack(state.controls), plans=np.stack(state.plans),
        decisions=state.decisions,
        agent_boxes=np.stack([a.boxes for a in state.agent_snapshots]) if reactive else None,
        agent_velocity=np.stack([a.velocity for a in state.agent_snapshots]) if reactive else None,
    )  # fmt: skip


def simulate(scenes: list[LoggedScene], policy: Policy, *, reactive: bool = False, perception=None, progress=None
             ) -> list[Rollout]:  # fmt: skip
    """Runs `policy` closed-loop on every scene, batched; `reactive`: vehicles brake for the ego
    (`nsjax.sim.reactive`); `perception`: what the policy sees of the agents (`nsjax.sim.perception`; None:
    the true agents); `progress(step, steps)` is called per replanning step."""
    if not scenes:
        raise SimInputError("no scenes to simulate")
    if isinstance(policy, MapReadingPolicy):
        policy.start(scenes)
    num_history = scenes[0].records[0]["ego_history.valid"].shape[0]
    states = [initial_state(s, num_history, reactive=reactive) for s in scenes]
    total = max(s.steps for s in states)
    for n in range(total):
        records = [observe(s, n, num_history) for s in states]
        if perception is not None:  # a finished scene's plan is discarded: it keeps its true sample
            records = [
                r if s.finished(n) else perception.perceive(s.scene, s.frame(n), n, r) for s, r in zip(states, records)
            ]
        plan, labels = policy.plan(records)
        # every scene in one jitted call, the finished ones too (their result is dropped): one compiled shape
        speed = np.array([s.speed for s in states])
        last_control = np.stack([s.last_control for s in states])
        tracked, controls = (np.asarray(x, np.float64) for x in dynamics.track_interval(speed, last_control, plan))
        for i, s in enumerate(states):
            if not s.finished(n):
                advance(s, n, plan[i], tracked[i], controls[i], labels[i])
        if progress is not None:
            progress(n + 1, total)
    return [rollout_of(s) for s in states]
