"""Each axiom on constructed scenes; uniqueness and the never-faster property proved with Clingo."""

from __future__ import annotations

import clingo
import numpy as np
import pytest

from nsjax import vocab
from nsjax.reasoning import Reasoner, engine
from nsjax.reasoning import config as rconfig
from nsjax.reasoning import facts as F
from reasoning_helpers import obj, scene

CFG = rconfig.get_section()


@pytest.fixture(scope="module")
def axioms_only():
    return Reasoner(CFG, extractor=None)


def decide(r, s, rules=None):
    d = r.decide(s, rules)
    return (d.action, d.speed, d.tier), d.trace


@pytest.mark.parametrize(
    "name, s, expected, fired",
    [
        # TTC = 5 m / 10 m/s = 0.5 s < 1.5 s
        (
            "emergency_brake",
            scene(10.0, [obj("vehicle", 5.0)]),
            ("emergency_stop", "zero", "emergency"),
            {"emergency_brake", "ttc_warning"},
        ),
        # ego still, something 1.5 m ahead in the path: hold (standstill gap 2 m, queue gap 5 m)
        (
            "standstill_gap",
            scene(0.0, [obj("vehicle", 1.5)]),
            ("yield", "zero", "safety"),
            {"standstill_gap", "queue_stop"},
        ),
        # pedestrian 20 m ahead, ego 8 m/s: stop distance 8 + 64/6 + 3 = 21.7 m >= 20 (within); TTC 2.5 s < 3 s
        (
            "yield_vru",
            scene(8.0, [obj("pedestrian", 20.0)]),
            ("yield", "creep", "safety"),
            {"yield_vru", "ttc_warning"},
        ),
        # pedestrian 5 m ahead, ego 2 m/s: within 2 + 4/6 + 3 = 5.7 m and closer than 8 m: stop
        (
            "yield_vru_stop",
            scene(2.0, [obj("pedestrian", 5.0)]),
            ("yield", "zero", "safety"),
            {"yield_vru", "yield_vru_stop"},
        ),
        # pedestrian entering from the left (see test_reasoning_facts): TTC 1.67 s, within stop distance
        (
            "yield_vru_entering",
            scene(6.0, [obj("pedestrian", 10.0, 4.0, vy=-1.5)]),
            ("yield", "creep", "safety"),
            {"yield_vru", "ttc_warning"},
        ),
        # a lead 12 m ahead at 8 m/s, ego 10 m/s: closing 2 m/s, headway 1.2 s < 1.5 s (TTC 6 s: no warning;
        # relative stopping distance 2 * 1 + (100 - 64) / 6 + 3 = 11 m < 12 m: not within it)
        (
            "safe_following",
            scene(10.0, [obj("vehicle", 12.0, vx=8.0)]),
            ("keep_lane", "slow", "safety"),
            {"safe_following"},
        ),
        # an oncoming car 15 m ahead at 10 m/s (closing 20 m/s: TTC 0.75 s), its centre 0.9 m left of the ego's: its
        # right edge at 0.9 - 0.95 = -0.05 m needs a shift of hw 1.425 + 0.05 = 1.475 m <= evade_max 1.75 to the
        # right (more than a nudge's 1 m): evade there at the current speed instead of braking (A1, A4, A5 stand down)
        (
            "evade_oncoming",
            scene(10.0, [obj("vehicle", 15.0, 0.9, vx=-10.0, yaw=np.pi)]),
            ("nudge_right", "current", "emergency"),
            {"evade_oncoming"},
        ),
        (
            "evade_oncoming_left",
            scene(10.0, [obj("vehicle", 15.0, -0.9, vx=-10.0, yaw=np.pi)]),
            ("nudge_left", "current", "emergency"),
            {"evade_oncoming"},
        ),
        # head-on in the corridor's centre: a 2.375 m shift either way is more than evade_max: brake
        (
            "oncoming_head_on",
            scene(10.0, [obj("vehicle", 15.0, 0.0, vx=-10.0, yaw=np.pi)]),
            ("emergency_stop", "zero", "emergency"),
            {"emergency_brake"},
        ),
        # stopped car 10 m ahead, ego 5 m/s: within 5 + 25/6 + 3 = 12.2 m: approach at creep
        (
            "queue_approach",
            scene(5.0, [obj("vehicle", 10.0)]),
            ("yield", "creep", "safety"),
            {"queue_approach", "ttc_warning"},
        ),
        # a car parked 10 m ahead with its centre 1.6 m right of the ego's: its left edge at -1.6 + 0.95 = -0.65 m
        # reaches 1.225 - 0.65 = 0.575 m into the corridor (<= a nudge's 1 m): passed on the left as a cone is
        ("pass_parked", scene(5.0, [obj("vehicle", 10.0, -1.6)]), ("nudge_left", "slow", "safety"), {"nudge_left"}),
        # ... and when the ego stands beside one 1 m ahead: no standstill gap, no hold
        (
            "pass_parked_standing",
            scene(0.0, [obj("vehicle", 1.0, -1.6)]),
            ("nudge_left", "slow", "safety"),
            {"nudge_left"},
        ),
        # cone in the right half of the corridor 12 m ahead: pass on the left (0.525 m shift <= 1 m)
        (
            "nudge_left",
            scene(5.0, [obj("traffic_cone", 12.0, -0.9)]),
            ("nudge_left", "slow", "safety"),
            {"nudge_left", "ttc_warning"},
        ),
        (
            "nudge_right",
            scene(5.0, [obj("traffic_cone", 12.0, 0.9)]),
            ("nudge_right", "slow", "safety"),
            {"nudge_right", "ttc_warning"},
        ),
        # a 2 m barrier across the lane centre cannot be nudged around: stop
        (
            "stop_for_obstacle",
            scene(5.0, [obj("barrier", 12.0, yaw=np.pi / 2)]),
            ("yield", "zero", "safety"),
            {"stop_for_obstacle"},
        ),
        # the left band is taken by a car beside the ego: the left pass is blocked, the right impossible: stop
        (
            "side_blocked",
            scene(5.0, [obj("traffic_cone", 12.0, -0.9), obj("vehicle", 0.0, 2.6)]),
            ("yield", "zero", "safety"),
            {"stop_for_obstacle"},
        ),
        # without a map the corridor is the arc the ego's speed allows: turn at the current speed, 5 m/s: `slow`
        # (a sharp map curve slows a faster turn: tests/test_reasoning_corridor.py)
        ("turn_left", scene(5.0, command="left"), ("turn_left", "slow", "efficiency"), {"turn_left"}),
        ("turn_right", scene(5.0, command="right"), ("turn_right", "slow", "efficiency"), {"turn_right"}),
        # a free path: keep the current speed (nuScenes has no limits; the caps bound it)
        ("cruise", scene(5.0), ("keep_lane", "current", "efficiency"), {"cruise"}),
        # a lead 25 m ahead at the ego's speed: nothing to react to, but the path is not free: the default
        ("default", scene(5.0, [obj("vehicle", 25.0, vx=5.0)]), ("keep_lane", "current", "comfort"), {"default"}),
        # caps lower a suggestion's speed: limit 5 m/s -> slow (4.0 m/s nominal); cruise at current (10 m/s: normal) -> slow
        ("speed_limit", scene(10.0, speed_limit=5.0), ("keep_lane", "slow", "efficiency"), {"cruise", "speed_limit"}),
        # a cyclist riding in the lane 9 m ahead at the ego's 9 m/s: nothing closes in, but the speed is capped at slow
        (
            "vru_near",
            scene(9.0, [obj("cyclist", 9.0, vx=9.0)]),
            ("keep_lane", "slow", "comfort"),
            {"default", "vru_near"},
        ),
    ],
)
def test_axiom(axioms_only, name, s, expected, fired):
    got, trace = decide(axioms_only, s)
    assert got == expected, trace
    assert fired <= set(trace["fired_axioms"]), trace["fired_axioms"]
    assert "default" in trace["fired_axioms"]


