"""Ego policies of the closed loop: each turns the simulated samples of one replanning step into plans.

Each is a `nsjax.sim.loop.Policy`: `plan(records)` takes one sample record
per scene (in the simulated ego's frame, `nsjax.sim.sample.sample_record`)
and returns plans (S, T, 2) in those frames, point k at (k+1) *
vocab.KEYFRAME_DT s, and one decision label per scene (None where the policy
does not decide).

`pdm-closed` is the rule-based reference (`nsjax.sim.pdm`); `planner` is
the trained planner, conditioned on the engine's decision, whose plan is
checked by the same rollout-and-score check as pdm-closed's proposals and
replaced by the best of those where it fails (`planner-unchecked`: the
trained planner's plan as it is).
"""

from __future__ import annotations

import dataclasses

from typing import NamedTuple

import jax
import numpy as np

from nsjax import types, vocab
from nsjax.errors import UserError
from nsjax.evaluate import predict
from nsjax.reasoning import Reasoner, facts as facts_lib, scene_from_sample
from nsjax.sim import pdm, sample as sample_lib
from nsjax.workdir import checkpoint as checkpoint_lib

POLICIES = ("log-replay", "constant-velocity", "stand-still", "pdm-closed", "planner", "planner-unchecked")
LEARNED_POLICIES = ("planner", "planner-unchecked")


# the check's lateral offsets (m, left +) where the decision names no side: pdm-closed's, and the centre line
# again (as many as a nudge's four, which repeat it never wins: `pdm.choose` takes the first of equals)
SIDE_FREE_OFFSETS = (*pdm.OFFSETS, 0.0)
# fractions of the decided speed the check's IDM proposals aim at under an emergency evasion: it keeps its
# speed (a shift needs forward motion, and braking to a stop does not avoid what it evades)
EVADE_FRACTIONS = (1.0, 0.95, 0.9, 0.85, 0.8, 0.75)
NUDGES = {"nudge_left": 1.0, "nudge_right": -1.0}  # the side (left +) each nudge moves to
# the decided lane changes and the side (left +) each moves to, by LANE_WIDTH m (a lane of the synthetic world
# and of nuScenes' urban roads), over LANE_CHANGE_BLEND s of driving (a lane change takes drivers 3-5 s; the
# tracker follows a proposal's shift about a second late, and over 3 s of blend a change begun at 4 m/s behind
# a stalled car 13 m ahead had not left the lane when it got there)
LANE_CHANGES = {"change_lane_left": 1.0, "change_lane_right": -1.0}
LANE_WIDTH = 3.5  # m
LANE_CHANGE_BLEND = 2.0  # s
# s of driving over which an emergency evasion's proposals reach their shift (pdm's OFFSET_BLEND is a lane
# keeper's 2 s: from 1.5 s before meeting an oncoming car that drifts into the lane, it shifts 0.9 m of 1.75)
EVADE_BLEND = 1.0
# the decision tiers under which a crawling ego moves off (`Planner.moves_off`): none that decides a hazard
MOVE_OFF_TIERS = ("efficiency", "comfort")
# s after an emergency decision before a crawling ego moves off (`Planner.moves_off`): crossing traffic that the
# engine brakes for keeps coming (docs/closed_loop.md, "Moving off")
EMERGENCY_WAIT = 3.0


class PolicyError(UserError, ValueError):
    """An unknown policy, or a planner that cannot run on this store."""


class CheckAim(NamedTuple):
    """What the check's IDM proposals of one sample aim at under its decision (`Planner.decide`).

    Attributes:
      speeds: m/s the target speeds (`Planner.proposal_speeds`), or None: pdm-closed's own.
      offsets: m (left +) the lateral offsets (`Planner.side_offsets`; as many for every decision, so that
        the batched rollout compiles once).
      blend: s of driving over which a proposal reaches its offset (`Planner.side_blend`).
      follow_oncoming: whether an oncoming agent in a proposal's lane leads its IDM (not under an evasion of
        one: `Planner.evades`).
    """

    speeds: list | None
    offsets: tuple
    blend: float
    follow_oncoming: bool = True


