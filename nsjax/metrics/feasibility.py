"""Kinematic feasibility of planned trajectories.

A plan (..., T, 2) of positions in the current ego frame, step k at time
(k+1)*dt, with the ego at the origin at time 0, implies by finite
differences:
  * velocity v_k = (p_k - p_{k-1}) / dt over each of the T steps (p_{-1} = 0);
  * acceleration |v_{k+1} - v_k| / dt (the full vector: longitudinal and
    centripetal together, as a tyre's friction circle limits them);
  * jerk |a_{k+1} - a_k| / dt of those acceleration vectors;
  * yaw rate wrap(psi_{k+1} - psi_k) / dt of the step headings psi_k, and
    curvature |wrap(psi_{k+1} - psi_k)| / mean step length; both only where
    the two steps move faster than `min_speed` (a heading needs motion).
A trajectory is infeasible when any of them exceeds its limit anywhere.
The array functions run on numpy or JAX arrays (and under `jax.jit`).
"""

from __future__ import annotations

import jax
import numpy as np

from nsjax.metrics.geometry import _xp

# Limits of a passenger car, chosen to flag the physically implausible, not
# the uncomfortable (comfort bounds such as nuPlan's are several times lower).
MAX_ACCELERATION = 8.0  # m/s^2, ~0.8 g: the friction circle of a dry road
# 1 / 5 m: the minimum turning radius of a mid-size car; the nsjax.kbm
# defaults (wheelbase 2.9 m, steering 0.6 rad) give 0.237 1/m.
MAX_CURVATURE = 0.2  # 1/m
MAX_YAW_RATE = 1.0  # rad/s, ~57 deg/s: a tight U-turn at walking pace
MAX_JERK = 20.0  # m/s^3; finite differences over 0.5 s steps are noisy, so generous
MIN_SPEED = 1.0  # m/s; below it a step's heading is noise and is not used


def _wrap(angle, xp):
    return xp.arctan2(xp.sin(angle), xp.cos(angle))


def kinematic_quantities(traj, dt: float, *, valid=None, min_speed: float = MIN_SPEED) -> dict:
    """Implied per-step kinematics of plans, with masks of where each is defined.

    Args:
      traj: (..., T, 2) positions, m.
      dt: s per step.
      valid: optional (..., T) bool per point; a quantity is defined only
        where every point it uses is valid.
      min_speed: m/s; yaw rate and curvature need both steps this fast.
    Returns:
      dict with `speed` (..., T) m/s, `acceleration` (..., T-1) m/s^2,
      `jerk` (..., T-2) m/s^3, `yaw_rate` (..., T-1) rad/s, `curvature`
      (..., T-1) 1/m, and `<name>_valid` bool masks of the same shapes.
    """
    xp = _xp(traj, valid)
    with jax.named_scope("kinematic_quantities"):
        zeros = xp.zeros(traj.shape[:-2] + (1, 2), dtype=traj.dtype)
        pts = xp.concatenate([zeros, traj], axis=-2)  # (..., T+1, 2), origin first
        if valid is None:
            valid = xp.ones(traj.shape[:-1], dtype=bool)
        pt_ok = xp.concatenate([xp.ones(valid.shape[:-1] + (1,), dtype=bool), valid], axis=-1)
        step = pts[..., 1:, :] - pts[..., :-1, :]  # (..., T, 2)
        step_ok = pt_ok[..., 1:] & pt_ok[..., :-1]
        vel = step / dt
        length = xp.sqrt(xp.sum(step * step, axis=-1))
        speed = length / dt
        acc = (vel[..., 1:, :] - vel[..., :-1, :]) / dt  # (..., T-1, 2)
        acc_ok = step_ok[..., 1:] & step_ok[..., :-1]
        jerk = (acc[..., 1:, :] - acc[..., :-1, :]) / dt
        jerk_ok = acc_ok[..., 1:] & acc_ok[..., :-1]
        heading = xp.arctan2(step[..., 1], step[..., 0])
        moving = step_ok & (speed >= min_speed)
        turn = _wrap(heading[..., 1:] - heading[..., :-1], xp)
        turn_ok = moving[..., 1:] & moving[..., :-1]
        mean_len = 0.5 * (length[..., 1:] + length[..., :-1])
        safe_len = xp.where(turn_ok, mean_len, 1.0)  # no 0/0 where undefined
        return {
            "speed": speed,
            "speed_valid": step_ok,
            "acceleration": xp.sqrt(xp.sum(acc * acc, axis=-1)),
            "acceleration_valid": acc_ok,
            "jerk": xp.sqrt(xp.sum(jerk * jerk, axis=-1)),
            "jerk_valid": jerk_ok,
            "yaw_rate": turn / dt,
            "yaw_rate_valid": turn_ok,
            "curvature": xp.where(turn_ok, xp.abs(turn) / safe_len, 0.0),
            "curvature_valid": turn_ok,
        }


