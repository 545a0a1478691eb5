"""The lanes beside the ego in a store sample's scene (nsjax.reasoning.scene.scene_from_sample): which exist, which
are free to change into."""

from __future__ import annotations

import numpy as np

from nsjax import vocab
from nsjax.reasoning import scene_from_sample

LANE = vocab.MAP_KINDS.index("lane_centerline")


def _record(lanes, cars=(), speed=10.0, yaw=0.0):
    """A sample record on a straight road: `lanes` (y m, +1 / -1: driven along +x / -x), each a centre line from
    x = -20 to 40 m in 2 m steps; `cars` (x, y, vx) 4.5 x 1.9 m, in the road's axes; the ego at `speed` at the
    origin, heading `yaw` rad to the right of the road (the road and the cars seen turned by `yaw` to the left)."""
    c, s = np.cos(yaw), np.sin(yaw)
    turn = np.array([[c, s], [-s, c]])  # row vectors: (x, y) @ turn rotates by +yaw
    xs = np.linspace(-20.0, 40.0, 31)
    points = np.stack([np.stack([xs if d > 0 else xs[::-1], np.full_like(xs, y)], -1) for y, d in lanes]) @ turn
    n = max(len(cars), 1)
    centre, vel, valid = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n, bool)
    for i, (x, y, vx) in enumerate(cars):
        centre[i], vel[i], valid[i] = np.array([x, y]) @ turn, np.array([vx, 0.0]) @ turn, True
    t = -0.5 * np.arange(4, 0, -1)
    return {
        "agents.valid": valid,
        "agents.boxes.center": centre,
        "agents.boxes.size": np.tile([4.5, 1.9, 1.6], (n, 1)),
        "agents.boxes.yaw": np.zeros(n),
        "agents.velocity": vel,
        "agents.category": np.zeros(n, np.int32),
        "ego_history.xy": np.stack([speed * t, np.zeros_like(t)], -1),
        "ego_history.valid": np.ones(4, bool),
        "ego_history.time": t,
        "ego_state.speed": np.float32(speed),
        "ego_state.valid": np.bool_(True),
        "map.points": points.astype(np.float32),
        "map.valid": np.ones(points.shape[:2], bool),
        "map.kind": np.full(len(lanes), LANE, np.int32),
        "command": np.int32(vocab.COMMANDS.index("straight")),
    }


def _free(record) -> tuple:
    m = scene_from_sample(record)["map"]
    return m["left_lane_free"], m["right_lane_free"]


def test_only_a_lane_of_the_ego_direction_is_one_to_change_into():
    # ego lane at y = 0; the oncoming lane 3.5 m left, a lane of the ego's direction 3.5 m right
    assert _free(_record([(0.0, 1), (3.5, -1), (-3.5, 1)])) == (False, True)
    assert _free(_record([(0.0, 1), (3.5, 1), (-3.5, -1)])) == (True, False)
    # halfway through a change (the lane moved to 1.9 m right, over half a lane of 3.5 m): still beside
    assert _free(_record([(1.6, 1), (-1.9, 1)])) == (False, True)
    # 6 m away: no lane beside
    assert _free(_record([(0.0, 1), (-6.0, 1)])) == (False, False)


def test_a_car_pulling_away_ahead_in_the_next_lane_leaves_it_free():
    lanes = [(0.0, 1), (-3.5, 1)]
    # 20 m ahead at 12 m/s against the ego's 10: the gap only grows, the lane is free
    assert _free(_record(lanes, [(20.0, -3.5, 12.0)]))[1]
    # ... not at 8 m/s (the ego closes on it), nor 5 m ahead at 12 m/s (beside the ego), nor 5 m behind
    assert not _free(_record(lanes, [(20.0, -3.5, 8.0)]))[1]
    assert not _free(_record(lanes, [(5.0, -3.5, 12.0)]))[1]
    assert not _free(_record(lanes, [(-5.0, -3.5, 12.0)]))[1]


def test_the_next_lane_is_judged_in_the_frame_of_the_ego_lane_not_of_the_ego():
    # heading 20 deg right of the road (halfway into a change to the right), the ego sees a car stalled in its own
    # lane 12 m ahead at y = 12 sin 20 = 4.1 m (in the ego frame's left band 1.8-5.4 m) and a car in the left lane
    # 12 m ahead at y = 12 sin 20 + 3.5 cos 20 = 7.4 m (outside it): in the lane's frame, 0 and 3.5 m
    lanes, yaw = [(0.0, 1), (3.5, 1)], np.radians(20.0)
    assert _free(_record(lanes, [(12.0, 0.0, 0.0)], yaw=yaw)) == (True, False)
    assert _free(_record(lanes, [(12.0, 3.5, 0.0)], yaw=yaw)) == (False, False)
    # 1 m right of its lane's centre, a car parked at the kerb 2.2 m beyond the right lane's centre (5.7 m from
    # the ego lane's, 4.7 m from the ego) does not take the right lane; one in it does
    lanes = [(1.0, 1), (-2.5, 1)]
    assert _free(_record(lanes, [(15.0, -4.7, 0.0)])) == (False, True)
    assert _free(_record(lanes, [(15.0, -2.5, 0.0)])) == (False, False)


def test_a_car_closing_in_from_behind_in_the_next_lane_takes_it():
    lanes = [(0.0, 1), (-3.5, 1)]
    # 15 m behind (beyond the 10 m behind that must be empty) at the ego's 10 m/s: free; at 16 m/s it closes the
    # 15 m in 2.5 s, within LANE_GAP_TIME = 3 s (it would reach 10 + 3 * 6 = 28 m): taken; 30 m behind, free
    assert _free(_record(lanes, [(-15.0, -3.5, 10.0)]))[1]
    assert not _free(_record(lanes, [(-15.0, -3.5, 16.0)]))[1]
    assert _free(_record(lanes, [(-30.0, -3.5, 16.0)]))[1]
