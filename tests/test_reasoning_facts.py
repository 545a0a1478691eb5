"""Scene contract and facts encoder, checked against hand-derived numbers."""

from __future__ import annotations

import math

import pytest

from nsjax.reasoning import config as rconfig
from nsjax.reasoning import Reasoner
from nsjax.reasoning import facts as F
from nsjax.reasoning.scene import SceneError, validate_scene
from reasoning_helpers import obj, scene

CFG = rconfig.get_section()


def encode(s):
    return F.encode(validate_scene(s), CFG)


def test_contract_example_validates_and_fills_defaults():
    s = validate_scene(
        {
            "ego": {"speed": 6.9, "command": "straight"},
            "objects": [{"id": "p1", "category": "pedestrian", "x": 4.5, "y": 0.3, "vx": 0.0, "vy": -1.2}],
            "map": {"left_lane_free": True, "right_lane_free": False, "speed_limit": 13.9},
        }
    )
    o = s["objects"][0]
    assert (o["length"], o["width"]) == (0.7, 0.7)  # category default size
    assert o["yaw"] == pytest.approx(-math.pi / 2)  # direction of motion
    assert s["map"] == {"left_lane_free": True, "right_lane_free": False, "speed_limit": 13.9}


@pytest.mark.parametrize(
    "bad, field",
    [
        ({"objects": []}, "ego"),
        ({"ego": {"speed": 1.0}}, "ego.command"),
        ({"ego": {"speed": "fast", "command": "straight"}}, "ego.speed"),
        ({"ego": {"speed": 1.0, "command": "up"}}, "ego.command"),
        (
            {"ego": {"speed": 1.0, "command": "left"}, "objects": [{"category": "car", "x": 1, "y": 0}]},
            "objects[0].category",
        ),
        ({"ego": {"speed": 1.0, "command": "left"}, "objects": [{"category": "vehicle", "y": 0}]}, "objects[0].x"),
        (
            {"ego": {"speed": 1.0, "command": "left"}, "objects": [{"category": "vehicle", "x": 1, "y": 0, "vel": 2}]},
            "objects[0]: unknown field 'vel'",
        ),
        (
            {
                "ego": {"speed": 1.0, "command": "left"},
                "objects": [{"category": "vehicle", "x": 1, "y": 0, "width": -1}],
            },
            "objects[0].width",
        ),
        (
            {"ego": {"speed": 1.0, "command": "left"}, "objects": [{"category": "vehicle", "x": float("nan"), "y": 0}]},
            "objects[0].x",
        ),
        ({"ego": {"speed": 1.0, "command": "left"}, "map": {"speed_limit": 0}}, "map.speed_limit"),
        ({"ego": {"speed": 1.0, "command": "left"}, "map": {"left_lane_free": "yes"}}, "map.left_lane_free"),
        ({"ego": {"speed": 1.0, "command": "left"}, "map": {"lanes": 2}}, "map: unknown field 'lanes'"),
        (
            {
                "ego": {"speed": 1.0, "command": "left"},
                "objects": [
                    {"id": "a", "category": "vehicle", "x": 1, "y": 0},
                    {"id": "a", "category": "vehicle", "x": 2, "y": 0},
                ],
            },
            "objects[1].id",
        ),
    ],
)
def test_malformed_scene_names_the_field(bad, field):
    with pytest.raises(SceneError, match=field.replace("[", r"\[").replace("]", r"\]")):
        validate_scene(bad)


def test_gap_ttc_and_in_path_hand_derived():
    # Stopped car whose rear is 5.0 m ahead of the bumper, ego at 10 m/s: TTC = 5 / 10 = 0.5 s = 5 ds.
    f = encode(scene(10.0, [obj("vehicle", 5.0)]))
    assert "object(1,vehicle,5,0,0,front,stopped,5)." in f.text
    assert "in_path(1)." in f.text and "lead(1)." in f.text
    # stopping distance 10 * 1.0 + 100 / 6 = 26.67 m -> 26; headway 5 / 10 = 0.5 s = 5 ds
    assert "stop_distance(26)." in f.text and "headway(5)." in f.text
    assert "current_speed(normal)." in f.text  # 10 m/s is below the normal/fast midpoint (8.3 + 13.9) / 2 = 11.1


