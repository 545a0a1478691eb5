"""The simulated ego follows a plan for one replanning interval: a bounded tracker driving the RK2 bicycle model.

The plan (T, 2) lies in the ego frame at the start of the interval, one
point per 0.5 s. At every 10 Hz substep the tracker reads the plan's
position at the current time (linear interpolation through the origin and
the plan points) and sets:
  - acceleration: towards the plan's speed at the end of the substep plus a
    correction of the along-track lag, with a first-order response time;
    bounded by the KBM's |a| <= 6 m/s^2 and never reversing;
  - both moved at most `MAX_JERK` / `MAX_STEERING_RATE` from the last control;
  - steering: pure pursuit towards the plan's position `LOOKAHEAD` s ahead
    (delta = atan(2 L y / d^2) in the ego's frame), bounded by |delta| <= 0.6 rad;
    straight when that point is closer than `MIN_LOOKAHEAD_DISTANCE` or behind the ego.
The state is then integrated with `nsjax.kbm.rk2_step`. Everything is pure
JAX: `track_interval` is jitted and vmapped across the scenes of a batch.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from nsjax import kbm

SIM_DT = 0.1  # s, the dynamics rate (10 Hz)
PLAN_DT = kbm.DT  # s between plan points (one keyframe)
SUBSTEPS = 5  # SIM_DT substeps per replanning interval
SPEED_RESPONSE = 0.5  # s, time constant of the speed loop
LAG_GAIN = 1.0  # 1/s: m of along-track lag -> m/s of extra commanded speed
LOOKAHEAD = 1.0  # s along the plan, pure pursuit
MIN_LOOKAHEAD_DISTANCE = 1.0  # m; closer, the heading of the target point is noise
# Actuator rate limits, below nuPlan's comfort bounds (longitudinal jerk 4.13 m/s^3; yaw acceleration
# 1.93 rad/s^2 = v / L * steering rate at 10 m/s): a replanned target does not jerk the car.
MAX_JERK = 10.0  # m/s^3
MAX_STEERING_RATE = 1.0  # rad/s


def _reference(plan: jnp.ndarray, t):
    """(2,) position of the plan (T, 2) at time t (s), the origin at t = 0; held past the end."""
    times = PLAN_DT * jnp.arange(plan.shape[0] + 1)
    pts = jnp.concatenate([jnp.zeros((1, 2), plan.dtype), plan], axis=0)
    return jnp.stack([jnp.interp(t, times, pts[:, 0]), jnp.interp(t, times, pts[:, 1])])


def tracker_control(state: jnp.ndarray, plan: jnp.ndarray, t, *, wheelbase: float = kbm.WHEELBASE):
    """(a, delta) for one substep starting at time t, state (4,) in the plan's frame."""
    x, y, v, yaw = state[0], state[1], state[2], state[3]
    heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    p_now, p_next = _reference(plan, t), _reference(plan, t + SIM_DT)
    p_after = _reference(plan, t + 2 * SIM_DT)
    # signed along the ego's heading (central difference at t + SIM_DT): a plan point behind the ego,
    # e.g. a parked log's pose jitter, must brake it, not drive it forward
    v_plan = jnp.dot(p_after - p_now, heading) / (2 * SIM_DT)
    lag = jnp.dot(p_next - jnp.stack([x, y]), heading) - v * SIM_DT  # where it should be vs where it goes
    v_cmd = jnp.maximum(v_plan + LAG_GAIN * lag, 0.0)
    a = (v_cmd - v) / SPEED_RESPONSE
    a = jnp.clip(a, -kbm.MAX_ACCELERATION, kbm.MAX_ACCELERATION)
    a = jnp.maximum(a, -v / SIM_DT)  # brake to a standstill, never into reverse
    target = _reference(plan, t + LOOKAHEAD) - jnp.stack([x, y])
    lx = jnp.cos(yaw) * target[0] + jnp.sin(yaw) * target[1]
    ly = -jnp.sin(yaw) * target[0] + jnp.cos(yaw) * target[1]
    d2 = lx**2 + ly**2
    far = (d2 > MIN_LOOKAHEAD_DISTANCE**2) & (lx > 0.0)  # a target behind has no pursuit arc forward
    delta = jnp.where(far, jnp.arctan(2.0 * wheelbase * ly / jnp.where(far, d2, 1.0)), 0.0)
    delta = jnp.clip(delta, -kbm.MAX_STEERING, kbm.MAX_STEERING)
    return jnp.stack([a, delta])


def rate_limited(control, previous):
    """`control` (a, delta) moved at most MAX_JERK / MAX_STEERING_RATE * SIM_DT from `previous`, within the KBM bounds."""
    step = jnp.asarray([MAX_JERK, MAX_STEERING_RATE], control.dtype) * SIM_DT
    out = jnp.clip(control, previous - step, previous + step)
    return jnp.clip(out, -jnp.asarray([kbm.MAX_ACCELERATION, kbm.MAX_STEERING]), jnp.asarray([kbm.MAX_ACCELERATION, kbm.MAX_STEERING]))


def _track_one(speed, control0, plan, wheelbase):
    state0 = jnp.stack([0.0, 0.0, speed, 0.0]).astype(jnp.float32)

    def step(carry, j):
        state, previous = carry
        control = rate_limited(tracker_control(state, plan, j * SIM_DT, wheelbase=wheelbase), previous)
        control = control.at[0].set(jnp.maximum(control[0], -state[2] / SIM_DT))  # still never into reverse
        new = kbm.rk2_step(state, control, SIM_DT, wheelbase)
        return (new, control), (new, control)

    _, (states, controls) = jax.lax.scan(step, (state0, control0.astype(jnp.float32)), jnp.arange(SUBSTEPS, dtype=jnp.float32))
    return states, controls


@functools.partial(jax.jit, static_argnames=("wheelbase",))
def track_interval(speed: jnp.ndarray, control: jnp.ndarray, plan: jnp.ndarray, *, wheelbase: float = kbm.WHEELBASE):
    """One replanning interval for every scene.

    Args:
      speed: (S,) m/s, the ego's speed at the interval start (its pose is the origin of its frame).
      control: (S, 2) the (a, delta) applied last, where the rate limits start from.
      plan: (S, T, 2) m, the plan in that frame, point k at (k+1) * 0.5 s.
    Returns:
      states (S, SUBSTEPS, 4) (x, y, v, yaw) in that frame at 0.1 ... 0.5 s, and the
      controls (S, SUBSTEPS, 2) (a, delta) applied over each substep.
    """
    return jax.vmap(_track_one, in_axes=(0, 0, 0, None))(
        jnp.asarray(speed, jnp.float32), jnp.asarray(control, jnp.float32), jnp.asarray(plan, jnp.float32), wheelbase)
