"""The simulated ego follows a plan for one replanning interval: a bounded tracker driving the RK2 bicycle model.

The plan (T, 2) lies in the ego frame at the start of the interval, one
point per keyframe (`PLAN_DT`). At every 10 Hz substep the tracker reads the plan's
position and velocity at the current time (a cubic Hermite curve through
the origin, leaving it at the ego's velocity, and the plan points) and sets:
  - acceleration: towards the plan's speed one response time ahead plus a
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

from nsjax import kbm, vocab

SIM_DT = 0.1  # s, the dynamics rate (10 Hz)
PLAN_DT = kbm.DT  # s between plan points (one keyframe)
SUBSTEPS = round(vocab.KEYFRAME_DT / SIM_DT)  # SIM_DT substeps per replanning interval (one keyframe)
SPEED_RESPONSE = 0.5  # s, time constant of the speed loop
LAG_GAIN = 1.0  # 1/s: m of along-track lag -> m/s of extra commanded speed
LOOKAHEAD = 1.0  # s along the plan, pure pursuit
MIN_LOOKAHEAD_DISTANCE = 1.0  # m; closer, the heading of the target point is noise
# Actuator rate limits: a replanned target cannot step the controls. They are physical limits, not the
# comfort bounds: nuPlan's 4.13 m/s^3 is judged on the Savitzky-Golay-smoothed signal (nsjax.sim.metrics).
MAX_JERK = 10.0  # m/s^3
MAX_STEERING_RATE = 1.0  # rad/s


def _knots(plan: jnp.ndarray, v0):
    """Knot times (T+1,), positions (T+1, 2) (the origin, then the plan) and tangents (T+1, 2) of the plan's
    C1 path: the ego's own velocity (v0 along +x) at the origin, central differences inside, one-sided at the end."""
    times = PLAN_DT * jnp.arange(plan.shape[0] + 1)
    pts = jnp.concatenate([jnp.zeros((1, 2), plan.dtype), plan], axis=0)
    inner = (pts[2:] - pts[:-2]) / (2 * PLAN_DT)
    last = (pts[-1:] - pts[-2:-1]) / PLAN_DT
    start = jnp.stack([v0, jnp.zeros_like(v0)])[None].astype(plan.dtype)
    return times, pts, jnp.concatenate([start, inner, last], axis=0)


def _reference(plan: jnp.ndarray, t, v0):
    """(position (2,), velocity (2,)) of the plan (T, 2) at time t (s): a cubic Hermite curve through the origin
    and the plan points, so the reference speed is continuous (2 Hz points joined by straight segments would
    step the speed at every point and jerk the car at every keyframe); past the end it continues at its last
    velocity."""
    times, pts, tangents = _knots(plan, v0)
    n = plan.shape[0]
    i = jnp.clip(jnp.floor(t / PLAN_DT).astype(jnp.int32), 0, n - 1)
    u = jnp.clip((t - times[i]) / PLAN_DT, 0.0, 1.0)
    p0, p1, m0, m1 = pts[i], pts[i + 1], tangents[i] * PLAN_DT, tangents[i + 1] * PLAN_DT
    h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
    d00, d10, d01, d11 = 6 * u**2 - 6 * u, 3 * u**2 - 4 * u + 1, -6 * u**2 + 6 * u, 3 * u**2 - 2 * u
    pos = h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1
    vel = (d00 * p0 + d10 * m0 + d01 * p1 + d11 * m1) / PLAN_DT
    beyond = jnp.maximum(t - times[-1], 0.0)
    return pos + beyond * vel, vel