def test_current_speed_classes():
    # midpoints: 0.75, 2.75, 6.15, 11.1 m/s
    for v, name in ((0.0, "zero"), (0.7, "zero"), (1.0, "creep"), (3.0, "slow"), (6.9, "normal"), (11.2, "fast")):
        assert F.speed_class(v, CFG) == name
    assert (
        F.limit_class(13.9, CFG) == "fast"
        and F.limit_class(8.33, CFG) == "normal"
        and F.limit_class(5.0, CFG) == "slow"
    )


def test_lateral_gap_relative_position_and_entering():
    # Pedestrian 10 m ahead, 4 m left, walking right at 1.5 m/s; ego at 6 m/s.
    f = encode(scene(6.0, [obj("pedestrian", 10.0, 4.0, vy=-1.5)]))
    # gap_y = 4 - 0.35 - 0.925 = 2.725, distance = hypot(10, 2.725) = 10.36 -> 10; heading -90 deg
    assert "object(1,pedestrian,10,2,-90,front_left,moving,16)." in f.text  # speed 1.5 rounds to 2
    # t_enter = (3.65 - 1.225) / 1.5 = 1.617 s <= 3 s; gap 10 <= max(12, 18): entering. TTC = max(1.617, 10/6) = 1.667 s
    assert "entering_path(1)." in f.text and "in_path(1)." not in f.text
    assert "within_stop(1)." in f.text  # 10 <= 6 + 36/6 + 3 = 15


def test_an_oncoming_car_drifting_into_the_lane_is_entering_at_the_closing_speed():
    # Ego at 12 m/s; an oncoming car (4.5 x 1.9 m) 38 m ahead at 12 m/s, its centre 2.84 m left, drifting right
    # at 1.7 m/s. Corridor half width hw = 0.925 + 0.3 = 1.225; the car spans y in [1.89, 3.79]:
    # t_enter = (1.89 - 1.225) / 1.7 = 0.391 s, t_exit = (3.79 + 1.225) / 1.7 = 2.950 s.
    car = obj("vehicle", 38.0, 2.84, vx=-12.0, vy=-1.7, length=4.5, width=1.9, yaw=math.pi)
    s = validate_scene(scene(12.0, [car]))
    t_exit = (2.84 + 0.95 + 1.225) / 1.7
    # by the ego's speed alone it would arrive at 38 / 12 = 3.17 s, after the drift had crossed the corridor:
    # they meet at both speeds, 38 / 24 = 1.58 s (the rear passes at (38 + 4.5 + 4.084) / 24 = 1.94 s)
    assert 38.0 / 12.0 > t_exit >= 38.0 / 24.0
    g = F.geometry(s, CFG)
    assert g["entering"][0] and g["t_enter"][0] == pytest.approx((1.89 - 1.225) / 1.7)
    slot = F.slot_values(g, [0], ["vehicle"], F._params(CFG))[0]
    # TTC = max(t_enter, min(38 / 24, 38 / 12)) = 1.583 s: under ttc_safety (3 s), so A1b evades to the right
    assert slot.ttc == pytest.approx(38.0 / 24.0) and slot.evadable_right
    d = Reasoner(CFG, None).decide(s, validated=True)
    assert (d.action, d.speed, d.tier) == ("nudge_right", "current", "emergency"), d.trace["fired_axioms"]
    # the same car drifting at the ego's speed in the ego's direction has crossed before the ego gets there
    away = obj("vehicle", 38.0, 2.84, vx=12.0, vy=-1.7, length=4.5, width=1.9)
    assert not F.geometry(validate_scene(scene(12.0, [away])), CFG)["entering"][0]


def test_objects_far_or_behind_are_dropped_and_slots_ranked():
    objs = [
        obj("vehicle", 70.0, id="far"),
        obj("vehicle", 20.0, 6.0, id="side"),
        obj("pedestrian", 8.0, id="ped"),
        {"id": "behind", "category": "vehicle", "x": -30.0, "y": 0.0},
    ]
    f = encode(scene(5.0, objs))
    assert f.slots == ["ped", "side"]  # in path first, then by distance; 70 m ahead and 30 m behind are out of range


def test_keeps_at_most_max_objects_in_path_first():
    objs = [obj("vehicle", 3.0 + i, 8.0) for i in range(12)] + [obj("barrier", 30.0, id="block")]
    f = encode(scene(5.0, objs))
    assert len(f.slots) == CFG.max_objects and f.slots[0] == "block"


