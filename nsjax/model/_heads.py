"""Output heads and the pure functions that turn their outputs into a Plan."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from flax import nnx

from nsjax import kbm, types, vocab
from nsjax.model._layers import MLP, SMALL_INIT, TINY_INIT


def mode_commands(num_modes: int) -> jnp.ndarray:
    """(M,) command code of each mode: mode m belongs to command m // K."""
    if num_modes % vocab.NUM_COMMANDS:
        raise ValueError(f"number of modes {num_modes} is not a multiple of {vocab.NUM_COMMANDS} commands")
    return jnp.arange(num_modes) // (num_modes // vocab.NUM_COMMANDS)


@jax.named_scope("select_mode")
def select_mode(mode_logits: jnp.ndarray, command: jnp.ndarray) -> jnp.ndarray:
    """Index (...) of the highest-scoring mode among the command's modes; mode_logits (..., M)."""
    own = mode_commands(mode_logits.shape[-1]) == command[..., None]
    return jnp.argmax(jnp.where(own, mode_logits, -jnp.inf), axis=-1).astype(jnp.int32)


@jax.named_scope("kbm_decode")
def kbm_trajectories(
    controls_raw, residual_raw, v0, *, a_max, delta_max, residual_scale, dt, wheelbase, substeps, prior=None
):
    """Bounded controls -> KBM baseline -> + lambda tanh(r).

    Args:
      controls_raw: (..., M, T, 2) unbounded (a, delta).
      residual_raw: (..., M, T, 2) unbounded residual.
      v0: (...) m/s, initial speed (v0' = v0 + b_v) at the ego-frame origin, heading +x.
      prior: optional (..., T, 2) controls (e.g. `ctra_controls`) the head
        starts from: controls = bound(raw + unbound(prior)), so raw = 0
        (an untrained head) reproduces the prior and the bounds still hold.

    Returns:
      controls (..., M, T, 2), baseline (..., M, T, 2), residual (..., M, T, 2).
    """
    if prior is not None:
        controls_raw = controls_raw + kbm.unbound_controls(prior, a_max=a_max, delta_max=delta_max)[..., None, :, :]
    controls = kbm.bound_controls(controls_raw, a_max=a_max, delta_max=delta_max)
    zero = jnp.zeros_like(v0)
    state0 = jnp.stack([zero, zero, v0, zero], axis=-1)[..., None, :]
    state0 = jnp.broadcast_to(state0, controls.shape[:-2] + (4,))
    states = kbm.rollout(state0, controls, dt=dt, wheelbase=wheelbase, substeps=substeps)
    residual = residual_scale * jnp.tanh(residual_raw)
    return controls, states[..., :2], residual


def make_plan(
    *, controls, baseline, residual, mode_logits, action_logits, command, initial_speed, velocity_bias
) -> types.Plan:
    """Assembles the Plan and picks the command's best mode (shapes as in `types.Plan`)."""
    modes = baseline + residual
    chosen_mode = select_mode(mode_logits, command)
    chosen = jnp.take_along_axis(modes, chosen_mode[..., None, None, None], axis=-3)[..., 0, :, :]
    return types.Plan(
        modes=modes,
        mode_logits=mode_logits,
        controls=types.Controls.from_array(controls),
        baseline=baseline,
        residual=residual,
        chosen=chosen,
        chosen_mode=chosen_mode,
        action_logits=action_logits,
        initial_speed=initial_speed,
        velocity_bias=velocity_bias,
    )


class PlanHeads(nnx.Module):
    """Per-mode heads on Q_plan: controls + residual (KBM) or displacements (baseline), and mode logits."""

    def __init__(self, config: ml_collections.ConfigDict, *, rngs: nnx.Rngs):
        d, t = config.d_model, config.horizon
        self.horizon = t
        self.use_kbm = config.use_kbm
        # A tuple, not a dict: module attributes end up in the (hashable) graphdef.
        self.kbm_kwargs = (
            ("a_max", float(config.a_max)),
            ("delta_max", float(config.delta_max)),
            ("residual_scale", float(config.residual_scale)),
            ("dt", float(config.dt)),
            ("wheelbase", float(config.wheelbase)),
            ("substeps", int(config.kbm_substeps)),
        )
        if config.use_kbm:
            self.controls = MLP([d, d, t * 2], out_init=TINY_INIT if config.ctra_prior else SMALL_INIT, rngs=rngs)
            self.residual = MLP([d, d, t * 2], out_init=SMALL_INIT, rngs=rngs)
        else:
            self.displacement = MLP([d, d, t * 2], rngs=rngs)
        self.score = MLP([d, d, 1], rngs=rngs)

    def __call__(
        self, q: jnp.ndarray, v0: jnp.ndarray, command: jnp.ndarray, *, action_logits, velocity_bias, prior=None
    ) -> types.Plan:
        """q (B, M, D) decision-conditioned queries, v0 (B,) the initial speed v0', prior (B, T, 2) controls -> Plan (B, ...)."""
        with jax.named_scope("plan_heads"):
            shape = q.shape[:-1] + (self.horizon, 2)
            logits = self.score(q)[..., 0]
            if self.use_kbm:
                controls, baseline, residual = kbm_trajectories(
                    self.controls(q).reshape(shape),
                    self.residual(q).reshape(shape),
                    v0,
                    prior=prior,
                    **dict(self.kbm_kwargs),
                )
            else:
                # Per-step displacements summed into positions (SparseDrive's plan_reg).
                baseline = jnp.cumsum(self.displacement(q).reshape(shape), axis=-2)
                controls = jnp.zeros_like(baseline)
                residual = jnp.zeros_like(baseline)
            return make_plan(
                controls=controls,
                baseline=baseline,
                residual=residual,
                mode_logits=logits,
                action_logits=action_logits,
                command=command,
                initial_speed=v0,
                velocity_bias=velocity_bias,
            )
