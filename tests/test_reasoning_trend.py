"""The ego's own trend: its acceleration from timed past poses, the trend facts and the A11 axioms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsjax.reasoning import Reasoner
from nsjax.reasoning import config as rconfig
from nsjax.reasoning import facts as F
from nsjax.reasoning import validate
from nsjax.reasoning.scene import SceneError, ego_acceleration, ego_speed, ego_speed_known, validate_scene
from reasoning_helpers import obj, scene

CFG = rconfig.get_section()


@pytest.fixture(scope="module")
def axioms_only():
    return Reasoner(CFG, extractor=None)


def with_accel(s, a):
    s["ego"]["acceleration"] = a
    return s


def test_acceleration_and_speed_from_timed_past_poses_hand_derived():
    # past poses 1.5, 1.0 and 0.45 s back at x = -12.0, -7.4 and -3.0 m
    hxy = np.array([[-12.0, 0.0], [-7.4, 0.0], [-3.0, 0.0]])
    ht = np.array([-1.5, -1.0, -0.45])
    hv = np.ones(3, bool)
    # last interval: 3.0 m in 0.45 s = 6.667 m/s; the one before: 4.4 m in 0.55 s = 8.0 m/s;
    # midpoints 0.5 s apart ((0.45 + 0.55) / 2): a = (6.667 - 8.0) / 0.5 = -2.667 m/s^2
    assert ego_acceleration(hxy, hv, ht) == pytest.approx((3.0 / 0.45 - 8.0) / 0.5)
    assert ego_speed(0.0, False, hxy, hv, ht) == pytest.approx(3.0 / 0.45)  # the pose's own time, not 0.5 s
    assert ego_speed(0.0, False, hxy, hv) == pytest.approx(6.0)  # without pose times: one 0.5 s keyframe
    # one past pose only: a speed but no acceleration; none: neither (speed 0, not known)
    hv1 = np.array([False, False, True])
    assert math.isnan(ego_acceleration(hxy, hv1, ht)) and ego_speed_known(False, hv1)
    assert ego_speed(0.0, False, hxy, np.zeros(3, bool), ht) == 0.0 and not ego_speed_known(False, np.zeros(3, bool))
    # stacked frames (N, H, 2)
    a = ego_acceleration(np.stack([hxy, hxy]), np.stack([hv, hv1]), np.stack([ht, ht]))
    assert a[0] == pytest.approx(-2.667, abs=1e-3) and math.isnan(a[1])


def test_trend_facts_hand_derived():
    enc = lambda v, a: [t for t in F.encode(validate_scene(with_accel(scene(v), a)), CFG).text if t.startswith("ego_")]
    assert enc(3.0, 0.7) == ["ego_speed(3).", "ego_accelerating."]  # at the 0.7 m/s^2 threshold
    assert enc(3.0, 0.69) == ["ego_speed(3)."]
    # 9 m/s at -2 m/s^2: braking firmly (<= -1.5), stands after 4.5 s > 2.5 s: not stopping
    assert enc(9.0, -2.0) == ["ego_speed(9).", "ego_braking."]
    # 2 m/s at -0.8 m/s^2: stands after 2.5 s: stopping, not braking firmly
    assert enc(2.0, -0.8) == ["ego_speed(2).", "ego_stopping."]
    assert enc(0.4, -0.8) == ["ego_speed(0)."]  # below the moving speed: standing already, not stopping
    assert enc(5.0, None) == ["ego_speed(5)."]  # unknown acceleration: no trend facts


def test_malformed_acceleration_names_the_field():
    with pytest.raises(SceneError, match="ego.acceleration"):
        validate_scene({"ego": {"speed": 1.0, "command": "left", "acceleration": "up"}})
    with pytest.raises(SceneError, match="ego.acceleration"):
        validate_scene({"ego": {"speed": 1.0, "command": "left", "acceleration": float("inf")}})


def test_departing_ego_speeds_up_on_its_route(axioms_only):
    # 1.0 m/s (creep) speeding up at 1 m/s^2: one class up, slow; the same turning left keeps the turn
    d = axioms_only.decide(with_accel(scene(1.0), 1.0))
    assert (d.action, d.speed) == ("keep_lane", "slow")
    d = axioms_only.decide(with_accel(scene(1.0, command="left"), 1.0))
    assert (d.action, d.speed) == ("turn_left", "slow")
    # at 3 m/s (slow): normal; at 10 m/s (normal) speeding up is not departing: the current speed
    assert axioms_only.decide(with_accel(scene(3.0), 1.0)).speed == "normal"
    assert axioms_only.decide(with_accel(scene(10.0), 1.0)).speed == "current"
    assert axioms_only.decide(scene(1.0)).speed == "current"  # no trend known


def test_braking_ego_is_capped_and_a_stopping_one_stops_on_its_route(axioms_only):
    # 9 m/s (normal) braking at 2 m/s^2: capped one class down, slow
    d = axioms_only.decide(with_accel(scene(9.0), -2.0))
    assert (d.action, d.speed) == ("keep_lane", "slow") and d.trace["lowered_by"] == ["ego_braking"]
    # 5 m/s at -2.5 m/s^2 stands within 2 s: zero, still turning left (a cap lowers, it keeps the action)
    d = axioms_only.decide(with_accel(scene(5.0, command="left"), -2.5))
    assert (d.action, d.speed) == ("turn_left", "zero") and d.trace["lowered_by"] == ["ego_stopping"]
    # still rolling at 0.6 m/s (the zero class) and stopping: zero, not `current`
    d = axioms_only.decide(with_accel(scene(0.6), -0.5))
    assert d.speed == "zero"


def test_trend_never_overrides_safety(axioms_only):
    # speeding up from 3 m/s with a pedestrian crossing 5 m ahead: still a stop
    d = axioms_only.decide(with_accel(scene(3.0, [obj("pedestrian", 5.0)]), 1.5))
    assert d.speed == "zero", d.trace["fired_axioms"]
    # departing behind a stopped car 10 m ahead at 5 m/s: the queue approach (creep) bounds it
    d = axioms_only.decide(with_accel(scene(5.0, [obj("vehicle", 10.0)]), 1.0))
    assert (d.action, d.speed) == ("yield", "creep")


def test_every_emitted_predicate_is_in_the_rule_vocabulary():
    # every predicate the encoder emits (object/8 as its o_* parts) is declared for rules and validated
    s = with_accel(
        scene(
            10.0, [obj("vehicle", 8.0, vx=14.0), obj("traffic_cone", 30.0, 0.9)], speed_limit=12.0, left_lane_free=True
        ),
        -2.0,
    )
    # 20 m straight (the lead stays in the path), then a left bend of R = 8 m (10 m/s: 12.5 m/s^2 > 3: sharp)
    bend = [[20.0 + 8.0 * math.sin(k / 8), 8.0 * (1 - math.cos(k / 8))] for k in range(2, 12, 2)]
    s["path"] = {"points": [[2.0 * i, 0.0] for i in range(11)] + bend}
    f = F.encode(validate_scene(s), CFG)
    names = {(a[0], len(a) - 1) for a in f.atoms}
    assert {("sharp_curve", 0), ("lead_pulling_away", 0), ("ego_braking", 0)} <= names
    declared = set(F.FACT_PREDICATES) | {(f"o_{k}", 2) for k in ("cat", "dist", "speed", "head", "pos", "attr", "ttc")}
    assert names <= declared
    assert set(validate._SIGNATURES) == set(F.FACT_PREDICATES)
    v = validate.validate_rules("suggestion(keep_lane, slow, comfort) :- ego_stopping, sharp_curve.", CFG)
    assert not v.rejected and v.rules[0].body == "ego_stopping, sharp_curve"
