"""The differentiable kinematic bicycle model (KBM).

State (..., 4) = (x, y, v, yaw) in metres, m/s and radians; controls
(..., T, 2) = (a, delta): longitudinal acceleration (m/s^2) and front-wheel
steering angle (rad), held constant over each step of `dt`. Dynamics about
the rear axle, wheelbase L:

    x' = v cos(yaw),  y' = v sin(yaw),  v' = a,  yaw' = v tan(delta) / L.

Integration is the explicit midpoint method (second-order Runge-Kutta). With
the controls held constant over a step it is exact for straight-line motion
under constant acceleration (position is quadratic in time), and its global
error is O(dt^2) on curves. `rollout` scans it over time with `lax.scan`;
everything takes any leading batch dims and is differentiable end to end.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from nsjax import vocab

WHEELBASE = 2.9  # m, nuScenes data-collection car (Renault Zoe ~2.59 m) rounded up to a mid-size car (docs/design.md).
# Bounds on the planner's controls. 6 m/s^2 (~0.6 g) covers the hard braking
# and the strongest accelerations seen in nuScenes ego logs while staying
# below the ~8 m/s^2 tyre limit of a dry road; 0.6 rad (~34 deg) is a typical
# passenger car's maximum front-wheel angle.
MAX_ACCELERATION = 6.0  # m/s^2
MAX_STEERING = 0.6  # rad
DT = vocab.KEYFRAME_DT  # s: one keyframe per bicycle-model step
_MIN_SPEED = 1e-3  # m/s; below this the steering angle is unobservable


def derivative(state: jnp.ndarray, control: jnp.ndarray, wheelbase: float) -> jnp.ndarray:
    """Time derivative of the state (..., 4) under control (..., 2)."""
    _, _, v, yaw = jnp.moveaxis(state, -1, 0)
    a, delta = jnp.moveaxis(control, -1, 0)
    return jnp.stack([v * jnp.cos(yaw), v * jnp.sin(yaw), a, v * jnp.tan(delta) / wheelbase], axis=-1)


def rk2_step(state: jnp.ndarray, control: jnp.ndarray, dt: float, wheelbase: float = WHEELBASE) -> jnp.ndarray:
    """One explicit-midpoint step of length dt. state (..., 4), control (..., 2) -> (..., 4)."""
    k1 = derivative(state, control, wheelbase)
    k2 = derivative(state + 0.5 * dt * k1, control, wheelbase)
    return state + dt * k2


def _check_rollout_shapes(state0, controls) -> None:
    if state0.shape[-1:] != (4,):
        raise ValueError(f"state0 must have shape (..., 4) = (x, y, v, yaw); got {state0.shape}")
    if controls.ndim < 2 or controls.shape[-1] != 2:
        raise ValueError(f"controls must have shape (..., T, 2) = (a, delta); got {controls.shape}")
    if controls.shape[:-2] != state0.shape[:-1]:
        raise ValueError(f"batch dims differ: state0 {state0.shape} vs controls {controls.shape}")


@functools.partial(jax.named_call, name="kbm_rollout")
def rollout(
    state0: jnp.ndarray,
    controls: jnp.ndarray,
    *,
    dt: float = DT,
    wheelbase: float = WHEELBASE,
    substeps: int = 1,
) -> jnp.ndarray:
    """Integrates the KBM over T steps.

    Args:
      state0: (..., 4) initial (x, y, v, yaw).
      controls: (..., T, 2) (a, delta) held constant over each dt.
      dt: step length, s.
      wheelbase: L, m.
      substeps: RK2 sub-steps per dt.

    Returns:
      (..., T, 4): the state at the end of each step, step k at time (k+1)*dt.
    """
    dtype = jnp.result_type(state0, controls, jnp.float32)
    state0, controls = jnp.asarray(state0, dtype), jnp.asarray(controls, dtype)
    _check_rollout_shapes(state0, controls)
    h = dt / substeps

    def step(state, control):
        for _ in range(substeps):  # static, small: unrolled inside one scan step
            state = rk2_step(state, control, h, wheelbase)
        return state, state

    _, states = jax.lax.scan(step, state0, jnp.moveaxis(controls, -2, 0))
    return jnp.moveaxis(states, 0, -2)


def bound_controls(
    raw: jnp.ndarray, *, a_max: float = MAX_ACCELERATION, delta_max: float = MAX_STEERING
) -> jnp.ndarray:
    """Maps unbounded (..., 2) network outputs to |a| <= a_max, |delta| <= delta_max by tanh."""
    limits = jnp.asarray([a_max, delta_max], dtype=jnp.result_type(raw, jnp.float32))
    return limits * jnp.tanh(raw)


def unbound_controls(
    controls: jnp.ndarray, *, a_max: float = MAX_ACCELERATION, delta_max: float = MAX_STEERING, eps: float = 1e-6
) -> jnp.ndarray:
    """Inverse of `bound_controls` (atanh), clipped just inside the bounds."""
    limits = jnp.asarray([a_max, delta_max], dtype=jnp.result_type(controls, jnp.float32))
    return jnp.arctanh(jnp.clip(controls / limits, -1.0 + eps, 1.0 - eps))


def _wrap_angle(angle):
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


@functools.partial(jax.named_call, name="kbm_controls_from_trajectory")
def controls_from_trajectory(
    state0: jnp.ndarray,
    positions: jnp.ndarray,
    *,
    dt: float = DT,
    wheelbase: float = WHEELBASE,
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Analytic inverse of `rollout` (substeps=1): controls that reach each position.

    For one midpoint step the displacement d = p[k+1] - p[k] equals
    dt * v_mid * (cos yaw_mid, sin yaw_mid), so v_mid = |d| / dt and
    yaw_mid = atan2(d) (reversed when d points backwards), giving
    a = 2 (v_mid - v) / dt and tan(delta) = 2 L (yaw_mid - yaw) / (dt v).
    Positions are reproduced exactly wherever v > 0; at standstill the
    steering angle is unobservable and set to 0.

    Args:
      state0: (..., 4) initial (x, y, v, yaw).
      positions: (..., T, 2) target positions at the end of each step.

    Returns:
      controls (..., T, 2) and the states (..., T, 4) they produce.
    """
    dtype = jnp.result_type(state0, positions, jnp.float32)
    state0, positions = jnp.asarray(state0, dtype), jnp.asarray(positions, dtype)
    if positions.shape[:-2] != state0.shape[:-1] or positions.shape[-1] != 2:
        raise ValueError(
            f"positions must be (..., T, 2) matching state0 (..., 4); got {positions.shape} and {state0.shape}"
        )

    def step(state, target):
        x, y, v, yaw = jnp.moveaxis(state, -1, 0)
        dx, dy = target[..., 0] - x, target[..., 1] - y
        d2 = dx**2 + dy**2
        dist = jnp.where(d2 > 0, jnp.sqrt(jnp.where(d2 > 0, d2, 1.0)), 0.0)  # sqrt'(0) would be inf
        backwards = (dx * jnp.cos(yaw) + dy * jnp.sin(yaw)) < 0
        v_mid = jnp.where(backwards, -dist, dist) / dt
        yaw_mid = jnp.arctan2(jnp.where(backwards, -dy, dy), jnp.where(backwards, -dx, dx))
        a = 2.0 * (v_mid - v) / dt
        moving = jnp.abs(v) > _MIN_SPEED
        safe_v = jnp.where(moving, v, 1.0)  # guard before dividing: no NaN gradients
        tan_delta = jnp.where(moving, 2.0 * wheelbase * _wrap_angle(yaw_mid - yaw) / (dt * safe_v), 0.0)
        control = jnp.stack([a, jnp.arctan(tan_delta)], axis=-1)
        new_state = rk2_step(state, control, dt, wheelbase)
        return new_state, (control, new_state)

    _, (controls, states) = jax.lax.scan(step, state0, jnp.moveaxis(positions, -2, 0))
    return jnp.moveaxis(controls, 0, -2), jnp.moveaxis(states, 0, -2)