def test_an_evasion_is_not_slowed_by_the_hazard_it_evades(axioms_only):
    s = scene(10.0, [obj("vehicle", 15.0, 0.9, vx=-10.0, yaw=np.pi)])
    got, trace = decide(axioms_only, s)
    assert got == ("nudge_right", "current", "emergency")
    assert not {"emergency_brake", "ttc_warning", "safe_following"} & set(trace["fired_axioms"]), trace["fired_axioms"]
    # a vehicle coming the same way (a slower lead) is no evasion: the usual slow-down
    got, _ = decide(axioms_only, scene(10.0, [obj("vehicle", 15.0, 0.9, vx=2.0)]))
    assert got[0] != "nudge_right"


def test_a_parked_car_is_passed_not_queued_behind(axioms_only):
    got, trace = decide(axioms_only, scene(8.0, [obj("vehicle", 6.0, -1.6)]))  # TTC 0.75 s: no emergency stop
    assert got == ("nudge_left", "slow", "safety")
    assert not {"emergency_brake", "ttc_warning", "queue_approach", "queue_stop", "standstill_gap"} & set(
        trace["fired_axioms"]
    )
    # the left band taken by a car beside the ego: no pass, it is queued behind
    got, trace = decide(axioms_only, scene(5.0, [obj("vehicle", 10.0, -1.6), obj("vehicle", 0.0, 2.6)]))
    assert got == ("yield", "creep", "safety") and "queue_approach" in trace["fired_axioms"]
    # reaching 1.225 - (-1.1 + 0.95) = 1.375 m into the corridor (more than a nudge): queued behind
    got, trace = decide(axioms_only, scene(5.0, [obj("vehicle", 10.0, -1.1)]))
    assert got == ("yield", "creep", "safety") and "queue_approach" in trace["fired_axioms"]


