"""Decision embedder: the arbitrated (Action, Speed) enters the planner twice.

Path 1 (spatial shape): learned embeddings of Action and Speed, summed and
passed through an MLP, give d (B, D), added to (or fused with) Q_plan.
Path 2 (speed profile): a velocity bias b_v on the bicycle model's initial
speed, v0' = v0 + b_v. Each speed level has a physical target speed
(`config.SPEED_TARGETS`: zero 0, creep 1.5, slow 4, normal 8, fast 12 m/s;
"current" means keep v0). A learned gate g(d) in (0, 1) sets how far the
initial speed moves toward the target:

    b_v = sigmoid(g(d)) * clip(v_target - v0, -b_max, b_max),   b_v = 0 for "current",

so b_v is bounded, zero where no decision is available, and its sign always
points toward the decided speed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from flax import nnx

from nsjax import types, vocab
from nsjax.model._layers import MLP, Embedding

_CURRENT = vocab.code("speed", "current")
GATE_BIAS_INIT = -4.0  # sigmoid(-4) = 0.018: the bias starts at 2 % of the pull


def speed_target_table(speed_targets) -> tuple[float, ...]:
    """Target speed (m/s) per `vocab.SPEEDS` code; "current" gets 0 (unused). Unknown or missing levels raise."""
    targets = dict(speed_targets)
    expected = set(vocab.SPEEDS) - {"current"}
    if set(targets) != expected:
        raise ValueError(f"model.speed_targets must name exactly {sorted(expected)}; got {sorted(targets)}")
    return tuple(0.0 if s == "current" else float(targets[s]) for s in vocab.SPEEDS)


@jax.named_scope("velocity_bias")
def velocity_bias(gate_logit, speed, v0, valid, *, targets: tuple[float, ...], max_bias: float) -> jnp.ndarray:
    """b_v (...) m/s = sigmoid(gate_logit) * clip(target[speed] - v0, +-max_bias); 0 for "current" or invalid."""
    table = jnp.asarray(targets, jnp.result_type(v0, jnp.float32))
    speed = jnp.clip(speed, 0, len(targets) - 1)
    pull = jnp.clip(table[speed] - v0, -max_bias, max_bias)
    bias = jax.nn.sigmoid(gate_logit) * pull
    return jnp.where(valid & (speed != _CURRENT), bias, 0.0)


class DecisionEmbedder(nnx.Module):
    """Decision (B,), v0 (B,) and a scene summary (B, D) -> d (B, D) and b_v (B,) m/s."""

    def __init__(self, config: ml_collections.ConfigDict, *, rngs: nnx.Rngs):
        d = config.d_model
        self.targets = speed_target_table(config.speed_targets)
        self.max_bias = float(config.max_velocity_bias)
        self.action = Embedding(vocab.NUM_ACTIONS, d, rngs=rngs)
        self.speed = Embedding(vocab.NUM_SPEEDS, d, rngs=rngs)
        self.mlp = MLP([d, d, d], rngs=rngs)
        self.velocity_scale = float(config.velocity_scale)
        self.gate = MLP([2 * d + 1, d, 1], rngs=rngs)
        last = self.gate.layers[-1]
        last.bias[...] = jnp.full_like(last.bias[...], GATE_BIAS_INIT)

    def __call__(
        self, decision: types.Decision, v0: jnp.ndarray, scene: jnp.ndarray
    ) -> tuple[jnp.ndarray, jnp.ndarray]:
        with jax.named_scope("decision_embedder"):
            action = jnp.clip(decision.action, 0, vocab.NUM_ACTIONS - 1)
            speed = jnp.clip(decision.speed, 0, vocab.NUM_SPEEDS - 1)
            d = self.mlp(self.action(action) + self.speed(speed))
            d = jnp.where(decision.valid[..., None], d, 0.0)
            gate_in = jnp.concatenate(
                [d, scene.astype(d.dtype), (v0 / self.velocity_scale)[..., None].astype(d.dtype)], axis=-1
            )
            b_v = velocity_bias(
                self.gate(gate_in)[..., 0],
                decision.speed,
                v0,
                decision.valid,
                targets=self.targets,
                max_bias=self.max_bias,
            )
            return d, b_v
