"""Hand-built frames (Sample, Plan) shared by the viz and explanation tests, and checks of the builders."""

from __future__ import annotations

import numpy as np

from nsjax import types, vocab

T, H, M = 6, 4, 18  # future steps, history steps, modes (6 per command)
DT = 0.5  # s
WHEELBASE = 2.9  # m
V0 = 5.0  # m/s, measured initial speed of the hand plan
B_V = -1.25  # m/s, velocity bias of the hand plan
CHOSEN = 14  # a "straight" mode (command 2 owns modes 12..17)
ACCEL = np.array([1.0, 1.0, 0.0, 0.0, -1.0, -1.0])  # m/s^2, chosen mode's control a
STEER = np.array([0.0, 0.05, 0.1, 0.1, 0.05, 0.0])  # rad, chosen mode's control delta
ARC_RADIUS = 20.0  # m, the GT future runs on this circle (turning left)
ARC_STEP = 4.0  # m of arc per step


def gt_arc() -> tuple[np.ndarray, np.ndarray]:
    """GT positions (T, 2) and yaw (T,) on a left circle through the origin, heading +x at t = 0."""
    theta = ARC_STEP * np.arange(1, T + 1) / ARC_RADIUS
    xy = np.stack([ARC_RADIUS * np.sin(theta), ARC_RADIUS * (1 - np.cos(theta))], -1)
    return xy, theta


def make_sample(*, ego_valid: bool = True) -> types.Sample:
    """One frame: a pedestrian in the path 9 m ahead, a car ahead-left, a cone on the right, 3 polylines."""
    xy, yaw = gt_arc()
    hist_x = -V0 * DT * np.arange(H, 0, -1)  # oldest first, last at -dt
    centers = np.array([[9.0, 0.2], [20.0, 3.5], [6.0, -4.0], [0.0, 0.0]])
    sizes = np.array([[0.7, 0.7], [4.6, 1.9], [0.4, 0.4], [1.0, 1.0]])
    agent_valid = np.array([True, True, True, False])
    fut_centers = (
        np.tile(centers[None], (T, 1, 1)) + np.array([0.0, -0.6])[None, None] * np.arange(1, T + 1)[:, None, None]
    )
    lanes = np.stack(
        [
            np.stack([np.linspace(-10, 40, 5), np.zeros(5)], -1),  # centreline
            np.stack([np.linspace(-10, 40, 5), np.full(5, 1.75)], -1),  # divider
            np.stack([np.linspace(-10, 40, 5), np.full(5, -5.25)], -1),  # boundary
        ]
    )
    pvalid = np.ones((3, 5), bool)
    pvalid[2, 4] = False
    return types.Sample(
        index=np.int32(7),
        scene_index=np.int32(2),
        frame_index=np.int32(11),
        timestamp=np.float64(1532402927.5),
        ego_pose=np.array([100.0, 200.0, 0.3]),
        ego_history=types.Trajectory(
            xy=np.stack([hist_x, np.zeros(H)], -1),
            yaw=np.zeros(H),
            valid=np.ones(H, bool),
            time=-0.5 * np.arange(H, 0, -1),
        ),
        ego_state=types.EgoState(
            speed=np.float32(V0), acceleration=np.float32(0.0), yaw_rate=np.float32(0.0), valid=np.bool_(ego_valid)
        ),
        future=types.Trajectory(
            xy=xy, yaw=yaw, valid=np.array([True] * 5 + [False]), time=0.5 * np.arange(1, len(xy) + 1)
        ),
        command=np.int32(vocab.code("command", "straight")),
        agents=types.Agents(
            boxes=types.Boxes(center=centers, size=sizes, yaw=np.array([-1.57, 0.0, 0.0, 0.0]), valid=agent_valid),
            velocity=np.array([[0.0, -1.2], [5.0, 0.0], [0.0, 0.0], [0.0, 0.0]]),
            category=np.array(
                [vocab.code("category", c) for c in ("pedestrian", "vehicle", "traffic_cone", "other")], np.int32
            ),
            valid=agent_valid,
        ),
        future_boxes=types.Boxes(
            center=fut_centers,
            size=np.tile(sizes[None], (T, 1, 1)),
            yaw=np.zeros((T, 4)),
            valid=np.tile(agent_valid[None], (T, 1)),
        ),
        map=types.Polylines(points=lanes, kind=np.arange(3, dtype=np.int32), valid=pvalid),
    )


def make_plan() -> types.Plan:
    """A Plan whose chosen mode has the hand controls; baseline = straight 4 m per step; residual known."""
    rng = np.random.default_rng(0)
    base = np.stack([4.0 * np.arange(1, T + 1), np.zeros(T)], -1)
    spread = np.linspace(-6.0, 6.0, M)  # lateral end offsets of the modes
    baseline = base[None] + np.stack([np.zeros((M, T)), spread[:, None] * np.linspace(0.1, 1, T)[None]], -1)
    residual = 0.05 * rng.normal(size=(M, T, 2))
    residual[CHOSEN] = np.stack([np.zeros(T), 0.1 * np.arange(1, T + 1)], -1)  # |r_k| = 0.1 (k+1) m
    baseline[CHOSEN] = base
    modes = baseline + residual
    acc = 0.3 * rng.normal(size=(M, T))
    steer = 0.02 * rng.normal(size=(M, T))
    acc[CHOSEN], steer[CHOSEN] = ACCEL, STEER
    logits = np.zeros(M)
    logits[CHOSEN] = 3.0
    logits[0] = 5.0  # a better-scoring mode of another command must not be chosen
    action_logits = np.zeros(vocab.NUM_ACTIONS)
    action_logits[vocab.code("action", "yield")] = 2.0
    return types.Plan(
        modes=modes,
        mode_logits=logits,
        controls=types.Controls(acceleration=acc, steering=steer),
        baseline=baseline,
        residual=residual,
        chosen=modes[CHOSEN],
        chosen_mode=np.int32(CHOSEN),
        action_logits=action_logits,
        initial_speed=np.float32(V0 + B_V),
        velocity_bias=np.float32(B_V),
    )


def test_builders_are_valid_types():
    s, p = make_sample(), make_plan()
    s.validate()
    p.validate()
    assert p.num_modes == M and s.future.num_steps == T
    assert CHOSEN // (M // 3) == int(s.command)  # the chosen mode belongs to the sample's command
