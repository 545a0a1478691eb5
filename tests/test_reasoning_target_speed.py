"""No decision asks for a speed past a hazard: the axioms check the speed a suggestion asks for.

The safety axioms read facts computed at the ego's current speed (stopping
distance, TTC, headway). A rule of any tier asking for a faster class must
not win where the same axioms, at that class's speed, would slow the ego
down: the encoder states `unsafe_speed(Class)` and the arbitration caps the
decision below it (`speed_hazard`, nsjax/reasoning/facts.py).

The reference here is the engine itself, re-run with the ego at the decided
class's nominal speed and no rules: the slowest speed its emergency, safety
and legal axioms and its caps allow there must not be below the decision.
"""

from __future__ import annotations

import pytest

from nsjax import vocab
from nsjax.reasoning import Reasoner
from nsjax.reasoning import config as rconfig
from nsjax.reasoning import facts as F
from nsjax.reasoning.scene import validate_scene
from reasoning_helpers import obj, scene

CFG = rconfig.get_section()
NOMINAL = dict(zip(F.SPEED_CLASSES, (0.0, CFG.speed_creep, CFG.speed_slow, CFG.speed_normal, CFG.speed_fast)))
RANK = {c: i for i, c in enumerate(F.SPEED_CLASSES)}
BOUNDING_TIERS = ("emergency", "safety", "legal")


@pytest.fixture(scope="module")
def reasoner():
    return Reasoner(CFG, extractor=None)


def _rank(speed: str, ego_speed: float) -> int:
    return RANK[F.speed_class(ego_speed, CFG) if speed == "current" else speed]


def axioms_bound(reasoner, s: dict, speed: float) -> int:
    """The lowest speed rank the axioms allow with the ego of scene `s` driving at `speed` (no rules)."""
    at = dict(s, ego=dict(s["ego"], speed=speed))
    trace = reasoner.decide(at).trace
    ranks = [
        _rank(g["speed"], speed)
        for g in trace["suggestions"]
        if g["source"].startswith("axiom:") and g["tier"] in BOUNDING_TIERS
    ]
    ranks += [RANK[c["max_speed"]] for c in trace["caps"]]
    return min(ranks, default=len(F.SPEED_CLASSES))


def test_the_reported_case_a_fast_rule_towards_a_standing_pedestrian(reasoner):
    # ego 5 m/s (slow), pedestrian standing 25 m ahead in the path. At fast (13.9 m/s) the stopping distance is
    # 13.9 + 13.9^2 / 6 + 3 = 49.1 m >= 25 m: yield_vru would fire there. At normal (8.3 m/s): 8.3 + 8.3^2 / 6 + 3
    # = 22.8 m < 25 m, TTC 25 / 8.3 = 3.01 s (not under 3 s): nothing fires. The rule is capped to normal.
    s = scene(5.0, [obj("pedestrian", 25.0)])
    rule = "suggestion(keep_lane, fast, safety) :- object(V, pedestrian, _, _, _, _, _, _), in_path(V)."
    d = reasoner.decide(s, rule)
    assert (d.action, d.speed) == ("keep_lane", "normal"), d.trace
    assert d.trace["lowered_by"] == ["speed_hazard"]
    assert {"axiom": "speed_hazard", "max_speed": "normal"} in d.trace["caps"]
    assert axioms_bound(reasoner, s, NOMINAL["normal"]) >= RANK["normal"]
    assert axioms_bound(reasoner, s, NOMINAL["fast"]) < RANK["fast"]  # what was forbidden


def unsafe(s: dict) -> list:
    return [t for t in F.encode(validate_scene(s), CFG).text if t.startswith("unsafe_speed")]


def test_unsafe_speed_facts_by_hand():
    # stopped car 30 m ahead, ego 8.3 m/s (normal): at fast, 13.9 + 32.2 + 3 = 49.1 m >= 30 (queue_approach)
    assert unsafe(scene(8.3, [obj("vehicle", 30.0)])) == ["unsafe_speed(fast)."]
    # a lead at 3 m/s, 20 m ahead, ego standing: headway at slow 20 / 4 = 5 s, normal 2.4 s, fast 1.44 s < 1.5 s;
    # TTC at normal 20 / 5.3 = 3.77 s, at fast 20 / 10.9 = 1.83 s < 3 s; relative stopping distance at normal
    # (8.3 - 3) + (8.3^2 - 9) / 6 + 3 = 18.3 m < 20 (a moving lead is no queue anyway)
    assert unsafe(scene(0.0, [obj("vehicle", 20.0, vx=3.0)])) == ["unsafe_speed(fast)."]
    # nothing in the path: no class is unsafe; classes at or below the current one are never stated
    assert unsafe(scene(2.0)) == []
    assert unsafe(scene(13.9, [obj("pedestrian", 20.0)])) == []
    # a standing pedestrian 25 m ahead, ego 5 m/s (slow): fast's stopping distance 49.1 m reaches it
    assert unsafe(scene(5.0, [obj("pedestrian", 25.0)])) == ["unsafe_speed(fast)."]


HAZARDS = {
    "standing pedestrian": lambda gap: obj("pedestrian", gap),
    "slow cyclist": lambda gap: obj("cyclist", gap, vx=2.0),
    "stopped vehicle": lambda gap: obj("vehicle", gap),
    "slower lead": lambda gap: obj("vehicle", gap, vx=3.0),
}
GAPS = (4.0, 7.0, 11.0, 16.0, 21.0, 26.0, 32.0, 40.0, 50.0)
EGO_SPEEDS = (0.0, 1.5, 4.0, 6.0, 8.3)


@pytest.mark.parametrize("hazard", sorted(HAZARDS))
def test_no_action_speed_pair_beats_the_axioms_at_its_speed(reasoner, hazard):
    rules = [f"suggestion({a}, {s}, efficiency) :- command(straight)." for a in vocab.ACTIONS for s in vocab.SPEEDS]
    raised = capped = 0
    for gap in GAPS:
        for v in EGO_SPEEDS:
            s = scene(v, [HAZARDS[hazard](gap)], left_lane_free=True, right_lane_free=True)
            bounds = {}
            for rule in rules:
                d = reasoner.decide(s, rule)
                r = _rank(d.speed, v)
                capped += "speed_hazard" in d.trace["lowered_by"]
                if r <= _rank("current", v):
                    continue  # not faster than now: the axioms read the current speed's facts directly
                raised += 1
                if r not in bounds:
                    bounds[r] = axioms_bound(reasoner, s, NOMINAL[F.SPEED_CLASSES[r]])
                assert bounds[r] >= r, (hazard, gap, v, rule, d.action, d.speed, d.trace["caps"])
    assert raised > 20 and capped > 20  # both sides of the property were exercised


@pytest.mark.parametrize("tier", ["emergency", "safety", "legal"])
def test_higher_tiers_are_checked_at_their_speed_too(reasoner, tier):
    # rules whose body reads the hazard (kept at their tier where the validator allows it, demoted otherwise)
    body = "object(V, _, _, _, _, _, _, _), in_path(V)"
    for hazard, make in HAZARDS.items():
        for gap in GAPS:
            for v in (1.5, 4.0):
                s = scene(v, [make(gap)])
                for speed in ("normal", "fast"):
                    d = reasoner.decide(s, f"suggestion(keep_lane, {speed}, {tier}) :- {body}.")
                    r = _rank(d.speed, v)
                    if r > _rank("current", v):
                        assert axioms_bound(reasoner, s, NOMINAL[F.SPEED_CLASSES[r]]) >= r, (hazard, gap, v, speed)