def extend_plan(xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(T, 2) plan points; the invalid ones after the last valid point continue its last step at constant
    velocity (the log ends inside the horizon near a scene's end). No valid point: standing still."""
    xy = np.asarray(xy, np.float64)
    valid = np.asarray(valid, bool)
    if not valid.any():
        return np.zeros_like(xy)
    pts = np.concatenate([np.zeros((1, 2)), xy], axis=0)
    ok = np.r_[True, valid]
    last = int(np.flatnonzero(ok)[-1])
    prev = int(np.flatnonzero(ok[:last])[-1])
    step = (pts[last] - pts[prev]) / (last - prev)
    out = pts.copy()
    for k in range(last + 1, len(pts)):
        out[k] = pts[last] + (k - last) * step
    return out[1:]


class LogReplay:
    """Follows the logged future, seen from the simulated ego (tracks the log from wherever the ego is)."""

    name = "log-replay"

    def plan(self, records):
        return np.stack([extend_plan(r["future.xy"], r["future.valid"]) for r in records]), [None] * len(records)


class ConstantVelocity:
    """Straight ahead at the current speed."""

    name = "constant-velocity"

    def plan(self, records):
        t = vocab.KEYFRAME_DT * np.arange(1, records[0]["future.xy"].shape[0] + 1)
        plans = [np.stack([float(r["ego_state.speed"]) * t, np.zeros_like(t)], axis=-1) for r in records]
        return np.stack(plans), [None] * len(records)


class StandStill:
    """Brakes to a stop where it is."""

    name = "stand-still"

    def plan(self, records):
        return np.zeros((len(records),) + records[0]["future.xy"].shape), [None] * len(records)


class Planner(pdm.CheckMemory):
    """The trained planner of a workdir, conditioned on the reasoning engine's decision of every simulated frame
    when it was trained with one (`model.use_asp`); `checked`: its plan passes pdm's check or gives way to the
    best rule-based proposal (`checked_plans`), aimed at the decided target speed where there is a decision and
    at pdm-closed's own speeds where there is none (so that a variant without the decision gets none of it)."""

    def __init__(self, model, config, *, checked: bool = True):
        super().__init__()
        self.past: dict = {}  # scene token -> (speed class, tier) of its decisions so far
        self.resume: dict = {}  # scene token -> m/s the ego drove at before its last hazard decisions (`resumes`)
        self.cruise: dict = {}  # scene token -> m/s the fastest it drove under plain decisions (`cruises`)
        self.stopped: dict = {}  # scene token -> whether the last decision's own rule stopped the ego
        self.changing: dict = {}  # scene token -> the lane change its last decision began (`holding_lane_change`)
        self.model = model
        self.forward = predict.make_forward(model)
        self.decides = bool(config.model.use_asp)
        self.reasoner = Reasoner(config.reasoning, config.inputs.extractor)
        self.checked = checked
        self.name = "planner" if checked else "planner-unchecked"

    def start(self, scenes) -> None:
        super().start(scenes)
        self.past, self.resume, self.changing, self.cruise, self.stopped = {}, {}, {}, {}, {}

    @classmethod
    def from_workdir(cls, config, workdir, store_shapes: dict, *, checked: bool = True) -> Planner:
        """The latest checkpoint of `workdir`; PolicyError unless the store's samples have the run's shapes."""
        want = {
            k: config.data[k]
            for k in ("num_future", "num_history", "max_agents", "max_polylines", "points_per_polyline")
            if k in config.data
        }
        have = {k: store_shapes.get(k) for k in want}
        if want != have:
            raise PolicyError(f"checkpoint of {workdir} was configured for samples {want}; the store has {have}")
        try:
            model, _ = checkpoint_lib.load_planner(config, workdir)
        except (ValueError, KeyError, TypeError) as e:
            raise PolicyError(
                f"{workdir}: the checkpoint does not match the config ({type(e).__name__}: {str(e)[:200]})"
            ) from e
        return cls(model, config, checked=checked)

    def target_speed(self, speed: str, current: float) -> float:
        """m/s the decided speed class asks for: its nominal speed (the reasoning config's), `current` the
        ego's own speed."""
        if speed == "current":
            return max(current, 0.0)
        return 0.0 if speed == "zero" else float(self.reasoner.config[f"speed_{speed}"])

    def moves_off(self, d, current: float, past: tuple = ()) -> bool:
        """Whether decision `d` moves a crawling ego off, after the scene's earlier decisions `past` ((speed
        class, tier) pairs, one per replanning step, oldest first).

        The engine keeps a crawling ego's speed where nothing asks it to change: it drives off when the driver
        does (A8, A9). In closed loop the ego is the driver, so where `d` keeps the `current` speed and nothing
        hazardous is decided (an efficiency or comfort decision: cruise, the turns, the default; or a lane change,
        which leaves what the ego crawled behind: `_releases`), a rolling ego (`creep`) moves off, and a
        standing one (`zero`) does where the engine stopped it earlier and has released it (a standing start
        is the driver's wait for what the scene does not show: a signal). Never in the step right after a
        stop, nor within `EMERGENCY_WAIT` s of an emergency decision (a stop for
        crossing traffic is released and renewed as it passes). The check then aims at `slow`, and the
        engine's own A11 (departing) takes the ego a class up from there."""
        if d.speed != "current" or not _releases(d) or (past and past[-1][0] == "zero"):
            return False
        if _emergency_within(past):
            return False
        crawl = facts_lib.speed_class(current, self.reasoner.config)
        return crawl == "creep" or (crawl == "zero" and any(speed == "zero" for speed, _ in past))

    def side_offsets(self, action: str) -> tuple:
        """m (left +) the lateral offsets of the check's IDM proposals under the decided action: a nudge moves
        to its side, so its proposals shift that way by all, three quarters, half and a quarter of `evade_max`
        (which covers a nudge's `nudge_max`), the widest first (equals go to the first: the most room from
        what it moves away from); a lane change moves them to the next lane's centre (LANE_WIDTH), then by three
        quarters and half of it, and keeps one in its own lane (a change the check rejects brakes there); any
        other action keeps pdm's own (`SIDE_FREE_OFFSETS`)."""
        if action in LANE_CHANGES:
            return tuple(LANE_CHANGES[action] * LANE_WIDTH * k / 4 for k in (4, 3, 2, 0))
        if action not in NUDGES:
            return SIDE_FREE_OFFSETS
        return tuple(NUDGES[action] * float(self.reasoner.config["evade_max"]) * k / 4 for k in (4, 3, 2, 1))

    @staticmethod
    def side_blend(d) -> float:
        """s of driving over which the check's proposals reach their offsets: EVADE_BLEND under an emergency
        nudge (A1b's evasion of an oncoming car), LANE_CHANGE_BLEND under a lane change, else pdm's own
        OFFSET_BLEND."""
        if d.action in LANE_CHANGES:
            return LANE_CHANGE_BLEND
        return EVADE_BLEND if Planner.evades(d) else pdm.OFFSET_BLEND

    @staticmethod
    def evades(d) -> bool:
        """Whether decision `d` is an emergency nudge (A1b's evasion of an oncoming car): its proposals keep
        their speed, shift within EVADE_BLEND s and do not brake behind the car they swerve from."""
        return d.tier == "emergency" and d.action in NUDGES

    def proposal_speeds(self, d, current: float, *, moving_off: bool = False, resume: float = 0.0) -> list:
        """m/s the check's IDM proposals aim at under decision `d`: fractions of its target speed, down to a stop
        (`pdm.SPEED_FRACTIONS`), or only a little below it under an emergency evasion (`EVADE_FRACTIONS`); at
        least `slow`'s where the ego moves off (`moves_off`), at least `resume` (m/s, `resumes`) under a
        `current` speed."""
        fractions = EVADE_FRACTIONS if self.evades(d) else pdm.SPEED_FRACTIONS
        target = self.target_speed(d.speed, current)
        if moving_off:
            target = max(target, self.target_speed("slow", current))
        if d.speed == "current":
            target = max(target, resume)
        return [f * target for f in fractions]

    def resumes(self, token: str, d, speed: float, past: tuple, *, moving_off: bool = False) -> float:
        """m/s the ego resumes under decision `d` at `speed` after the scene's decisions `past`: the speed it drove
        at when the last run of hazard decisions (safety, emergency) or slower decided speeds began, once a
        decision keeps the `current` speed and decides no hazard again, or changes lane (`_releases`) (0: none).
        The engine keeps a driver's speed; in closed loop the ego's speed after braking for a hazard is the
        policy's own, and kept it would crawl on past a stalled car it slowed for. Forgotten once the ego is
        back at it. Not within EMERGENCY_WAIT s of an emergency decision (crossing traffic that the engine
        braked for keeps coming), and a crawling ego (zero, creep) only where it moves off (`moves_off`)."""
        kept = d.speed == "current" and _releases(d)
        if not kept and (not past or _plain(past[-1])):
            self.resume[token] = max(self.resume.get(token, 0.0), speed)
        resume = self.resume.get(token, 0.0)
        crawling = facts_lib.speed_class(speed, self.reasoner.config) in ("zero", "creep")
        if not kept or (crawling and not moving_off) or _emergency_within(past):
            return 0.0
        if speed >= resume - pdm.DECIDED_SPEED_TOL:
            self.resume.pop(token, None)
            return 0.0
        return resume

    def cruises(self, token: str, d, speed: float, past: tuple, *, moving_off: bool = False) -> float:
        """m/s a further proposal of the check aims at under a plain decision `d` (`current` speed, no hazard) at
        `speed`: the fastest the ego drove under plain decisions so far, where it is now slower (0: none). The
        check's own braking (for an agent the engine does not see as a hazard: crossing traffic it forecasts
        closer) is the policy's, not a driver's intent; the fractions of a `current` speed alone never take
        the ego back up after it, and it crawled on over an empty junction. Offered beside them, not in their
        place: the check takes it when it is safe and makes progress. Not within EMERGENCY_WAIT s of an
        emergency decision, nor for a crawling ego that does not move off (`moves_off`)."""
        if not _plain((d.speed, d.tier)):
            return 0.0
        cruise = self.cruise[token] = max(self.cruise.get(token, 0.0), speed)
        crawling = facts_lib.speed_class(speed, self.reasoner.config) in ("zero", "creep")
        if (crawling and not moving_off) or _emergency_within(past) or speed >= cruise - pdm.DECIDED_SPEED_TOL:
            return 0.0
        return cruise

    def decide(self, records) -> tuple[types.Decision, list, list, list]:
        """The engine's decision of every record, their labels, what the check's proposals aim at (`CheckAim`)
        and whether each moves the ego off (`moves_off`); a planner trained without decisions gets an invalid
        placeholder, no label, pdm's own speeds, offsets and blend and no moving off."""
        if not self.decides:
            fill = lambda kind, name: np.full(len(records), vocab.code(kind, name), np.int32)  # noqa: E731
            none = types.Decision(
                action=fill("action", "keep_lane"),
                speed=fill("speed", "current"),
                tier=fill("rule_type", "comfort"),
                valid=np.zeros(len(records), bool),
            )
            n = len(records)
            return none, [None] * n, [CheckAim(None, SIDE_FREE_OFFSETS, pdm.OFFSET_BLEND)] * n, [False] * n
        labels, codes, aims, moving = [], [], [], []
        for r in records:
            key, speed = pdm.scene_key(r), float(r["ego_state.speed"])
            past, change = self.past.setdefault(key, []), self.changing.get(key)
            scene = scene_from_sample(r)
            unbraked = without_own_braking(scene)
            # the ego's own braking is no driver's intent unless the step before stopped it by a rule of its own,
            # nor during a lane change: it braked for what the change leaves behind (its A11 cap held a change
            # round a stalled car at zero), so a change begun now is decided again without it
            if (past and not self.stopped.get(key)) or change is not None:
                scene = unbraked
            d = self.reasoner.decide(holding_lane_change(scene, change), trace_facts=False)
            if d.action in LANE_CHANGES and d.speed != "current" and unbraked is not scene:
                d = self.reasoner.decide(unbraked, trace_facts=False)  # change is None: nothing to hold
            carried = carried_out_as(d, change)
            labels.append(decision_label(d))
            codes.append(d.codes)
            moving.append(self.moves_off(carried, speed, tuple(past)))
            resume = self.resumes(key, carried, speed, tuple(past), moving_off=moving[-1])
            speeds = self.proposal_speeds(carried, speed, moving_off=moving[-1], resume=resume)
            cruise = self.cruises(key, carried, speed, tuple(past), moving_off=moving[-1])
            if cruise > max(speeds) + pdm.DECIDED_SPEED_TOL:
                speeds.append(cruise)
            aims.append(
                CheckAim(speeds, self.side_offsets(carried.action), self.side_blend(carried), not self.evades(d))
            )
            past.append((d.speed, d.tier))
            self.stopped[key] = d.trace["winner"]["speed"] == "zero" and d.tier not in MOVE_OFF_TIERS
            self.changing[key] = carried.action if carried.action in LANE_CHANGES else None
        codes = np.asarray(codes, np.int32)
        decision = types.Decision(
            action=codes[:, 0], speed=codes[:, 1], tier=codes[:, 2], valid=np.ones(len(records), bool)
        )
        return decision, labels, aims, moving

    def plan(self, records):
        decision, labels, aims, moving = self.decide(records)
        plan = self.forward(sample_lib.batch_sample(records, np.arange(len(records))), decision)
        learned = np.asarray(jax.device_get(plan.chosen), np.float64)
        if not self.checked:
            return learned, labels
        plans, sources = checked_plans(records, learned, self.contexts(records), aims)
        sources = [f"{source}, moving off" if m else source for source, m in zip(sources, moving)]
        return plans, [f"{label} [{source}]" if label else f"[{source}]" for label, source in zip(labels, sources)]


def _releases(d) -> bool:
    """Whether decision `d` decides no hazard to brake for: an efficiency or comfort decision, or a lane change
    (A6c's round a stalled car or a closed lane, an extracted rule's past a slow lead): it leaves for a free
    lane what the ego braked for, and crawling on past it is no driver's way."""
    return d.tier in MOVE_OFF_TIERS or d.action in LANE_CHANGES


def _plain(step: tuple) -> bool:
    """Whether a past step ((speed class, tier)) kept the current speed and decided no hazard."""
    return step[0] == "current" and step[1] in MOVE_OFF_TIERS


def _emergency_within(past: tuple) -> bool:
    """Whether one of the last EMERGENCY_WAIT s of decisions `past` ((speed class, tier) pairs) was an emergency."""
    recent = past[len(past) - int(round(EMERGENCY_WAIT / vocab.KEYFRAME_DT)) :]
    return any(tier == "emergency" for _, tier in recent)


def without_own_braking(scene: dict) -> dict:
    """The engine's scene without the ego's braking (its acceleration, where negative, as 0).

    On a log the ego's braking is the driver's intent and the engine follows it (A11: ego_braking,
    ego_stopping cap the speed). In closed loop the ego's braking is the policy's own; `Planner.decide`
    leaves it out unless the step before stopped the ego by a hazard rule of its own: otherwise it is the
    check's choice among proposals or the approach to a decided `slow`, and read back as a driver's intent
    it locks a brake in (a check that brakes once for a slower proposal leaves ego_stopping to cap every
    later decision at zero, and the ego stops in the middle of a turn). After a rule's stop the braking is
    the engine's own, and it holds.
    Speeding up from low speed stays in (A11's departing moves the ego off)."""
    accel = scene["ego"].get("acceleration")
    if accel is None or accel >= 0.0:
        return scene
    return {**scene, "ego": {**scene["ego"], "acceleration": 0.0}}


def holding_lane_change(scene: dict, change: str | None) -> dict:
    """The engine's scene with the lane on the other side of a lane change under way (`change`, the last
    step's decided change_lane_left / change_lane_right; None: none) not free.

    The engine decides each frame afresh and passes a blockage on the left first (A6c): a change to the right,
    begun because the left lane was taken, turned back to the left when that lane freed up half a second later
    (the car in it drove on), and the ego, between the two, stopped behind the stalled car. A driver who has
    begun a lane change finishes it while its lane stays free; where it does not, the engine brakes as before."""
    if change not in LANE_CHANGES:
        return scene
    other = "right_lane_free" if LANE_CHANGES[change] > 0 else "left_lane_free"
    if not scene.get("map", {}).get(other, False):
        return scene
    return {**scene, "map": {**scene["map"], other: False}}


def carried_out_as(d, change: str | None):
    """Decision `d` as the check carries it out during a lane change under way (`change`, the last step's):
    a nudge to the change's side is the change going on (halfway over, the car it passes reaches into its path
    by no more than a nudge, and A6a / A7 pass it at `slow`: the ego stopped beside it), so it keeps the
    change's offsets, blend and speed rules; anything else as decided."""
    if change in LANE_CHANGES and NUDGES.get(d.action) == LANE_CHANGES[change] and d.tier != "emergency":
        return dataclasses.replace(d, action=change, speed="current")
    return d


def decision_label(d) -> str:
    """ "action/speed (tier: winning source)", e.g. "yield/zero (safety: axiom:queue_stop)": what an explanation of a
    closed-loop step needs to name the rule that decided it."""
    return f"{d.action}/{d.speed} ({d.tier}: {d.trace['winner']['source']})"


def laid_on_route(plan: np.ndarray, ctx: pdm.Context) -> np.ndarray:
    """(N, 2) a plan's distance per step laid along the route's centre line (the ego's offset fading out as
    pdm's)."""
    pts = np.concatenate([np.zeros((1, 2)), plan], axis=0)
    s = np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))
    return pdm.along(ctx.line, s, pdm.lateral(0.0, ctx.offset, s, ctx.speed))


