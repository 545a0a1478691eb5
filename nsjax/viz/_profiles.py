"""Speed, acceleration and steering profiles of the chosen plan (and of the GT).

Times: step k of a T-step trajectory is at (k+1) dt; controls are held
constant over [k dt, (k+1) dt]; finite-difference speeds belong to the
middle of their interval, (k + 1/2) dt.
"""

from __future__ import annotations

import numpy as np

from nsjax import kbm, types
from nsjax.viz._bev import GT_COLOR, PLAN_COLOR, check_single

_MIN_SPEED = 0.1  # m/s: below this the heading change says nothing about steering


def _with_origin(xy) -> np.ndarray:
    xy = np.asarray(xy, float)
    return np.concatenate([np.zeros((1, 2)), xy], axis=0)


def finite_difference_speed(xy, *, dt: float) -> np.ndarray:
    """(T,) m/s: |p_k - p_{k-1}| / dt with p_{-1} = the origin; the mean speed of step k."""
    return np.linalg.norm(np.diff(_with_origin(xy), axis=0), axis=-1) / dt


def finite_difference_acceleration(xy, *, dt: float) -> np.ndarray:
    """(T-1,) m/s^2 at times (k+1) dt, k < T-1: the change of consecutive mean speeds over dt."""
    return np.diff(finite_difference_speed(xy, dt=dt)) / dt


def kbm_speed(initial_speed, acceleration, *, dt: float) -> np.ndarray:
    """(T+1,) m/s at times k dt: v0' + cumulative a dt (the KBM's v' = a, exact with held controls)."""
    a = np.asarray(acceleration, float)
    return float(initial_speed) + np.concatenate([[0.0], np.cumsum(a) * dt])


def implied_steering(xy, yaw, valid, *, dt: float, wheelbase: float = kbm.WHEELBASE) -> np.ndarray:
    """(T,) rad: front-wheel angle of a bicycle with the trajectory's yaw change, atan(L dyaw / ds).

    The heading at t = 0 is 0 (ego frame). NaN where the step is invalid or
    the ego barely moves (steering is unobservable at standstill).
    """
    yaw = np.concatenate([[0.0], np.asarray(yaw, float)])
    dyaw = (np.diff(yaw) + np.pi) % (2 * np.pi) - np.pi
    ds = finite_difference_speed(xy, dt=dt) * dt
    ok = np.asarray(valid, bool) & (ds > _MIN_SPEED * dt)
    return np.where(ok, np.arctan(wheelbase * dyaw / np.where(ok, ds, 1.0)), np.nan)


def profiles(
    plan: types.Plan,
    sample: types.Sample | None,
    *,
    dt: float,
    wheelbase: float = kbm.WHEELBASE,
    has_kbm: bool | None = None,
) -> dict:
    """The numbers `plot_profiles` draws, for one frame (no batch dims).

    Returns a dict of numpy arrays:
      t_nodes (T+1,) s, t_steps (T,) s, t_mid (T,) s;
      mode int; has_kbm bool (as given, else False where the plan has no controls: the baseline variant);
      acceleration (T,), steering (T,): the chosen mode's controls;
      kbm_speed (T+1,): v0' + integral of the controls' acceleration;
      plan_speed (T,), plan_acceleration (T-1,): finite differences of Plan.chosen;
      baseline_speed (T,): finite differences of the chosen mode's KBM baseline;
      gt_speed (T,), gt_acceleration (T-1,), gt_steering (T,): from the GT future (NaN where invalid).
    """
    check_single(sample, plan)
    m = int(np.asarray(plan.chosen_mode))
    acc = np.asarray(plan.controls.acceleration, float)[m]
    steer = np.asarray(plan.controls.steering, float)[m]
    t = acc.shape[-1]
    if has_kbm is None:  # without the KBM the planner emits zero controls and residual
        has_kbm = bool(np.any(acc != 0) or np.any(steer != 0) or np.any(np.asarray(plan.residual) != 0))
    out = {
        "t_nodes": dt * np.arange(t + 1),
        "t_steps": dt * np.arange(1, t + 1),
        "t_mid": dt * (np.arange(t) + 0.5),
        "mode": m,
        "has_kbm": has_kbm,
        "acceleration": acc,
        "steering": steer,
        "kbm_speed": kbm_speed(np.asarray(plan.initial_speed), acc, dt=dt),
        "initial_speed": float(np.asarray(plan.initial_speed)),
        "velocity_bias": float(np.asarray(plan.velocity_bias)),
        "plan_speed": finite_difference_speed(plan.chosen, dt=dt),
        "plan_acceleration": finite_difference_acceleration(plan.chosen, dt=dt),
        "baseline_speed": finite_difference_speed(np.asarray(plan.baseline)[m], dt=dt),
    }
    if sample is not None:
        fut = sample.future
        valid = np.asarray(fut.valid, bool)
        # A step's difference needs both of its ends; the origin is always known.
        step_ok = valid & np.concatenate([[True], valid[:-1]])
        gt_v = np.where(step_ok, finite_difference_speed(fut.xy, dt=dt), np.nan)
        out["gt_speed"] = gt_v
        out["gt_acceleration"] = np.diff(gt_v) / dt
        out["gt_steering"] = implied_steering(fut.xy, fut.yaw, step_ok, dt=dt, wheelbase=wheelbase)
    return out