def test_passable_sides_of_a_cone():
    f = encode(scene(5.0, [obj("traffic_cone", 12.0, -0.9)]))
    # cone spans y in [-1.1, -0.7]: left pass needs -0.7 + 1.225 = 0.525 m <= 1 m; right needs 2.325 m
    assert "passable(1,left)." in f.text and "passable(1,right)." not in f.text


def test_every_emitted_atom_is_declared():
    from nsjax.reasoning.engine import Engine

    eng = Engine(CFG)
    f = encode(scene(45.0, [obj("vehicle", 0.0, vx=-20.0), obj("cyclist", 59.0, 11.0, vx=35.0)], speed_limit=50.0))
    for atom in f.atoms:
        eng.literal(atom)  # raises EngineError when outside the declared domains
    assert ("ego_speed", F.MAX_SPEED) in f.atoms and ("speed_limit", F.MAX_SPEED) in f.atoms


def test_crossing_traffic_that_clears_the_corridor_before_the_ego_arrives_is_not_in_its_path():
    # A 9 m truck crossing from the right at 9 m/s, 17 m ahead (gap), its front 0.7 m right of the ego's centre
    # line: it spans y in [-9.7, -0.7] and overlaps the corridor (hw = 1.225). Its rear leaves the corridor
    # after (1.225 + 9.7) / 9 = 1.214 s; the ego at 9 m/s gets there after 17 / 9 = 1.889 s >= 1.214 + 0.5 s
    # (obj places the rear edge by the length; turned across, the truck's extent along x is its half width)
    truck = obj("vehicle", 17.0 - 4.5 + 1.25, -5.2, vy=9.0, length=9.0, width=2.5, yaw=math.pi / 2)
    f = encode(scene(9.0, [truck]))
    assert "in_path(1)." not in f.text and "lead(1)." not in f.text
    assert Reasoner(CFG, None).decide(validate_scene(scene(9.0, [truck])), validated=True).speed == "current"
    # at 12 m/s the ego gets there after 1.417 s < 1.714 s: it is still in the path, and the TTC of 17 / 12 s
    # is an emergency (under ttc_emergency 1.5 s)
    g = F.geometry(validate_scene(scene(12.0, [truck])), CFG)
    assert g["in_path"][0]
    assert F.slot_values(g, [0], ["vehicle"], F._params(CFG))[0].ttc == pytest.approx(17.0 / 12.0)
    # a car changing lane into the corridor (across at 1 m/s, along at 8 m/s) is not crossing it: in the path
    merging = obj("vehicle", 17.0, -1.5, vx=8.0, vy=1.0)
    assert F.geometry(validate_scene(scene(9.0, [merging])), CFG)["in_path"][0]


def test_a_vehicle_standing_into_the_ego_lane_hides_the_kerb_and_caps_the_speed_at_slow():
    # A van (5.2 x 2.0 m) parked half on the lane, its centre 2.5 m right: its near edge is 2.5 - 1.0 - 1.225
    # = 0.275 m from the corridor (<= occlusion_gap 0.5 m: into a 3.5 m lane). Ego at 9 m/s: stopping distance
    # 9 * 1.0 + 81 / 6 = 22.5 m, plus stop_margin 3 m: a van 20 m ahead occludes, one 30 m ahead not yet
    van = lambda gap, y=-2.5, vx=0.0: obj("vehicle", gap, y, vx=vx, length=5.2, width=2.0)  # noqa: E731
    assert F.stopping_distance(9.0, CFG) == pytest.approx(22.5)
    assert "occluding(1)." in encode(scene(9.0, [van(20.0)])).text
    d = Reasoner(CFG, None).decide(validate_scene(scene(9.0, [van(20.0)])), validated=True)
    assert (d.action, d.speed) == ("keep_lane", "slow") and "occluded_kerb" in d.trace["fired_axioms"]
    # farther than that, parked at the kerb (3.3 m right: near edge 1.075 m off the corridor), moving, or
    # already passed (its front end behind the ego's front): no occluder, cruise keeps the speed
    for far in (van(30.0), van(20.0, y=-3.3), van(20.0, vx=5.0), obj("vehicle", -6.0, -2.5, length=5.2, width=2.0)):
        assert "occluding" not in " ".join(encode(scene(9.0, [far])).text)
    assert Reasoner(CFG, None).decide(validate_scene(scene(9.0, [van(30.0)])), validated=True).speed == "current"