def learned_proposals(plan: np.ndarray, ctx: pdm.Context) -> np.ndarray:
    """(2, pdm.PLAN_POINTS, 2) a learned plan (T, 2) as pdm proposals: laid along the route, and the plan
    itself; both cut or continued at their last step's velocity to pdm's horizon."""
    raw = pdm.extend_to(plan, pdm.PLAN_POINTS)
    return np.stack([laid_on_route(raw, ctx), raw])


def checked_plans(records, learned: np.ndarray, contexts: list, aims: list) -> tuple[np.ndarray, list]:
    """(S, T, 2) plans and their sources: per scene the best by pdm's check of the learned plan laid on the
    route ("learned"), the learned plan as it is ("learned path") and pdm-closed's proposals ("pdm k") at the
    decided speeds, lateral offsets and blend (`aims`, a `CheckAim` per scene), the learned ones first on a
    tie (`pdm.choose`; under a decided stop the least progress), among those that carry out a decided stop or
    slower speed (`pdm.check`)."""
    props = [
        np.concatenate(
            [
                learned_proposals(p, c),
                pdm.idm_proposals(
                    c.line,
                    c.forecast,
                    c.speed,
                    c.offset,
                    offsets=aim.offsets,
                    targets=aim.speeds,
                    ramped_offsets=aim.offsets[:1],
                    accel=c.control[0],
                    blend=aim.blend,
                    follow_oncoming=aim.follow_oncoming,
                ),
            ]
        )
        for p, c, aim in zip(learned, contexts, aims)
    ]
    # the decided speed (the fastest proposal's; 0: a stop, where equals go to the least progress, not to the
    # learned plan first) bounds which proposals may be chosen
    picks, _ = pdm.check(contexts, props, [None if aim.speeds is None else max(aim.speeds) for aim in aims])
    # a learned pick is driven at its own length (a 6 s plan beyond the check's 4 s is the model's, not a
    # straight continuation of the checked part)
    chosen = [_driven(p, c, q, i) for p, c, q, i in zip(learned, contexts, props, picks)]
    return pdm.plans_for(records, chosen), [("learned", "learned path")[i] if i < 2 else f"pdm {i - 2}" for i in picks]


def _driven(learned: np.ndarray, ctx: pdm.Context, proposals: np.ndarray, pick: int) -> np.ndarray:
    """The plan to drive for check pick `pick` of `proposals` (`checked_plans`' order): a learned one at the
    learned plan's own length, laid on the route (0) or as it is (1); a rule-based one as proposed."""
    if pick == 0:
        return laid_on_route(learned, ctx)
    return learned if pick == 1 else proposals[pick]


def make_policy(name: str, *, config=None, workdir=None, store_shapes: dict | None = None):
    """The policy called `name` (`POLICIES`); the planner needs a config and a trained workdir."""
    simple = {
        "log-replay": LogReplay,
        "constant-velocity": ConstantVelocity,
        "stand-still": StandStill,
        "pdm-closed": pdm.PDMClosed,
    }
    if name in simple:
        return simple[name]()
    if name not in LEARNED_POLICIES:
        raise PolicyError(f"unknown policy {name!r}; known: {', '.join(POLICIES)}")
    if config is None or workdir is None:
        raise PolicyError(f"policy {name} needs --config FILE and --workdir DIR (a trained run)")
    return Planner.from_workdir(config, workdir, store_shapes or {}, checked=name == "planner")
