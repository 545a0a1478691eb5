"""Kinematic feasibility: closed-form trajectories, real nuScenes ego futures, jit."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import metrics_reference as ref
from nsjax.metrics import feasibility_violations, kinematic_feasibility, kinematic_quantities

DT = 0.5  # s
TIMES = DT * np.arange(1, 7)


def _accelerating(a):
    """Straight line from rest under constant acceleration a (m/s^2)."""
    return np.stack([0.5 * a * TIMES**2, np.zeros(6)], axis=-1)


def _circle(speed, radius):
    """Constant speed on a left circle through the origin, heading +x at t = 0."""
    theta = speed * TIMES / radius
    return np.stack([radius * np.sin(theta), radius * (1 - np.cos(theta))], axis=-1)


def test_constant_acceleration_is_recovered_exactly():
    q = kinematic_quantities(_accelerating(4.0), DT)
    np.testing.assert_allclose(q["acceleration"], 4.0)  # second differences of a parabola
    np.testing.assert_allclose(q["jerk"], 0.0, atol=1e-12)
    np.testing.assert_allclose(q["yaw_rate"], 0.0)
    np.testing.assert_allclose(q["speed"], 4.0 * (TIMES - DT / 2))  # mean speed over each step
    assert not feasibility_violations(_accelerating(4.0), DT)["infeasible"]
    v = feasibility_violations(_accelerating(10.0), DT)
    assert v["acceleration"] and v["infeasible"] and not v["curvature"]


def test_circle_gives_its_curvature_and_yaw_rate():
    speed, radius = 5.0, 10.0
    q = kinematic_quantities(_circle(speed, radius), DT)
    # Chords of a circle: the heading turns by speed*dt/radius per step exactly.
    np.testing.assert_allclose(q["yaw_rate"], speed / radius, rtol=1e-12)
    half = speed * DT / radius / 2
    np.testing.assert_allclose(q["curvature"], (1 / radius) * half / math.sin(half), rtol=1e-12)
    np.testing.assert_allclose(q["acceleration"], speed**2 / radius * (math.sin(half) / half) ** 2, rtol=1e-12)
    assert not feasibility_violations(_circle(speed, radius), DT)["infeasible"]
    tight = feasibility_violations(_circle(5.0, 4.0), DT)  # kappa 0.25 > 0.2, yaw rate 1.25 > 1.0
    assert tight["curvature"] and tight["yaw_rate"] and not tight["acceleration"] and not tight["jerk"]


def test_first_step_starts_at_the_origin_and_jerk_is_flagged():
    # 10 m/s over the first 0.5 s, then a dead stop: -20 m/s^2, jerk 40 m/s^3.
    stop = np.array([[5.0, 0.0]] * 6)
    q = kinematic_quantities(stop, DT)
    assert q["acceleration"][0] == pytest.approx(20.0) and q["jerk"][0] == pytest.approx(40.0)
    v = feasibility_violations(stop, DT)
    assert v["acceleration"] and v["jerk"]
    # Standing still: every heading is undefined, nothing is flagged.
    assert not feasibility_violations(np.zeros((6, 2)), DT)["infeasible"]


def test_heading_needs_motion_and_valid_points():
    # A plan creeping at 0.2 m/s that zig-zags: headings are noise, not turns.
    creep = np.cumsum(np.array([[0.1, 0.05], [0.1, -0.05]] * 3), axis=0)
    q = kinematic_quantities(creep, DT)
    assert not q["yaw_rate_valid"].any()
    assert not feasibility_violations(creep, DT)["yaw_rate"]
    # An invalid last point removes the jump it would cause.
    jump = _accelerating(2.0)
    jump[-1] = [200.0, 0.0]
    valid = np.array([True] * 5 + [False])
    assert feasibility_violations(jump, DT)["acceleration"]
    assert not feasibility_violations(jump, DT, valid=valid)["infeasible"]


def test_shares_and_limits_are_reported():
    plans = np.stack([_accelerating(2.0), _accelerating(10.0), _circle(5.0, 4.0), _circle(5.0, 10.0)])
    r = kinematic_feasibility(plans, DT)
    assert r["share_infeasible"] == pytest.approx(0.5)
    assert r["share_acceleration"] == pytest.approx(0.25)
    assert r["share_curvature"] == pytest.approx(0.25)
    assert r["num_trajectories"] == 4
    assert r["limits"]["max_curvature_1_m"] == 0.2
    loose = kinematic_feasibility(plans, DT, max_acceleration=20.0, max_curvature=1.0, max_yaw_rate=2.0)
    assert loose["share_infeasible"] == 0.0


def test_real_val_ego_futures_are_feasible_and_noise_is_not(shared_data):
    val = ref.load_val_ego_samples(shared_data)
    full = val["gt"][val["gt_valid"].all(axis=1)]
    r = kinematic_feasibility(full, DT)
    assert r["num_trajectories"] == 5119
    # Logged human driving (keyframe timing jitters by ~0.05 s) passes the limits.
    assert r["share_infeasible"] < 0.03
    noisy = full + np.random.default_rng(0).normal(0.0, 0.5, full.shape)
    assert kinematic_feasibility(noisy, DT)["share_infeasible"] > 0.9


@pytest.mark.parametrize("bad, field", [(np.zeros((3, 6, 3)), "traj"), (np.full((2, 6, 2), np.nan), "traj")])
def test_bad_input(bad, field):
    with pytest.raises(ValueError, match=field):
        kinematic_feasibility(bad, DT)
    with pytest.raises(ValueError, match="dt"):
        kinematic_feasibility(np.zeros((2, 6, 2)), 0.0)
    with pytest.raises(ValueError, match="valid"):
        kinematic_feasibility(np.zeros((2, 6, 2)), DT, valid=np.ones((2, 5), dtype=bool))


def test_violations_under_jit_with_batch_dims():
    plans = np.stack([_accelerating(2.0), _accelerating(10.0), _circle(5.0, 4.0), _circle(5.0, 10.0)])
    f = jax.jit(feasibility_violations, static_argnames=("dt",))
    got = f(jnp.asarray(plans.reshape(2, 2, 6, 2), jnp.float32), dt=DT)
    want = feasibility_violations(plans, DT)
    for key, value in want.items():
        assert got[key].shape == (2, 2)
        np.testing.assert_array_equal(np.asarray(got[key]).reshape(4), value, err_msg=key)
    single = f(jnp.asarray(plans[2], jnp.float32), dt=DT)
    assert single["infeasible"].shape == () and bool(single["curvature"])
