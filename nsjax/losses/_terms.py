"""Loss terms: pure functions returning unreduced values and a mask (optax style).

Every function takes arrays with any leading batch dims `...`, returns
`(values, mask)` of the same shape, and leaves the reduction to the caller
(`masked_mean`). Mode layout: mode m belongs to command m // K.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nsjax import vocab


def _command_modes(x: jnp.ndarray, command: jnp.ndarray, axis: int) -> jnp.ndarray:
    """The K entries of the command's modes along `axis` (of size M = 3 K): (..., K, ...)."""
    m = x.shape[axis]
    if m % vocab.NUM_COMMANDS:
        raise ValueError(f"mode axis has size {m}, not a multiple of {vocab.NUM_COMMANDS} commands")
    k = m // vocab.NUM_COMMANDS
    idx = jnp.clip(command, 0, vocab.NUM_COMMANDS - 1)[..., None] * k + jnp.arange(k)  # (..., K)
    idx = idx.reshape(idx.shape + (1,) * (x.ndim - 1 - axis % x.ndim))
    return jnp.take_along_axis(x, idx, axis=axis)


def _check_traj(modes, target, valid) -> None:
    if modes.ndim < 3 or modes.shape[-1] != 2:
        raise ValueError(f"modes must be (..., M, T, 2); got {modes.shape}")
    if target.shape != modes.shape[:-3] + modes.shape[-2:]:
        raise ValueError(f"target shape {target.shape} != modes batch + (T, 2) = {modes.shape[:-3] + modes.shape[-2:]}")
    if valid.shape != target.shape[:-1]:
        raise ValueError(f"valid shape {valid.shape} != target (..., T) {target.shape[:-1]}")


@jax.named_scope("winner_mode")
def winner_mode(modes, target, valid, command) -> jnp.ndarray:
    """(...) index in [0, K) of the command's mode with the smallest mean L2 error over valid steps."""
    _check_traj(modes, target, valid)
    own = _command_modes(modes, command, axis=-3)  # (..., K, T, 2)
    err = jnp.sqrt(jnp.sum((own - target[..., None, :, :]) ** 2, axis=-1) + 1e-12)  # (..., K, T)
    w = valid[..., None, :].astype(err.dtype)
    ade = jnp.sum(err * w, axis=-1) / jnp.maximum(jnp.sum(w, axis=-1), 1.0)
    return jnp.argmin(ade, axis=-1).astype(jnp.int32)


@jax.named_scope("trajectory_regression")
def trajectory_regression(modes, target, valid, command, *, norm: str = "l1", all_modes=None):
    """Winner-takes-all regression within the GT command's modes.

    Where `all_modes` is True (e.g. a frame with no past pose: nothing in its
    input tells its modes apart), every one of the command's K modes is
    regressed instead (the mean error over them), so the mode the scorer picks
    learns the frame's typical motion rather than one WTA cluster of it.

    Args:
      modes: (..., M, T, 2) predicted trajectories.
      target: (..., T, 2) GT future.
      valid: (..., T) bool.
      command: (...) int GT command.
      norm: "l1" (|dx| + |dy|, SparseDrive's plan_reg loss) or "l2" (Euclidean).
      all_modes: optional (...) bool; True: the mean error of all K command modes.

    Returns:
      values (..., T), mask (..., T): the winner's per-step error (or the modes' mean where all_modes).
    """
    if norm not in ("l1", "l2"):
        raise ValueError(f"trajectory_regression norm={norm!r}; expected 'l1' or 'l2'")
    winner = winner_mode(modes, target, valid, command)
    own = _command_modes(modes, command, axis=-3)  # (..., K, T, 2)
    diff = own - target[..., None, :, :]
    if norm == "l1":
        per_mode = jnp.sum(jnp.abs(diff), axis=-1)  # (..., K, T)
    else:
        per_mode = jnp.sqrt(jnp.sum(diff**2, axis=-1) + 1e-12)
    values = jnp.take_along_axis(per_mode, winner[..., None, None], axis=-2)[..., 0, :]
    if all_modes is not None:
        values = jnp.where(jnp.asarray(all_modes)[..., None], jnp.mean(per_mode, axis=-2), values)
    return jnp.where(valid, values, 0.0), valid


@jax.named_scope("focal_mode_classification")
def focal_mode_classification(mode_logits, modes, target, valid, command, *, gamma: float = 2.0):
    """Softmax focal loss -(1 - p_t)^gamma log p_t over the GT command's K modes, target the WTA winner.

    Args:
      mode_logits: (..., M); modes, target, valid, command as in `trajectory_regression`.

    Returns:
      values (...), mask (...) (samples with at least one valid future step).
    """
    winner = winner_mode(modes, target, valid, command)
    logp = jax.nn.log_softmax(_command_modes(mode_logits, command, axis=-1), axis=-1)  # (..., K)
    logp_t = jnp.take_along_axis(logp, winner[..., None], axis=-1)[..., 0]
    values = -((1.0 - jnp.exp(logp_t)) ** gamma) * logp_t
    mask = jnp.any(valid, axis=-1)
    return jnp.where(mask, values, 0.0), mask


@jax.named_scope("anisotropic_residual")
def anisotropic_residual(residual, *, longitudinal_weight: float = 1.0, lateral_weight: float = 10.0):
    """w_x |r_x| + w_y |r_y| per mode and step; y (lateral) weighted above x (longitudinal).

    Lateral is the ego-frame y axis (docs/design.md, "Conventions").

    Args:
      residual: (..., M, T, 2) m.

    Returns:
      values (..., M, T), mask (..., M, T) (all True).
    """
    values = longitudinal_weight * jnp.abs(residual[..., 0]) + lateral_weight * jnp.abs(residual[..., 1])
    return values, jnp.ones(values.shape, bool)


@jax.named_scope("control_smoothness")
def control_smoothness(controls, *, acceleration_weight: float = 1.0, steering_weight: float = 1.0):
    """w_a (a[t+1] - a[t])^2 + w_delta (delta[t+1] - delta[t])^2.

    Args:
      controls: (..., M, T, 2) (a m/s^2, delta rad).

    Returns:
      values (..., M, T - 1), mask (..., M, T - 1) (all True).
    """
    diff = controls[..., 1:, :] - controls[..., :-1, :]
    values = acceleration_weight * diff[..., 0] ** 2 + steering_weight * diff[..., 1] ** 2
    return values, jnp.ones(values.shape, bool)


@jax.named_scope("action_classification")
def action_classification(action_logits, action, valid):
    """Cross-entropy of the auxiliary action head against the ASP decision's action.

    Args:
      action_logits: (..., NUM_ACTIONS); action: (...) int; valid: (...) bool.

    Returns:
      values (...), mask (...) = valid.
    """
    if action_logits.shape[:-1] != action.shape:
        raise ValueError(f"action_logits batch {action_logits.shape[:-1]} != action shape {action.shape}")
    logp = jax.nn.log_softmax(action_logits, axis=-1)
    safe = jnp.clip(action, 0, action_logits.shape[-1] - 1)
    values = -jnp.take_along_axis(logp, safe[..., None], axis=-1)[..., 0]
    return jnp.where(valid, values, 0.0), valid


def masked_mean(values, mask) -> jnp.ndarray:
    """sum(values * mask) / max(sum(mask), 1): 0 when nothing is valid, gradients finite."""
    m = mask.astype(values.dtype)
    return jnp.sum(jnp.where(mask, values, 0.0)) / jnp.maximum(jnp.sum(m), 1.0)