def test_a_stalled_car_is_passed_in_a_free_lane_beside_else_queued_behind(axioms_only):
    # a car standing in the ego's lane 12 m ahead (within static_detect 15 m), ego at 8 m/s: queued behind
    # (A6, with A4's slow-down: TTC 1.5 s) where no lane beside is free ...
    stalled = obj("vehicle", 12.0)
    got, trace = decide(axioms_only, scene(8.0, [stalled]))
    assert got[0] == "yield" and "queue_approach" in trace["fired_axioms"]
    # ... changed round in the free lane at the current speed where one is, left first; A1, A4, A6 stand down
    got, trace = decide(axioms_only, scene(8.0, [stalled], right_lane_free=True))
    assert got == ("change_lane_right", "current", "safety")
    assert not {"queue_approach", "queue_stop", "ttc_warning", "emergency_brake"} & set(trace["fired_axioms"])
    got, _ = decide(axioms_only, scene(8.0, [stalled], left_lane_free=True, right_lane_free=True))
    assert got == ("change_lane_left", "current", "safety")
    # seen from an ego yawed 25 deg into its change (the car's heading 30 deg in the facts' 30 deg steps): still a
    # car stalled in the lane, passed; one standing across the path (90 deg) is crossing traffic, not passed
    got, _ = decide(axioms_only, scene(8.0, [obj("vehicle", 12.0, yaw=np.radians(-25.0))], right_lane_free=True))
    assert got == ("change_lane_right", "current", "safety")
    got, _ = decide(axioms_only, scene(8.0, [obj("vehicle", 12.0, yaw=np.radians(90.0))], right_lane_free=True))
    assert got[0] != "change_lane_right"
    # beyond reach (40 m ahead, outside both static_detect and the stopping distance 8 + 64 / 6 + 3 = 21.7 m): no
    # change yet; within the standstill gap A2 still holds the ego
    got, trace = decide(axioms_only, scene(8.0, [obj("vehicle", 40.0)], right_lane_free=True))
    assert got[0] != "change_lane_right" and "change_lane_round" not in trace["fired_axioms"]
    got, trace = decide(axioms_only, scene(0.0, [obj("vehicle", 1.0)], right_lane_free=True))
    assert got == ("yield", "zero", "safety") and "standstill_gap" in trace["fired_axioms"]


def test_caps_record_what_lowered_the_speed(axioms_only):
    _, trace = decide(axioms_only, scene(10.0, speed_limit=5.0))
    assert trace["lowered_by"] == ["speed_limit"]
    assert trace["winner"]["speed"] == "current"  # the suggestion kept its action, only its speed was lowered


def test_lane_change_vetoed_unless_lane_free(axioms_only):
    busy = [obj("vehicle", 25.0, vx=5.0)]
    rule = "suggestion(change_lane_left, normal, efficiency)."
    got, trace = decide(axioms_only, scene(5.0, busy, left_lane_free=True), rule)
    assert got == ("change_lane_left", "normal", "efficiency")
    got, trace = decide(axioms_only, scene(5.0, busy, left_lane_free=False), rule)
    assert got == ("keep_lane", "current", "comfort")
    lost = [o for o in trace["overridden"] if o["suggestion"]["source"] == "rule:r1"]
    assert lost and lost[0]["reason"].startswith("forbidden")