def feasibility_violations(
    traj,
    dt: float,
    *,
    valid=None,
    max_acceleration: float = MAX_ACCELERATION,
    max_curvature: float = MAX_CURVATURE,
    max_yaw_rate: float = MAX_YAW_RATE,
    max_jerk: float = MAX_JERK,
    min_speed: float = MIN_SPEED,
) -> dict:
    """Which limits each plan breaks.

    Args:
      traj: (..., T, 2) positions, m; valid: optional (..., T) bool.
    Returns:
      dict of (...) bool: `acceleration`, `curvature`, `yaw_rate`, `jerk`
      (the limit is exceeded at some step) and `infeasible` (any of them).
    """
    xp = _xp(traj, valid)
    with jax.named_scope("feasibility_violations"):
        q = kinematic_quantities(traj, dt, valid=valid, min_speed=min_speed)
        limits = {
            "acceleration": max_acceleration,
            "curvature": max_curvature,
            "yaw_rate": max_yaw_rate,
            "jerk": max_jerk,
        }
        out = {name: xp.any(q[f"{name}_valid"] & (xp.abs(q[name]) > limit), axis=-1) for name, limit in limits.items()}
        out["infeasible"] = out["acceleration"] | out["curvature"] | out["yaw_rate"] | out["jerk"]
        return out


def kinematic_feasibility(
    traj,
    dt: float,
    *,
    valid=None,
    max_acceleration: float = MAX_ACCELERATION,
    max_curvature: float = MAX_CURVATURE,
    max_yaw_rate: float = MAX_YAW_RATE,
    max_jerk: float = MAX_JERK,
    min_speed: float = MIN_SPEED,
) -> dict:
    """Share of plans whose implied kinematics exceed the stated limits.

    Args:
      traj: (N, T, 2) or (..., T, 2) positions, m, current ego frame.
      dt: s per step.
      valid: optional (..., T) bool per point.
    Returns:
      dict of floats in [0, 1]: `share_infeasible` and `share_<limit>` per
      limit; `num_trajectories`; `limits` (the values used, with units).
    Raises:
      ValueError naming the argument when shapes or values are malformed.
    """
    traj = np.asarray(traj, dtype=np.float64)
    if traj.ndim < 2 or traj.shape[-1] != 2:
        raise ValueError(f"traj: shape {traj.shape}, expected (..., T, 2)")
    if traj.shape[-2] < 1 or traj.size == 0:
        raise ValueError(f"traj: shape {traj.shape} has no trajectory points")
    if not np.all(np.isfinite(traj)):
        raise ValueError("traj: non-finite values")
    if not dt > 0:
        raise ValueError(f"dt: {dt}, must be > 0 s")
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != traj.shape[:-1] or valid.dtype != np.bool_:
            raise ValueError(f"valid: shape {valid.shape} dtype {valid.dtype}, expected bool {traj.shape[:-1]}")
    limits = dict(
        max_acceleration=max_acceleration,
        max_curvature=max_curvature,
        max_yaw_rate=max_yaw_rate,
        max_jerk=max_jerk,
        min_speed=min_speed,
    )
    for key, value in limits.items():
        if not value > 0:
            raise ValueError(f"{key}: {value}, must be > 0")
    v = feasibility_violations(traj, dt, valid=valid, **limits)
    result = {f"share_{name}": float(np.mean(flag)) for name, flag in v.items() if name != "infeasible"}
    result["share_infeasible"] = float(np.mean(v["infeasible"]))
    result["num_trajectories"] = int(np.prod(traj.shape[:-2]))
    result["limits"] = {
        "max_acceleration_m_s2": max_acceleration,
        "max_curvature_1_m": max_curvature,
        "max_yaw_rate_rad_s": max_yaw_rate,
        "max_jerk_m_s3": max_jerk,
        "min_speed_m_s": min_speed,
    }
    return result