def tracker_control(state: jnp.ndarray, plan: jnp.ndarray, t, v0, *, wheelbase: float = kbm.WHEELBASE):
    """(a, delta) for one substep starting at time t, state (4,) in the plan's frame; v0: the speed at t = 0."""
    x, y, v, yaw = state[0], state[1], state[2], state[3]
    heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    p_next = _reference(plan, t + SIM_DT, v0)[0]
    # The plan's speed one response time after the substep start: the first-order speed loop then matches
    # the plan's acceleration (feed-forward). Aiming at the speed of the substep's end lagged the plan by
    # SPEED_RESPONSE x its acceleration, and the catch-up overshot a 2 m/s^2 log to 4 m/s^2. Signed along
    # the ego's heading: a plan point behind the ego, e.g. a parked log's pose jitter, must brake it.
    v_plan = jnp.dot(_reference(plan, t + SPEED_RESPONSE, v0)[1], heading)
    lag = jnp.dot(p_next - jnp.stack([x, y]), heading) - v * SIM_DT  # where it should be vs where it goes
    v_cmd = jnp.maximum(v_plan + LAG_GAIN * lag, 0.0)
    a = (v_cmd - v) / SPEED_RESPONSE
    a = jnp.clip(a, -kbm.MAX_ACCELERATION, kbm.MAX_ACCELERATION)
    a = jnp.maximum(a, -v / SIM_DT)  # brake to a standstill, never into reverse
    target = _reference(plan, t + LOOKAHEAD, v0)[0] - jnp.stack([x, y])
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
    return jnp.clip(
        out,
        -jnp.asarray([kbm.MAX_ACCELERATION, kbm.MAX_STEERING]),
        jnp.asarray([kbm.MAX_ACCELERATION, kbm.MAX_STEERING]),
    )


def _track_one(speed, control0, plan, wheelbase, substeps=SUBSTEPS):
    state0 = jnp.stack([0.0, 0.0, speed, 0.0]).astype(jnp.float32)
    # no control applied yet (the first interval): the rate limits start from the tracker's own first command
    first = tracker_control(state0, plan.astype(jnp.float32), 0.0, state0[2], wheelbase=wheelbase)
    control0 = jnp.where(jnp.isnan(control0), first, control0)

    def step(carry, j):
        state, previous = carry
        control = rate_limited(tracker_control(state, plan, j * SIM_DT, state0[2], wheelbase=wheelbase), previous)
        control = control.at[0].set(jnp.maximum(control[0], -state[2] / SIM_DT))  # still never into reverse
        new = kbm.rk2_step(state, control, SIM_DT, wheelbase)
        return (new, control), (new, control)

    _, (states, controls) = jax.lax.scan(
        step, (state0, control0.astype(jnp.float32)), jnp.arange(substeps, dtype=jnp.float32)
    )
    return states, controls


@functools.partial(jax.jit, static_argnames=("wheelbase",))
def track_interval(speed: jnp.ndarray, control: jnp.ndarray, plan: jnp.ndarray, *, wheelbase: float = kbm.WHEELBASE):
    """One replanning interval for every scene.

    Args:
      speed: (S,) m/s, the ego's speed at the interval start (its pose is the origin of its frame).
      control: (S, 2) the (a, delta) applied last, where the rate limits start from; NaN at the start of a
        run (no control applied yet): the rate limits start from the tracker's first command.
      plan: (S, T, 2) m, the plan in that frame, point k at (k+1) * PLAN_DT s.
    Returns:
      states (S, SUBSTEPS, 4) (x, y, v, yaw) in that frame at 0.1 ... 0.5 s, and the
      controls (S, SUBSTEPS, 2) (a, delta) applied over each substep.
    """
    return jax.vmap(_track_one, in_axes=(0, 0, 0, None))(
        jnp.asarray(speed, jnp.float32), jnp.asarray(control, jnp.float32), jnp.asarray(plan, jnp.float32), wheelbase
    )


@functools.partial(jax.jit, static_argnames=("substeps", "wheelbase"))
def track_horizon(
    speed: jnp.ndarray, control: jnp.ndarray, plan: jnp.ndarray, *, substeps: int, wheelbase: float = kbm.WHEELBASE
):
    """`track_interval` over `substeps` SIM_DT steps instead of one interval: how the simulated ego would
    drive a whole plan if it were never replanned (a planner's check of its proposals).

    Args: as `track_interval`, with plan (S, T, 2) covering at least substeps * SIM_DT s.
    Returns: states (S, substeps, 4) and controls (S, substeps, 2).
    """
    return jax.vmap(_track_one, in_axes=(0, 0, 0, None, None))(
        jnp.asarray(speed, jnp.float32),
        jnp.asarray(control, jnp.float32),
        jnp.asarray(plan, jnp.float32),
        wheelbase,
        substeps,
    )