def test_rules_never_outrank_axioms_of_their_tier(axioms_only):
    # ttc_warning (safety, keep_lane slow) vs a cautious extracted safety rule yield creep: the axiom wins its tier
    s = scene(10.0, [obj("vehicle", 22.0)])  # TTC 2.2 s
    got, trace = decide(axioms_only, s, "suggestion(yield, creep, safety).")
    assert got[2] == "safety" and trace["winner"]["source"].startswith("axiom:")
    # a cautious emergency rule is a higher tier and may win, at zero speed
    got, _ = decide(
        axioms_only, s, "suggestion(yield, zero, emergency) :- lead(I), object(I, vehicle, D, _, _, _, _, _), D < 30."
    )
    assert got == ("yield", "zero", "emergency")


def test_rule_never_faster_than_the_axioms_allow(axioms_only):
    # a car standing across the path (crossing traffic: queued behind, not changed round, A6c) within the
    # stopping distance, a free lane on the left
    s = scene(10.0, [obj("vehicle", 22.0, yaw=np.pi / 2)], left_lane_free=True)
    alone, _ = decide(axioms_only, s)
    assert alone == ("yield", "creep", "safety")
    for rule in (
        "suggestion(keep_lane, fast, emergency).",
        "suggestion(change_lane_left, fast, safety).",
        "suggestion(keep_lane, fast, legal).",
    ):
        got, trace = decide(axioms_only, s, rule)
        assert got == alone, (rule, trace)
        assert trace["demoted_rules"] and trace["demoted_rules"][0]["type"] == "efficiency"


def _proof_control(check: str) -> clingo.Control:
    """Base + arbitration with EVERY input atom free, and every possible extracted suggestion free too."""
    acts, spd, typ = (";".join(t) for t in (vocab.ACTIONS, vocab.SPEEDS, vocab.RULE_TYPES))
    ctl = clingo.Control(["--warn=none"])
    ctl.add(
        "base", [], engine.base_program(CFG) + f"#external xs(G,A,S,T) : G=(0;1), A=({acts}), S=({spd}), T=({typ}).\n"
    )
    ctl.add("arbitrate", ["k"], engine.read_axiom(engine.ARBITRATION_FILE))
    ctl.add("check", [], check)
    ctl.ground([("base", []), ("arbitrate", [clingo.Number(0)]), ("check", [])])
    n = 0
    for sa in ctl.symbolic_atoms:
        if sa.is_external:
            ctl.assign_external(sa.literal, None)  # free: the solver may pick any truth value
            n += 1
    assert n > 2000
    ctl.assign_external(clingo.Function("on", [clingo.Number(0)]), True)
    return ctl


@pytest.mark.parametrize(
    "violation",
    [
        # not exactly one final decision
        "one :- 1 = #count{ A,S : final_decision(0,A,S) }. :- one.",
        # not exactly one final tier
        "one :- 1 = #count{ T : final_tier(0,T) }. :- one.",
        # a final speed above the allowance of the caps and the emergency/safety/legal axioms (an emergency winner:
        # above that allowance without the ego's own trend, the efficiency-tier caps)
        "bad :- final_decision(0,_,S), final_tier(0,T), T != emergency, rank(S,R), aminlim(M), R > M. :- not bad.",
        "bad :- final_decision(0,_,S), final_tier(0,emergency), rank(S,R), eminlim(M), R > M. :- not bad.",
        # an extracted rule winning against an axiom of the same or a higher tier
        "bad :- win(0,rule,_,_,_,T), tier(T,TR), c0(0,axiom,_,_,_,T2), tier(T2,TR2), TR2 <= TR. :- not bad.",
        # a winner that is forbidden
        "bad :- win(0,_,_,A,_,_), forbid(A). :- not bad.",
    ],
)
def test_no_input_violates_the_arbitration(violation):
    # Clingo searches all 2^n input assignments (and all extracted suggestions) for a counterexample.
    assert _proof_control(violation).solve().unsatisfiable


