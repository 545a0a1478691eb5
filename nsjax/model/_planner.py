"""The planner: encoder -> (decision) -> heads -> KBM -> Plan."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from flax import nnx

from nsjax import types, vocab
from nsjax.model._decision import DecisionEmbedder
from nsjax.model._encoder import VectorEncoder
from nsjax.model._heads import PlanHeads
from nsjax.model._layers import MLP

_FUSIONS = ("add", "concat")


@jax.named_scope("estimate_initial_speed")
def estimate_initial_speed(history: types.Trajectory, *, dt: float) -> jnp.ndarray:
    """Longitudinal speed (...) m/s at t = 0 from the ego history alone (no ego status).

    The current pose is the ego-frame origin heading +x; history step -1 is
    at -dt, -2 at -2 dt. With both valid, the second-order backward
    difference v = (3 p0 - 4 p(-dt) + p(-2dt)) / (2 dt) (exact under
    constant acceleration); with only the last, (p0 - p(-dt)) / dt (the mean
    speed of the last interval, lagging dt / 2); with neither, 0. Its x
    component is the speed along the current heading.
    """
    x = history.xy[..., 0]
    v = history.valid
    if x.shape[-1] < 2:
        raise ValueError(f"ego_history needs at least 2 steps to estimate v0; got {x.shape[-1]}")
    x1, x2 = x[..., -1], x[..., -2]
    v1, v2 = v[..., -1], v[..., -2]
    second = (-4.0 * x1 + x2) / (2.0 * dt)
    first = -x1 / dt
    return jnp.where(v1 & v2, second, jnp.where(v1, first, 0.0)).astype(jnp.float32)


def initial_speed(sample: types.Sample, *, dt: float, use_ego_status: bool) -> jnp.ndarray:
    """v0 (...) m/s for the KBM: ego_state.speed where allowed and valid, else from the ego history."""
    v0 = estimate_initial_speed(sample.ego_history, dt=dt)
    if use_ego_status:
        v0 = jnp.where(sample.ego_state.valid, jnp.asarray(sample.ego_state.speed, jnp.float32), v0)
    return v0


def _flatten(tree, batch_ndim: int):
    return jax.tree.map(lambda x: jnp.reshape(x, (-1,) + jnp.shape(x)[batch_ndim:]), tree)


def _unflatten(tree, batch: tuple[int, ...]):
    return jax.tree.map(lambda x: jnp.reshape(x, batch + jnp.shape(x)[1:]), tree)


def _check_config(config: ml_collections.ConfigDict, anchors) -> None:
    k = config.modes_per_command
    want = (vocab.NUM_COMMANDS * k, config.horizon, 2)
    if tuple(jnp.shape(anchors)) != want:
        raise ValueError(
            f"anchors shape {tuple(jnp.shape(anchors))} != (3 * model.modes_per_command, model.horizon, 2) = {want}"
        )
    if config.d_model % config.num_heads:
        raise ValueError(f"model.d_model={config.d_model} is not divisible by model.num_heads={config.num_heads}")
    if config.decision_fusion not in _FUSIONS:
        raise ValueError(f"model.decision_fusion={config.decision_fusion!r}; expected one of {_FUSIONS}")


class Planner(nnx.Module):
    """The neural planner of nsjax.

    `Planner(config.model, anchors, rngs=nnx.Rngs(seed))`, then
    `plan = planner(sample, decision, deterministic=...)`.

    Args:
      config: the `model` config section (`nsjax.model.get_section()`).
      anchors: (3 K, T, 2) m, `fit_mode_anchors` output.
      rngs: parameter and dropout streams.
      encoder: a replacement scene encoder (e.g. a camera backbone):
        `encoder(sample, *, deterministic) -> Q_plan (B, 1, M, D)`;
        default `VectorEncoder(config, anchors)`.
    """

    def __init__(self, config: ml_collections.ConfigDict, anchors, *, rngs: nnx.Rngs, encoder: nnx.Module | None = None):
        _check_config(config, anchors)
        d = config.d_model
        self.num_modes = vocab.NUM_COMMANDS * config.modes_per_command
        self.d_model = d
        self.use_asp = config.use_asp
        self.use_ego_status = config.use_ego_status
        self.dt = float(config.dt)
        self.fusion = config.decision_fusion
        self.encoder = encoder if encoder is not None else VectorEncoder(config, anchors, rngs=rngs)
        self.action_head = MLP([d, d, vocab.NUM_ACTIONS], rngs=rngs)
        if config.use_asp:
            self.decision_embedder = DecisionEmbedder(config, rngs=rngs)
            self.fuse = nnx.Linear(2 * d, d, rngs=rngs) if self.fusion == "concat" else None
        self.heads = PlanHeads(config, rngs=rngs)

    def condition(self, q: jnp.ndarray, d: jnp.ndarray) -> jnp.ndarray:
        """Path 1: q (B, M, D), d (B, D) -> decision-conditioned queries (B, M, D)."""
        d = jnp.broadcast_to(d[:, None, :], q.shape)
        if self.fusion == "add":
            return q + d
        return q + self.fuse(jnp.concatenate([q, d], axis=-1))

    def decode(
        self, q_plan: jnp.ndarray, v0: jnp.ndarray, command: jnp.ndarray, decision: types.Decision | None
    ) -> types.Plan:
        """Q_plan (B, 1, M, D), v0 (B,) m/s, command (B,), decision (B,) -> Plan (B, ...).

        The decoder behind any encoder: auxiliary action head, decision
        conditioning (paths 1 and 2), heads and the KBM.
        """
        want = (command.shape[0], 1, self.num_modes, self.d_model)
        if q_plan.shape != want:
            raise ValueError(f"encoder returned Q_plan of shape {q_plan.shape}; expected (B, 1, M, D) = {want}")
        q = q_plan[:, 0]
        # From the scene alone, before the decision enters: a real auxiliary task.
        action_logits = self.action_head(jnp.mean(q, axis=1))
        b_v = jnp.zeros_like(v0)
        if self.use_asp:
            if decision is None:
                raise ValueError("model.use_asp is True but no Decision was given")
            d, b_v = self.decision_embedder(decision, v0)
            q = self.condition(q, d)
        return self.heads(q, v0 + b_v, command, action_logits=action_logits, velocity_bias=b_v)

    def __call__(self, sample: types.Sample, decision: types.Decision | None = None, *, deterministic: bool) -> types.Plan:
        """sample, decision with batch dims (...) -> Plan (...)."""
        with jax.named_scope("planner"):
            batch = tuple(jnp.shape(sample.command))
            if self.use_asp and decision is not None and tuple(jnp.shape(decision.action)) != batch:
                raise ValueError(f"Decision batch dims {jnp.shape(decision.action)} != Sample batch dims {batch}")
            flat = _flatten(sample, len(batch))
            flat_decision = _flatten(decision, len(batch)) if (self.use_asp and decision is not None) else None
            q_plan = self.encoder(flat, deterministic=deterministic)
            v0 = initial_speed(flat, dt=self.dt, use_ego_status=self.use_ego_status)
            plan = self.decode(q_plan, v0, flat.command, flat_decision)
            return _unflatten(plan, batch)
