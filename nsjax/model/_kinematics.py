"""Ego kinematics from the timed ego history, and the CTRA prior of the bicycle model.

Everything here reads past poses and their real timestamps only
(`Trajectory.time`, seconds relative to the current keyframe): nuScenes
keyframe gaps run 0.40-0.65 s, so a fixed dt biases every speed. The
current pose is the ego-frame origin heading +x at t = 0.

Estimates (`history_kinematics`), with h1 = -t(-1) and h2 = -t(-2) the ages
of the last two past poses:
  * both valid: the quadratic through (-h2, p2), (-h1, p1), (0, 0); its
    slope at 0 is the speed, its curvature the acceleration (the uneven-gap
    second-order backward difference; exact under constant acceleration);
  * only the last: speed (0 - p1) / h1 (the last interval's mean), a = 0;
  * none (a scene's first keyframe): nothing is known; valid is False.
The yaw rate is the last interval's -yaw1 / h1.

The CTRA prior (`ctra_controls`) turns (v0, a, yaw rate) into bicycle-model
controls that keep the acceleration (speed clamped at 0) and the turn rate
constant, so the KBM rolls out constant turn rate and acceleration.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from nsjax import types

_MIN_GAP = 1e-3  # s; guards divisions where a pose is invalid (time 0)
_MIN_SPEED = 0.1  # m/s; below this the steering that holds a turn rate is unbounded: use 0


@struct.dataclass
class HistoryKinematics:
    """Ego speed, acceleration and yaw rate at t = 0 derived from the past poses (not from a CAN bus).

    Attributes:
      speed: (...) m/s along the current heading.
      acceleration: (...) m/s^2 (0 with fewer than two past poses).
      yaw_rate: (...) rad/s.
      valid: (...) bool, at least one past pose (False on a scene's first keyframe).
      second_order: (...) bool, two past poses (speed and acceleration from the quadratic).
    """

    speed: jnp.ndarray
    acceleration: jnp.ndarray
    yaw_rate: jnp.ndarray
    valid: jnp.ndarray
    second_order: jnp.ndarray


def _safe_gap(h, ok):
    return jnp.where(ok, jnp.maximum(h, _MIN_GAP), 1.0)


@jax.named_scope("history_kinematics")
def history_kinematics(history: types.Trajectory) -> HistoryKinematics:
    """Kinematics (...) from `history` (..., H >= 2) with real timestamps (see module docstring)."""
    if history.valid.shape[-1] < 2:
        raise ValueError(f"ego_history needs at least 2 steps to estimate kinematics; got {history.valid.shape[-1]}")
    x = jnp.asarray(history.xy[..., 0], jnp.float32)
    t = jnp.asarray(history.time, jnp.float32)
    ok1, ok2 = history.valid[..., -1], history.valid[..., -1] & history.valid[..., -2]
    x1, x2 = x[..., -1], x[..., -2]
    h1 = _safe_gap(-t[..., -1], ok1)
    h2 = jnp.where(ok2, jnp.maximum(-t[..., -2], h1 + _MIN_GAP), h1 + 1.0)
    det = h1 * h2 * (h2 - h1)
    slope2 = (h1**2 * x2 - h2**2 * x1) / det  # f(t) = c t^2 + b t through both poses: b
    accel2 = 2.0 * (h1 * x2 - h2 * x1) / det  # 2 c
    first = -x1 / h1
    speed = jnp.where(ok2, slope2, jnp.where(ok1, first, 0.0))
    accel = jnp.where(ok2, accel2, 0.0)
    yaw_rate = jnp.where(ok1, -jnp.asarray(history.yaw[..., -1], jnp.float32) / h1, 0.0)
    return HistoryKinematics(speed=speed, acceleration=accel, yaw_rate=yaw_rate, valid=ok1, second_order=ok2)


@jax.named_scope("history_step_features")
def history_step_features(history: types.Trajectory, *, velocity_scale: float, time_scale: float) -> jnp.ndarray:
    """(..., H, 4) per-interval features: velocity (2) / velocity_scale, time offset / time_scale, valid.

    Interval k runs from pose k to pose k + 1 (the last to the current pose at
    the origin); its velocity is the displacement over the real gap, O(1)
    after scaling, where positions / 50 m would make it ~0.01.
    """
    xy = jnp.asarray(history.xy, jnp.float32)
    t = jnp.asarray(history.time, jnp.float32)
    nxt_xy = jnp.concatenate([xy[..., 1:, :], jnp.zeros_like(xy[..., :1, :])], axis=-2)
    nxt_t = jnp.concatenate([t[..., 1:], jnp.zeros_like(t[..., :1])], axis=-1)
    ok = history.valid
    gap = _safe_gap(nxt_t - t, ok)
    vel = jnp.where(ok[..., None], (nxt_xy - xy) / gap[..., None], 0.0) / velocity_scale
    feats = jnp.concatenate([vel, (t / time_scale)[..., None], ok[..., None].astype(jnp.float32)], axis=-1)
    return jnp.where(ok[..., None], feats, 0.0)


@jax.named_scope("ctra_controls")
def ctra_controls(
    v0, acceleration, yaw_rate, *, horizon: int, dt: float, wheelbase: float, a_max: float, delta_max: float
):
    """(..., T, 2) bicycle-model controls of constant turn rate and acceleration from v0 (...).

    Step k applies a_k = acceleration, limited so the speed stays >= 0 at the
    step's end, and the steering tan(delta_k) = yaw_rate L / v_mid_k with
    v_mid_k the step's mean speed, so each step turns by yaw_rate * dt
    exactly; both within the controls' bounds.
    """
    dtype = jnp.result_type(v0, acceleration, yaw_rate, jnp.float32)  # float64 under x64 gradient checks
    k = jnp.arange(horizon, dtype=dtype)
    v0 = jnp.asarray(v0, dtype)[..., None]
    a = jnp.asarray(acceleration, dtype)[..., None]
    w = jnp.asarray(yaw_rate, dtype)[..., None]
    v_start = jnp.maximum(v0 + a * k * dt, 0.0)
    a_k = jnp.clip(jnp.maximum(a, -v_start / dt), -a_max, a_max)
    v_mid = v_start + 0.5 * a_k * dt
    moving = v_mid > _MIN_SPEED
    delta = jnp.where(moving, jnp.arctan(w * wheelbase / jnp.where(moving, v_mid, 1.0)), 0.0)
    delta = jnp.clip(delta, -delta_max, delta_max)
    return jnp.stack([a_k, delta], axis=-1)