def test_proof_harness_can_find_models():
    # the same harness finds inputs with a rule winning and with a lowered speed: the proofs are not vacuous
    for check in (
        "ok :- win(0,rule,_,_,_,_). :- not ok.",
        "ok :- lowered(0). :- not ok.",
        "ok :- final_decision(0,emergency_stop,zero). :- not ok.",
    ):
        assert _proof_control(check).solve().satisfiable


def test_random_scenes_always_one_decision():
    rng = np.random.default_rng(0)
    r = Reasoner(CFG)  # template rules included
    seen = set()
    for _ in range(150):
        n = int(rng.integers(0, 40))
        objs = [
            {
                "category": str(rng.choice(vocab.CATEGORIES)),
                "x": float(rng.uniform(-12, 65)),
                "y": float(rng.uniform(-13, 13)),
                "vx": float(rng.normal(0, 5)),
                "vy": float(rng.normal(0, 1.5)),
                "length": float(rng.uniform(0.3, 6)),
                "width": float(rng.uniform(0.3, 2.6)),
                "yaw": float(rng.uniform(-3.2, 3.2)),
            }
            for _ in range(n)
        ]
        m = {k: bool(rng.random() < 0.5) for k in ("left_lane_free", "right_lane_free")}
        if rng.random() < 0.5:
            m["speed_limit"] = float(rng.uniform(2, 30))
        d = r.decide(
            {
                "ego": {"speed": float(rng.uniform(0, 20)), "command": str(rng.choice(vocab.COMMANDS))},
                "objects": objs,
                "map": m,
            }
        )
        assert d.action in vocab.ACTIONS and d.speed in vocab.SPEEDS and d.tier in vocab.RULE_TYPES
        seen.add(d.action)
    assert len(seen) >= 4  # the random scenes exercise several axioms


def test_exhaustive_frame_level_combinations(axioms_only):
    # Every combination of the frame-level inputs (command, current speed, lanes, sides, limit class), no objects.
    eng = axioms_only.engine
    count = 0
    for cmd in vocab.COMMANDS:
        for cur in F.SPEED_CLASSES:
            for lanes in range(4):
                for sides in range(4):
                    for lim in (None, *F.SPEED_CLASSES):
                        atoms = [("command", cmd), ("current_speed", cur), ("ego_speed", 5), ("stop_distance", 10)]
                        atoms += [("left_lane_free",)] * (lanes & 1) + [("right_lane_free",)] * (lanes >> 1)
                        atoms += [("side_clear", "left")] * (sides & 1) + [("side_clear", "right")] * (sides >> 1)
                        if lim:
                            atoms += [("limit_class", lim), ("speed_limit", 10)]
                        out = eng.decide(atoms)
                        expected_action = {"left": "turn_left", "right": "turn_right", "straight": "keep_lane"}[cmd]
                        assert out.action == expected_action
                        if lim is not None:
                            assert F.SPEED_CLASSES.index(
                                out.speed if out.speed != "current" else cur
                            ) <= F.SPEED_CLASSES.index(lim)
                        count += 1
    assert count == 3 * 5 * 4 * 4 * 6


def test_engine_rebuilds_give_identical_decisions():
    # Tiny rebuild limits force every rebuild path (pool kept under one copy; pool dropped) on a rule stream.
    small = rconfig.get_section()
    small.rebuild_parts, small.rebuild_rules = 2, 3
    a, b = Reasoner(CFG, extractor=None), Reasoner(small, extractor=None)
    rules = [
        f"suggestion(yield, creep, safety) :- lead(I), object(I, vehicle, D, _, _, _, _, _), D < {d}."
        for d in (10, 20, 30, 40)
    ]
    rules += [
        "suggestion(change_lane_left, normal, efficiency) :- left_lane_free.",
        "suggestion(keep_lane, fast, comfort).",
    ]
    rng = np.random.default_rng(1)
    for i in range(40):
        s = scene(
            float(rng.uniform(0, 12)),
            [obj("vehicle", float(rng.uniform(3, 45)), vx=float(rng.uniform(0, 8)))],
            left_lane_free=bool(i % 2),
        )
        pick = [rules[j] for j in rng.choice(len(rules), size=int(rng.integers(0, 4)), replace=False)]
        da, db = a.decide(s, pick), b.decide(s, pick)
        assert (da.action, da.speed, da.tier) == (db.action, db.speed, db.tier)
        assert da.trace["winner"] == db.trace["winner"]
    assert b.engine.rebuilds > 3 and a.engine.rebuilds == 1