def _step_line(ax, t_nodes, values, **kw):
    # Controls are held over each step: draw them as a staircase.
    return ax.step(t_nodes, np.concatenate([values, values[-1:]]), where="post", **kw)


def plot_profiles(
    axes,
    plan: types.Plan,
    sample: types.Sample | None,
    dt: float,
    *,
    wheelbase: float = kbm.WHEELBASE,
    has_kbm: bool | None = None,
):
    """Speed, acceleration and steering over time for the chosen mode, on three Axes.

    Speed: the KBM's v0' + integral of a (the physics the plan obeys), the
    finite-difference speed of the final trajectory (baseline + residual),
    and the GT's. Acceleration and steering: the chosen mode's bounded
    controls (held per step), the finite-difference acceleration of the
    final trajectory and the GT's acceleration and implied steering.
    Returns the `profiles` dict that was drawn.
    """
    if len(axes) != 3:
        raise ValueError(f"plot_profiles takes 3 Axes (speed, acceleration, steering); got {len(axes)}")
    p = profiles(plan, sample, dt=dt, wheelbase=wheelbase, has_kbm=has_kbm)
    ax_v, ax_a, ax_d = axes
    if p["has_kbm"]:
        ax_v.plot(
            p["t_nodes"],
            p["kbm_speed"],
            color=PLAN_COLOR,
            lw=2.0,
            marker="o",
            ms=3,
            label=f"KBM v0'+\u222ba dt (v0'={p['initial_speed']:.2f}, b_v={p['velocity_bias']:+.2f})",
        )
    ax_v.plot(
        p["t_mid"], p["plan_speed"], color=PLAN_COLOR, lw=1.0, ls="--", marker="s", ms=3, label="plan, finite diff."
    )
    if sample is not None:
        ax_v.plot(p["t_mid"], p["gt_speed"], color=GT_COLOR, lw=1.2, marker=".", label="GT, finite diff.")
    ax_v.set_ylabel("speed (m/s)")
    ax_v.set_title(
        f"profiles of the chosen mode {p['mode']}" + ("" if p["has_kbm"] else " (no KBM: no controls)"), fontsize=9
    )

    if p["has_kbm"]:
        _step_line(ax_a, p["t_nodes"], p["acceleration"], color=PLAN_COLOR, lw=2.0, label="control a")
    ax_a.plot(
        p["t_steps"][:-1],
        p["plan_acceleration"],
        color=PLAN_COLOR,
        lw=1.0,
        ls="--",
        marker="s",
        ms=3,
        label="plan, finite diff.",
    )
    if sample is not None:
        ax_a.plot(p["t_steps"][:-1], p["gt_acceleration"], color=GT_COLOR, lw=1.2, marker=".", label="GT, finite diff.")
    ax_a.set_ylabel("accel. (m/s\u00b2)")

    if p["has_kbm"]:
        _step_line(ax_d, p["t_nodes"], np.degrees(p["steering"]), color=PLAN_COLOR, lw=2.0, label="control \u03b4")
    if sample is not None:
        ax_d.plot(
            p["t_mid"],
            np.degrees(p["gt_steering"]),
            color=GT_COLOR,
            lw=1.2,
            marker=".",
            label="GT, implied atan(L\u0394yaw/\u0394s)",
        )
    ax_d.set_ylabel("steering (deg, +left)")
    ax_d.set_xlabel("time (s)")
    for ax in axes:
        ax.axhline(0.0, color="#999999", lw=0.5)
        ax.set_xlim(0.0, p["t_nodes"][-1])
        ax.grid(True, lw=0.3, alpha=0.5)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best", framealpha=0.85)
    return p
