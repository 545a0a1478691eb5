"""The planner: encoder -> (decision) -> heads -> KBM -> Plan."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import ml_collections
from flax import nnx, struct

from nsjax import types, vocab
from nsjax.model._decision import DecisionEmbedder
from nsjax.model._encoder import VectorEncoder
from nsjax.model._heads import PlanHeads
from nsjax.model._kinematics import ctra_controls, history_kinematics
from nsjax.model._layers import MLP

_FUSIONS = ("add", "concat")


def estimate_initial_speed(history: types.Trajectory) -> jnp.ndarray:
    """Longitudinal speed (...) m/s at t = 0 from the timed ego history alone (no ego status); 0 without history.

    The uneven-gap second-order backward difference with two past poses, the
    last interval's mean speed with one (`history_kinematics`).
    """
    return history_kinematics(history).speed


@struct.dataclass
class StartState:
    """The bicycle model's start: measured speed and the CTRA controls' acceleration and turn rate.

    Attributes:
      speed: (...) m/s, v0 (0 where unknown).
      acceleration: (...) m/s^2.
      yaw_rate: (...) rad/s.
      known: (...) bool; False on a scene's first keyframe without ego
        status, where the planner uses its learned initial speed.
    """

    speed: jnp.ndarray
    acceleration: jnp.ndarray
    yaw_rate: jnp.ndarray
    known: jnp.ndarray


def start_state(sample: types.Sample, *, use_ego_status: bool) -> StartState:
    """From the past poses and their timestamps; from `ego_state` where `use_ego_status` and it is valid."""
    kin = history_kinematics(sample.ego_history)
    out = StartState(speed=kin.speed, acceleration=kin.acceleration, yaw_rate=kin.yaw_rate, known=kin.valid)
    if use_ego_status:
        ok = sample.ego_state.valid
        pick = lambda status, derived: jnp.where(ok, jnp.asarray(status, jnp.float32), derived)
        out = StartState(
            speed=pick(sample.ego_state.speed, out.speed),
            acceleration=pick(sample.ego_state.acceleration, out.acceleration),
            yaw_rate=pick(sample.ego_state.yaw_rate, out.yaw_rate),
            known=out.known | ok,
        )
    return out


def initial_speed(sample: types.Sample, *, use_ego_status: bool) -> jnp.ndarray:
    """v0 (...) m/s measured for the KBM: ego_state.speed where allowed and valid, else from the timed history (0 without)."""
    return start_state(sample, use_ego_status=use_ego_status).speed


def _flatten(tree, batch_ndim: int):
    # An explicit leading size, not -1: ego-only samples hold zero-size leaves (no agents, no map).
    flat = lambda x: jnp.reshape(x, (math.prod(jnp.shape(x)[:batch_ndim]),) + jnp.shape(x)[batch_ndim:])
    return jax.tree.map(flat, tree)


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

    def __init__(
        self, config: ml_collections.ConfigDict, anchors, *, rngs: nnx.Rngs, encoder: nnx.Module | None = None
    ):
        _check_config(config, anchors)
        d = config.d_model
        self.num_modes = vocab.NUM_COMMANDS * config.modes_per_command
        self.d_model = d
        self.use_asp = config.use_asp
        self.use_ego_status = config.use_ego_status
        self.dt = float(config.dt)
        self.use_kbm = config.use_kbm
        self.ctra_prior = config.ctra_prior
        self.prior_acceleration_scale = float(config.prior_acceleration_scale)
        self.prior_kwargs = (
            ("horizon", int(config.horizon)),
            ("dt", float(config.dt)),
            ("wheelbase", float(config.wheelbase)),
            ("a_max", float(config.a_max)),
            ("delta_max", float(config.delta_max)),
        )
        self.fusion = config.decision_fusion
        self.encoder = encoder if encoder is not None else VectorEncoder(config, anchors, rngs=rngs)
        self.action_head = MLP([d, d, vocab.NUM_ACTIONS], rngs=rngs)
        # A scene's first keyframe has no past pose: its speed is learned from the scene and the navigation
        # command (softplus >= 0); without agents or a map the command is all such a frame has.
        self.unknown_speed = MLP([d + vocab.NUM_COMMANDS, d, 1], rngs=rngs)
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

    def start_speed(self, scene: jnp.ndarray, start: StartState, command: jnp.ndarray) -> jnp.ndarray:
        """v0 (B,) m/s: the measured speed, or the one learned from the scene (B, D) and command (B,) where none is measured.

        scene is the mean of Q_plan's modes.
        """
        cmd = jax.nn.one_hot(jnp.clip(command, 0, vocab.NUM_COMMANDS - 1), vocab.NUM_COMMANDS, dtype=scene.dtype)
        learned = jax.nn.softplus(self.unknown_speed(jnp.concatenate([scene, cmd], axis=-1))[..., 0])
        return jnp.where(start.known, start.speed, learned)

    def decode(
        self, q_plan: jnp.ndarray, start: StartState, command: jnp.ndarray, decision: types.Decision | None
    ) -> types.Plan:
        """Q_plan (B, 1, M, D), start state (B,), command (B,), decision (B,) -> Plan (B, ...).

        The decoder behind any encoder: auxiliary action head, the learned
        speed where none is measured, decision conditioning (paths 1 and 2),
        heads, the CTRA prior and the KBM.
        """
        want = (command.shape[0], 1, self.num_modes, self.d_model)
        if q_plan.shape != want:
            raise ValueError(f"encoder returned Q_plan of shape {q_plan.shape}; expected (B, 1, M, D) = {want}")
        q = q_plan[:, 0]
        scene = jnp.mean(q, axis=1)
        # From the scene alone, before the decision enters: a real auxiliary task.
        action_logits = self.action_head(scene)
        v0 = self.start_speed(scene, start, command)
        b_v = jnp.zeros_like(v0)
        if self.use_asp:
            if decision is None:
                raise ValueError("model.use_asp is True but no Decision was given")
            d, b_v = self.decision_embedder(decision, v0, scene)
            q = self.condition(q, d)
        prior = None
        if self.use_kbm and self.ctra_prior:
            accel = jnp.where(start.known, self.prior_acceleration_scale * start.acceleration, 0.0)
            prior = ctra_controls(
                v0 + b_v, accel, jnp.where(start.known, start.yaw_rate, 0.0), **dict(self.prior_kwargs)
            )
        return self.heads(q, v0 + b_v, command, action_logits=action_logits, velocity_bias=b_v, prior=prior)

    def __call__(
        self, sample: types.Sample, decision: types.Decision | None = None, *, deterministic: bool, capacity=None
    ) -> types.Plan:
        """sample, decision with batch dims (...) -> Plan (...).

        capacity: a `RowCapacity` (batch dims (B,)): the encoder encodes only valid tokens (see
        `nsjax.model._rows`); the same plan up to float rounding. Only an encoder that takes `capacity` accepts one.
        """
        with jax.named_scope("planner"):
            batch = tuple(jnp.shape(sample.command))
            if self.use_asp and decision is not None and tuple(jnp.shape(decision.action)) != batch:
                raise ValueError(f"Decision batch dims {jnp.shape(decision.action)} != Sample batch dims {batch}")
            flat = _flatten(sample, len(batch))
            flat_decision = _flatten(decision, len(batch)) if (self.use_asp and decision is not None) else None
            extra = {} if capacity is None else {"capacity": capacity}
            q_plan = self.encoder(flat, deterministic=deterministic, **extra)
            start = start_state(flat, use_ego_status=self.use_ego_status)
            plan = self.decode(q_plan, start, flat.command, flat_decision)
            return _unflatten(plan, batch)
