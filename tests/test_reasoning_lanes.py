"""The lanes beside the ego in a store sample's scene (nsjax.reasoning.scene.scene_from_sample): which exist, which
are free to change into."""

from __future__ import annotations

import numpy as np

from nsjax import vocab
from nsjax.reasoning import scene_from_sample

LANE = vocab.MAP_KINDS.index("lane_centerline")


def _record(lanes, cars=(), speed=10.0):
    """A sample record on a straight road: `lanes` (y m, +1 / -1: driven along +x / -x), each a centre line from
    x = -20 to 40 m in 2 m steps; `cars` (x, y, vx) 4.5 x 1.9 m; the ego at `speed` along +x."""
    xs = np.linspace(-20.0, 40.0, 31)
    points = np.stack([np.stack([xs if d > 0 else xs[::-1], np.full_like(xs, y)], -1) for y, d in lanes])
    n = max(len(cars), 1)
    centre, vel, valid = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n, bool)
    for i, (x, y, vx) in enumerate(cars):
        centre[i], vel[i], valid[i] = (x, y), (vx, 0.0), True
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
