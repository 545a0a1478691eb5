"""Perception errors in the closed loop (`nsjax sim --perception-preset P --perception-seed N`, docs/closed_loop.md).

A results file of fixed boxes cannot perturb a closed loop: the simulated
ego is never where the logged one was. So at every replanning step the
noise model of `nsjax data perturb` (`nsjax.data.perturb.perturb_frame`, the
one implementation of each error model) is applied to the true agents of
the step's sample, in the frame of the *simulated* ego: range-dependent
position / velocity noise and misses measured from it, heading noise, the
occlusion proxy seen from it, false positives around it, track switches and
scores. Boxes scoring below the threshold are dropped, as `--score-threshold`
does for a results file. The policy (the engine and the planner) sees the
perceived agents; the world, the collisions and every metric stay on the
true ones (the scene is never modified, and only `agents.*` of the sample
handed to the policy change).

Reproducible: the draws of scene s at step k come from
`numpy.random.default_rng([seed, scene_key(s), k])`, independent of the
other scenes, of their order and of `--scenes`. GT identities (for the
track switches) are the simulator's own agent association
(`nsjax.sim.metrics.scene_track_ids`); a switch state is kept per scene.

Slots: the detected true agents keep the order of the sample's slots, then
come the false positives within `agent_range` of the simulated ego; when
there are more than `max_agents`, the nearest `max_agents` are kept in that
order. With the `none` preset (no noise, no miss, no false positive, score 1)
the sample the policy sees equals the true one, so the closed loop is exactly
the one without perception errors (`tests/test_sim.py`).
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

from nsjax.data import perturb
from nsjax.data.perception import TRACK_ID_KEY, PerceptionError, check_score_threshold
from nsjax.sim.metrics import scene_track_ids

DEFAULT_SCORE_THRESHOLD = 0.3  # as the robustness study's results files (experiments/robustness.py)


def scene_key(scene_token: str) -> int:
    """A stable 32-bit integer of a scene token (the per-scene part of the seed)."""
    return int(hashlib.sha256(scene_token.encode()).hexdigest()[:8], 16)


def noise_model(preset: str, overrides=()) -> perturb.NoiseModel:
    """The preset's noise model with `KEY=VALUE` overrides; one-line errors naming the sim's options."""
    if preset not in perturb.PRESETS:
        raise PerceptionError(f"unknown --perception-preset {preset!r}; expected one of {', '.join(perturb.PRESETS)}")
    try:
        return perturb.noise_model(preset, overrides)
    except PerceptionError as e:
        raise PerceptionError(str(e).replace("--set", "--perception-set")) from None


@dataclasses.dataclass
class Counts:
    """What perception did over a run: true agents offered, missed, dropped by the threshold, false positives seen."""

    true_agents: int = 0
    missed: int = 0
    below_threshold: int = 0
    false_positives: int = 0
    seen: int = 0


def check_options(seed: int, score_threshold: float) -> None:
    """PerceptionError unless the seed is >= 0 (numpy's generators refuse negative ones) and the threshold a
    finite number in [0, 1]."""
    check_score_threshold(score_threshold, "--perception-score-threshold")
    if int(seed) < 0:
        raise PerceptionError(f"--perception-seed {seed}: expected an integer >= 0")


class SimPerception:
    """Perceives the agents of each simulated sample (`perceive`), scene by scene and step by step."""

    def __init__(self, model: perturb.NoiseModel, *, seed: int = 0, score_threshold: float = DEFAULT_SCORE_THRESHOLD,
                 agent_range: float, preset: str = "custom"):  # fmt: skip
        check_options(seed, score_threshold)
        self.model, self.seed, self.score_threshold = model, int(seed), float(score_threshold)
        self.agent_range, self.preset = float(agent_range), preset
        self._ids: dict[str, dict] = {}  # scene token -> GT track -> (id string, switches), `perturb_frame`'s state
        self._fp: dict[str, int] = {}  # scene token -> false positives named so far
        self.counts = Counts()

    def describe(self) -> dict:
        """What metrics.json records about the perception the policy saw."""
        return {"preset": self.preset, "seed": self.seed, "score_threshold": self.score_threshold,
                "model": dataclasses.asdict(self.model), **dataclasses.asdict(self.counts)}  # fmt: skip

    def perceive(self, scene, frame: int, step: int, record: dict) -> dict:
        """The sample `record` (in the simulated ego's frame, its agents the true ones of keyframe `frame` of
        `scene`) with its `agents.*` replaced by what perception reports at replanning step `step`."""
        valid = np.asarray(record["agents.valid"], bool)
        slots = np.flatnonzero(valid)
        gt = perturb.GTFrame(
            token=str(record["token"]), scene_token=scene.scene_token, ego_pose=np.asarray(record["ego_pose"], np.float64),
            timestamp=float(record["timestamp"]), xy=np.asarray(record["agents.boxes.center"], np.float64)[slots],
            size=np.asarray(record["agents.boxes.size"], np.float64)[slots], yaw=np.asarray(record["agents.boxes.yaw"], np.float64)[slots],
            velocity=np.asarray(record["agents.velocity"], np.float64)[slots],
            category=np.asarray(record["agents.category"], np.int32)[slots],
            track=np.asarray(scene_track_ids(scene)[frame], np.int64)[slots])  # fmt: skip
        rng = np.random.default_rng([self.seed, scene_key(scene.scene_token), int(step)])
        ids = self._ids.setdefault(scene.scene_token, {})
        seen = perturb.perturb_frame(gt, self.model, rng, ids, self._fp.get(scene.scene_token, 0))
        is_fp = seen.gt_index < 0
        self._fp[scene.scene_token] = self._fp.get(scene.scene_token, 0) + int(is_fp.sum())
        keep = seen.score >= self.score_threshold
        in_range = np.linalg.norm(seen.xy, axis=-1) <= self.agent_range
        keep &= ~is_fp | in_range  # the world's true agents are those of the sample; false positives within its range
        idx = np.flatnonzero(keep)
        capacity = len(valid)
        if len(idx) > capacity:
            near = np.argsort(np.linalg.norm(seen.xy[idx], axis=-1), kind="stable")[:capacity]
            idx = idx[np.sort(near)]
        c = self.counts
        c.true_agents += len(slots)
        c.missed += int(seen.missed.sum())
        c.below_threshold += int((seen.score < self.score_threshold).sum())
        c.false_positives += int(is_fp[idx].sum())
        c.seen += len(idx)
        return {**record, **agent_slots(seen, idx, capacity)}


def agent_slots(seen: perturb.PerturbedFrame, idx: np.ndarray, capacity: int) -> dict[str, np.ndarray]:
    """The `agents.*` fields (capacity slots) of the perceived boxes `idx` of `seen`, in that order, and their
    track ids (`agents.track_id`: scene-local integers of the id strings, -1 for padding)."""
    n = len(idx)
    center, size, vel = (np.zeros((capacity, 2), np.float32) for _ in range(3))
    yaw, category, valid = np.zeros(capacity, np.float32), np.zeros(capacity, np.int32), np.zeros(capacity, bool)
    track = np.full(capacity, -1, np.int32)
    center[:n], size[:n], vel[:n] = seen.xy[idx], seen.size[idx], seen.velocity[idx]
    yaw[:n], category[:n], valid[:n] = seen.yaw[idx], seen.category[idx], True
    track[:n] = [track_code(seen.track[i]) for i in idx]
    return {"agents.boxes.center": center, "agents.boxes.size": size, "agents.boxes.yaw": yaw, "agents.boxes.valid": valid,
            "agents.velocity": vel, "agents.category": category, "agents.valid": valid.copy(), TRACK_ID_KEY: track}  # fmt: skip


def track_code(name: str) -> int:
    """A non-negative int32 code of a track id string (stable across steps: a switch gives a new code)."""
    return int(hashlib.sha256(name.encode()).hexdigest()[:7], 16)
