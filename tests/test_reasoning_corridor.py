"""The path corridor, closing speed, standing still and the composition of speed and route."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nsjax import vocab
from nsjax.reasoning import Reasoner
from nsjax.reasoning import config as rconfig
from nsjax.reasoning import facts as F
from nsjax.reasoning.scene import SceneError, lane_path, validate_scene
from reasoning_helpers import obj, scene

CFG = rconfig.get_section()


@pytest.fixture(scope="module")
def axioms_only():
    return Reasoner(CFG, extractor=None)


def arc_points(radius, turn, side=1.0, step=2.0):
    """Centre line of a circle of `radius` m from the origin, heading +x, turning `turn` rad to the left (side +1)."""
    phi = np.arange(0.0, radius * turn + 1e-9, step) / radius
    return np.stack([radius * np.sin(phi), side * radius * (1 - np.cos(phi))], axis=1)


def on_circle(radius, phi, offset=0.0):
    """A point `offset` m to the left of the left-turning circle at angle phi (its centre is (0, radius))."""
    r = radius - offset
    return r * math.sin(phi), radius - r * math.cos(phi)


def test_curved_lane_path_coordinates_hand_derived():
    # R = 20 m, an object at angle 0.5 rad, 1.5 m to the right of the centre line (radius 21.5 m):
    # s = R * phi = 10 m, d = -1.5 m. The 2 m chords of the polyline sit inside the circle by the sagitta
    # R (1 - cos(0.05)) = 0.025 m and are shorter than the arc by 0.04 %: tolerance 0.05 m.
    line = arc_points(20.0, 1.2)
    prepared = F.prepare_line(line, 25.0)
    x, y = on_circle(20.0, 0.5, -1.5)
    s, d, theta = F.to_path_frame(prepared, np.array([[x, y], [-6.0, 0.4]]))
    assert s[0] == pytest.approx(10.0, abs=0.05) and d[0] == pytest.approx(-1.5, abs=0.05)
    assert theta[0] == pytest.approx(0.5, abs=0.06)  # the tangent of the 2 m chord around s = 10 m
    # behind the ego the corridor runs straight back: s = x, d = y
    assert (s[1], d[1]) == pytest.approx((-6.0, 0.4))


def test_corridor_follows_the_scene_path_and_the_trace_names_it(axioms_only):
    # A stopped car on the curve 12 m along: ego axes put it 3.5 m to the left, outside a straight corridor,
    # but it stands in the lane the ego will drive.
    x, y = on_circle(20.0, 12.0 / 20.0)
    car = {"id": "c", "category": "vehicle", "x": x, "y": y, "length": 4.6, "width": 1.9, "yaw": 12.0 / 20.0}
    straight = {"ego": {"speed": 5.0, "command": "left"}, "objects": [car]}
    curved = dict(straight, path={"points": arc_points(20.0, 1.5).tolist(), "source": "map"})
    f_curved = F.encode(validate_scene(curved), CFG)
    assert "in_path(1)." in f_curved.text and f_curved.corridor.source == "map"
    # gap along the path: s = 12 - 2.3 (half length) - 2.542 (ego front) = 7.16 m
    assert "object(1,vehicle,7,0,30,front,stopped,14)." in f_curved.text  # TTC 7.16 / 5 = 1.43 s
    d = axioms_only.decide(curved)
    assert (d.action, d.speed) == ("emergency_stop", "zero")
    assert d.trace["corridor"]["source"] == "map" and d.trace["corridor"]["slots"]["1"]["s"] == pytest.approx(
        12.0, abs=0.05
    )
    # the same car on a path that bends the other way is off the corridor
    away = dict(straight, path={"points": arc_points(20.0, 1.5, side=-1.0).tolist()})
    assert "in_path(1)." not in F.encode(validate_scene(away), CFG).text


@pytest.mark.parametrize(
    "path, field",
    [
        ({"points": [[0, 0]]}, "path.points"),
        ({"points": [[0, 0], [1, "a"]]}, r"path.points\[1\]\[1\]"),
        ({"points": [[0, 0], [1, 0, 2]]}, r"path.points\[1\]"),
        ({"points": [[0, 0], [0, 0]]}, r"path.points\[1\] repeats"),
        ({"points": [[0, 0], [1, 0]], "kind": "lane"}, "path: unknown field 'kind'"),
        ({"points": [[0, 0], [1, 0]], "source": "arc"}, "path.source"),
        ([[0, 0], [1, 0]], "path must be an object"),
    ],
)
def test_malformed_path_names_the_field(path, field):
    with pytest.raises(SceneError, match=field):
        validate_scene({"ego": {"speed": 1.0, "command": "left"}, "path": path})


def test_scene_without_path_stays_valid_and_round_trips():
    s = validate_scene({"ego": {"speed": 1.0, "command": "left"}, "objects": []})
    assert "path" not in s
    p = validate_scene({"ego": {"speed": 1.0, "command": "left"}, "path": {"points": [[0, 0], [2, 0.1]]}})
    assert p["path"] == {"points": [[0.0, 0.0], [2.0, 0.1]], "source": "scene"}
    assert validate_scene(p) == p


def test_arc_for_a_command_without_a_map():
    # 12 m/s: R = 144 / 3.0 = 48 m; 24 m along the arc the centre line is at (48 sin 0.5, -48 (1 - cos 0.5))
    line, _ = F.command_arc("right", 12.0, CFG)
    k = 12  # 2 m steps
    assert line[k] == pytest.approx([48 * math.sin(0.5), -48 * (1 - math.cos(0.5))])
    # standing: the tightest corner, 7 m; after 90 deg it runs straight
    line, _ = F.command_arc("left", 0.0, CFG)
    assert line[-1][0] == pytest.approx(7.0) and line[-1][1] > 40.0


def test_lead_at_the_ego_speed_is_not_a_hazard_a_braking_one_is(axioms_only):
    # 8 m ahead at the ego's 10 m/s: no TTC, no headway (not closing), not within the stopping distance
    same = F.encode(validate_scene(scene(10.0, [obj("vehicle", 8.0, vx=10.0)])), CFG)
    assert "object(1,vehicle,8,10,0,front,moving,none)." in same.text and "lead(1)." in same.text
    assert not any(t.startswith(("headway(", "within_stop(")) for t in same.text)
    d = axioms_only.decide(scene(10.0, [obj("vehicle", 8.0, vx=10.0)]))
    assert (d.action, d.speed) == ("keep_lane", "current")
    # pulling away at 13 m/s 25 m ahead: follow it one class up (10 m/s is `normal`: `fast`; at 13.9 m/s the
    # headway would be 25 / 13.9 = 1.8 s >= 1.5 s)
    d = axioms_only.decide(scene(10.0, [obj("vehicle", 25.0, vx=13.0)]))
    assert (d.action, d.speed) == ("keep_lane", "fast") and "follow_lead" in d.trace["fired_axioms"]
    # ... but 8 m ahead `fast` would tailgate it (headway 8 / 13.9 = 0.58 s < 1.5 s): capped at normal
    d = axioms_only.decide(scene(10.0, [obj("vehicle", 8.0, vx=13.0)]))
    assert (d.action, d.speed) == ("keep_lane", "normal") and d.trace["lowered_by"] == ["speed_hazard"]
    # braking to 4 m/s 15 m ahead: closing 6 m/s, TTC 2.5 s < 3 s: slow down
    d = axioms_only.decide(scene(10.0, [obj("vehicle", 15.0, vx=4.0)]))
    assert (d.action, d.speed, d.tier) == ("keep_lane", "slow", "safety") and "ttc_warning" in d.trace["fired_axioms"]
    # stopped 10 m ahead: TTC 1.0 s: emergency
    d = axioms_only.decide(scene(10.0, [obj("vehicle", 10.0)]))
    assert (d.action, d.speed) == ("emergency_stop", "zero")


def test_relative_stopping_distance_hand_derived():
    # ego 10 m/s, lead 6 m/s: (10 - 6) * 1 + (100 - 36) / 6 + 3 = 17.67 m: a lead 17 m ahead is within, 18 m is not
    near = F.encode(validate_scene(scene(10.0, [obj("vehicle", 17.0, vx=6.0)])), CFG).text
    far = F.encode(validate_scene(scene(10.0, [obj("vehicle", 18.0, vx=6.0)])), CFG).text
    assert "within_stop(1)." in near and "within_stop(1)." not in far


def test_turn_with_a_safety_slow_down_keeps_the_turn(axioms_only):
    # Left command at 8 m/s, no map: the arc has R = 64 / 3.0 = 21.3 m, on the 0.5 m grid 21.5 m. A car on it
    # 15 m along at 3 m/s: gap 15 - 2.3 - 2.542 = 10.16 m, closing 5 m/s, TTC 2.03 s < 3 s: slow down, keep turning.
    x, y = on_circle(21.5, 15.0 / 21.5)
    yaw = 15.0 / 21.5
    car = {"category": "vehicle", "x": x, "y": y, "vx": 3 * math.cos(yaw), "vy": 3 * math.sin(yaw), "yaw": yaw}
    d = axioms_only.decide({"ego": {"speed": 8.0, "command": "left"}, "objects": [car]})
    assert (d.action, d.speed, d.tier) == ("turn_left", "slow", "safety"), d.trace["fired_axioms"]
    assert d.trace["corridor"]["source"] == "arc"
    # a true stop still replaces the route: the same car standing 6 m along the arc
    x, y = on_circle(21.5, 9.0 / 21.5)
    stop = {"category": "vehicle", "x": x, "y": y, "yaw": 9.0 / 21.5}
    d = axioms_only.decide({"ego": {"speed": 8.0, "command": "left"}, "objects": [stop]})
    assert d.action == "emergency_stop"


def test_standing_ego_stays_standing_behind_a_queue_or_a_pedestrian(axioms_only):
    # standing, a stopped car 8 m ahead (past the 5 m queue gap, inside the 12 m hold distance): hold
    d = axioms_only.decide(scene(0.0, [obj("vehicle", 8.0)]))
    assert (d.action, d.speed) == ("yield", "zero") and "standstill_hold" in d.trace["fired_axioms"]
    # the same with the template rules: no rule drives it off
    d = Reasoner(CFG).decide(scene(0.0, [obj("vehicle", 8.0)]))
    assert (d.action, d.speed) == ("yield", "zero")
    # a pedestrian in the path 9 m ahead of a standing ego: hold
    d = axioms_only.decide(scene(0.0, [obj("pedestrian", 9.0)]))
    assert (d.action, d.speed) == ("yield", "zero")
    # the queue moves off (the car at 3 m/s): the hold ends
    d = axioms_only.decide(scene(0.0, [obj("vehicle", 8.0, vx=3.0)]))
    assert "standstill_hold" not in d.trace["fired_axioms"] and d.speed != "zero"


def test_sharp_map_curve_slows_the_turn_a_gentle_one_does_not(axioms_only):
    tight = {"ego": {"speed": 8.0, "command": "left"}, "path": {"points": arc_points(10.0, math.pi / 2).tolist()}}
    gentle = {"ego": {"speed": 8.0, "command": "left"}, "path": {"points": arc_points(60.0, 0.6).tolist()}}
    # 8 m/s on R = 10 m: 6.4 m/s^2 > 3.0; on R = 60 m: 1.07 m/s^2
    assert (axioms_only.decide(tight).action, axioms_only.decide(tight).speed) == ("turn_left", "slow")
    assert (axioms_only.decide(gentle).action, axioms_only.decide(gentle).speed) == ("turn_left", "current")


def _lanes(polylines, v=20):
    """Map arrays (P, V, 2) / kind / valid from lists of points (each resampled to v vertices)."""
    pts = np.zeros((len(polylines), v, 2), np.float32)
    for i, p in enumerate(polylines):
        p = np.asarray(p, float)
        t = np.linspace(0, 1, v)
        cum = np.r_[0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
        pts[i, :, 0], pts[i, :, 1] = np.interp(t * cum[-1], cum, p[:, 0]), np.interp(t * cum[-1], cum, p[:, 1])
    return pts, np.full(len(polylines), vocab.MAP_KINDS.index("lane_centerline")), np.ones((len(polylines), v), bool)


def test_lane_path_picks_the_branch_of_the_command():
    # the ego lane (0.4 m to the right of the ego) forks at x = 10 m: straight on, or a right turn (R = 8 m)
    ego_lane = [[-10, -0.4], [10, -0.4]]
    on = [[10, -0.4], [40, -0.4]]
    phi = np.linspace(0, math.pi / 2, 12)
    right = np.stack([10 + 8 * np.sin(phi), -0.4 - 8 * (1 - np.cos(phi))], axis=1).tolist() + [[18, -30]]
    pts, kind, valid = _lanes([ego_lane, on, right])
    straight = lane_path(pts, valid, kind, "straight")
    turn = lane_path(pts, valid, kind, "right")
    assert straight[0].tolist() == [0.0, 0.0] and turn[0].tolist() == [0.0, 0.0]  # from the ego origin ...
    # ... along the lane, 0.4 m left of its centre line as the ego drives now (it holds its place in the lane)
    assert straight[-1][1] == pytest.approx(0.0, abs=1e-3) and straight[-1][0] > 35
    # the turn: the arc of R = 8 m shifted 0.4 m to its left (outside): R = 8.4 m about (10, -8.4), ending at x = 18.4
    assert turn[-1][1] < -20 and turn[-1][0] == pytest.approx(18.4, abs=0.5)
    # no lane near the ego (e.g. a lane 5 m to the side): no path, the engine falls back to the arc
    pts, kind, valid = _lanes([[[-10, 5.0], [30, 5.0]]])
    assert lane_path(pts, valid, kind, "straight") is None


def test_an_ego_past_a_fork_and_off_centre_towards_its_turn_lane_still_drives_straight_on():
    # the fork lies 5 m behind the ego; the ego is 1 m left of the straight lane's centre line (y = -1), and the
    # left-turn connector (R = 10 m about (-5, 9)) passes 0.2 m from it: the nearest piece alone is the turn,
    # the straight lane (1 m away, within 0.5 m of the nearest) would be left out; as a branch of the same fork
    # it is kept, and `straight` takes it
    phi = np.linspace(0, math.pi / 2, 16)
    left = np.stack([-5 + 10 * np.sin(phi), -1 + 10 * (1 - np.cos(phi))], axis=1).tolist() + [[5, 30]]
    pts, kind, valid = _lanes([[[-25, -1.0], [-5, -1.0]], [[-5, -1.0], [40, -1.0]], left])
    straight = lane_path(pts, valid, kind, "straight")
    assert straight[-1][1] == pytest.approx(0.0, abs=1e-3) and straight[-1][0] > 35  # straight on, 1 m left of it
    assert lane_path(pts, valid, kind, "left")[-1][1] > 20  # the command still picks the turn


def bend_points(straight, radius, angle):
    """A path `straight` m ahead, then a left arc of `radius` through `angle` rad (points every ~2 m)."""
    pts = [[x, 0.0] for x in np.arange(0.0, straight + 1e-9, 2.0)]
    for phi in np.arange(2.0 / radius, angle + 1e-9, 2.0 / radius):
        pts.append([straight + radius * math.sin(phi), radius * (1 - math.cos(phi))])
    return pts


def test_a_lane_that_turns_under_a_straight_command_is_driven_as_the_turn(axioms_only):
    # 8 m/s: 24 m in 3 s; the lane runs 10 m straight, then bends left on R = 40 m: the segment the ego reaches
    # at 24 m heads about 14 / 40 rad = 20 deg left (>= 15): path_bends(left); at 2 m/s (6 m) it is straight
    s = {"ego": {"speed": 8.0, "command": "straight"}, "path": {"points": bend_points(10.0, 40.0, 0.8)}}
    assert "path_bends(left)." in F.encode(validate_scene(s), CFG).text
    d = axioms_only.decide(s)
    assert (d.action, d.speed) == ("turn_left", "current")  # at the speed a free road is driven
    slow = {"ego": {"speed": 2.0, "command": "straight"}, "path": s["path"]}
    assert "path_bends(left)." not in F.encode(validate_scene(slow), CFG).text
    assert axioms_only.decide(slow).action == "keep_lane"
    # a gentle bend (R = 120 m: 14 / 120 rad = 6.7 deg) is not a turn; a command's arc never states a bend
    gentle = {"ego": {"speed": 8.0, "command": "straight"}, "path": {"points": bend_points(10.0, 120.0, 0.5)}}
    assert not any(t.startswith("path_bends") for t in F.encode(validate_scene(gentle), CFG).text)
    arc = F.encode(validate_scene({"ego": {"speed": 8.0, "command": "left"}}), CFG).text
    assert not any(t.startswith("path_bends") for t in arc)
    # a pedestrian crossing the bending lane 6 m ahead still stops the ego
    ped = dict(s, objects=[obj("pedestrian", 6.0)])
    assert axioms_only.decide(ped).speed == "zero"


def _only_slot(scene: dict) -> F.Slot:
    """The facts encoder's values of a one-object scene's object (kept in slot 1)."""
    g = F.geometry(validate_scene(scene), CFG)
    return F.slot_values(g, np.arange(1), [scene["objects"][0]["category"]], F._params(CFG))[0]


def test_oncoming_car_beside_a_turning_corridor_is_not_entering_a_crossing_pedestrian_is(axioms_only, monkeypatch):
    # Right command at 8 m/s, no map: the arc of R = 21.5 m. An oncoming car 3 m left of the ego's straight start,
    # 16 m ahead at 9 m/s: it drives past the ego's left side. Its velocity rotated into the path frame where it
    # is (s = 12 m, the arc heading -32 deg there) points into the corridor, so that linearisation alone calls it
    # entering with TTC 0.87 s (an emergency stop, as in held-out scene-0103 frame 3) ...
    car = {"category": "vehicle", "x": 16.0, "y": 3.0, "vx": -9.0, "vy": 0.0, "yaw": math.pi}
    ped = {"category": "pedestrian", "x": 12.0, "y": -8.0, "vx": 0.0, "vy": 1.5}  # walks across the arc
    s = {"ego": {"speed": 8.0, "command": "right"}, "objects": [car]}
    g = F.geometry(validate_scene(s), CFG)
    assert not g["entering"][0]
    d = axioms_only.decide(s)
    assert (d.action, d.speed) == ("turn_right", "current"), d.trace["fired_axioms"]
    # ... the pedestrian's straight walk does cross the curved corridor: entering, and the ego yields to it
    slot = _only_slot({"ego": {"speed": 8.0, "command": "right"}, "objects": [ped]})
    assert slot.entering and slot.ttc < 3.0
    # the check is what separates them: without it the car is entering too
    monkeypatch.setattr(F, "_enters_curved", lambda raw, prepared, candidate, *rest: candidate)
    slot = _only_slot(s)
    assert slot.entering and slot.ttc < CFG.ttc_emergency
