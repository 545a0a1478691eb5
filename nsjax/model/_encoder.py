"""Perception encoder: a sample's vector scene -> the planning query Q_plan.

Scene tokens: one ego token (timed ego history, optionally the kinematics
derived from it and the source's ego status), one token
per agent box and one per map polyline (a PointNet over its vertices). A few
self-attention blocks mix them. The M = 3 * K mode queries start from a
learned per-mode embedding plus an embedding of the mode's k-means anchor
plus the ego token, and attend to each other and to the scene tokens.

Any module with `__call__(sample, *, deterministic) -> (B, 1, M, D)` can
replace `VectorEncoder` in `Planner(..., encoder=...)` (e.g. a camera
backbone with SparseDrive's instance decoder, seeding its mode queries from
the same anchors): the rest of the planner only sees Q_plan.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from flax import nnx

from nsjax import types, vocab
from nsjax.model import _rows
from nsjax.model._kinematics import HistoryKinematics, history_kinematics, history_step_features
from nsjax.model._layers import MLP, Attention, Embedding, FeedForward

AGENT_FEATURES = 2 + 2 + 2 + 2 + vocab.NUM_CATEGORIES  # centre, size, (cos, sin) yaw, velocity, category
VERTEX_FEATURES = 2 + 2 + 1  # position, step to the next vertex, valid
EGO_STATUS_FEATURES = 4  # speed, acceleration, yaw rate, valid
HISTORY_STEP_FEATURES = 2 + 2 + 1 + 4  # position, (cos, sin) yaw, valid, interval velocity / time / valid
_NEG = -1e9  # masked max-pool fill; finite so gradients stay finite


class ModeAnchors(nnx.Variable):
    """(M, T, 2) m, fixed k-means anchors: state, not trained (not an nnx.Param)."""


class _Block(nnx.Module):
    """Self-attention [+ cross-attention] + feed-forward, pre-norm."""

    def __init__(self, d: int, num_heads: int, hidden: int, dropout: float, *, cross: bool, rngs: nnx.Rngs):
        self.self_attn = Attention(d, num_heads, dropout, cross=False, rngs=rngs)
        self.cross_attn = Attention(d, num_heads, dropout, cross=True, rngs=rngs) if cross else None
        self.ffn = FeedForward(d, hidden, dropout, rngs=rngs)

    def __call__(
        self,
        x,
        x_valid,
        memory=None,
        memory_valid=None,
        *,
        deterministic: bool,
        memory_layout: _rows.RowLayout | None = None,
    ):
        """x (B, Q, D); memory (B, N, D), or its packed rows (R, D) with their `memory_layout`."""
        x = self.self_attn(x, None, x_valid, deterministic=deterministic)
        if self.cross_attn is not None and memory_layout is None:
            x = self.cross_attn(x, memory, memory_valid, deterministic=deterministic)
        elif self.cross_attn is not None:
            x = self.cross_attn.packed_cross(x, memory, memory_layout, memory_valid, deterministic=deterministic)
        return self.ffn(x, deterministic=deterministic)

    def packed(self, rows, layout: _rows.RowLayout, valid, *, deterministic: bool):
        """A self-attention block of the grid valid (B, N) on its packed rows (R, D) -> (R, D)."""
        rows = self.self_attn.packed_self(rows, layout, valid, deterministic=deterministic)
        return self.ffn.packed(rows, layout, deterministic=deterministic)


def agent_features(
    agents: types.Agents, *, position_scale: float, size_scale: float, velocity_scale: float
) -> jnp.ndarray:
    """(B, A, AGENT_FEATURES), zero where the agent is invalid."""
    b = agents.boxes
    feats = jnp.concatenate(
        [
            b.center / position_scale,
            b.size / size_scale,
            jnp.stack([jnp.cos(b.yaw), jnp.sin(b.yaw)], axis=-1),
            agents.velocity / velocity_scale,
            jax.nn.one_hot(agents.category, vocab.NUM_CATEGORIES),
        ],
        axis=-1,
    )
    return jnp.where(agents.valid[..., None], feats, 0.0)


def vertex_features(polylines: types.Polylines, *, position_scale: float, size_scale: float) -> jnp.ndarray:
    """(B, P, V, VERTEX_FEATURES), zero at invalid vertices."""
    pts, valid = polylines.points, polylines.valid
    step = jnp.concatenate([pts[..., 1:, :] - pts[..., :-1, :], jnp.zeros_like(pts[..., :1, :])], axis=-2)
    step_valid = jnp.concatenate([valid[..., 1:] & valid[..., :-1], jnp.zeros_like(valid[..., :1])], axis=-1)
    feats = jnp.concatenate(
        [
            pts / position_scale,
            jnp.where(step_valid[..., None], step / size_scale, 0.0),
            valid[..., None].astype(pts.dtype),
        ],
        axis=-1,
    )
    return jnp.where(valid[..., None], feats, 0.0)


def ego_features(
    history: types.Trajectory,
    ego_state: types.EgoState,
    kinematics: HistoryKinematics,
    *,
    use_ego_status: bool,
    use_history_kinematics: bool,
    position_scale: float,
    velocity_scale: float,
    acceleration_scale: float,
    time_scale: float,
) -> jnp.ndarray:
    """(B, H * 8 [+ 4] [+ 4]) ego token input.

    Per past pose: position, (cos, sin) yaw, valid, then the interval to the
    next pose: velocity over the real gap, time offset, valid
    (`history_step_features`). Optionally the kinematics derived from those
    poses (speed, acceleration, yaw rate, valid: nothing the history does not
    hold) and the source's ego status (`ego_state`: a CAN bus where there is one).
    """
    v = history.valid[..., None]
    per_step = jnp.concatenate(
        [
            history.xy / position_scale,
            jnp.stack([jnp.cos(history.yaw), jnp.sin(history.yaw)], -1),
            v.astype(jnp.float32),
            history_step_features(history, velocity_scale=velocity_scale, time_scale=time_scale),
        ],
        axis=-1,
    )
    per_step = jnp.where(v, per_step, 0.0)
    feats = [per_step.reshape(per_step.shape[:-2] + (-1,))]
    if use_history_kinematics:
        kin = jnp.stack(
            [
                kinematics.speed / velocity_scale,
                kinematics.acceleration / acceleration_scale,
                kinematics.yaw_rate,
                kinematics.valid.astype(jnp.float32),
            ],
            axis=-1,
        )
        feats.append(jnp.where(kinematics.valid[..., None], kin, 0.0))
    if use_ego_status:
        status = jnp.stack(
            [
                ego_state.speed / velocity_scale,
                ego_state.acceleration / acceleration_scale,
                ego_state.yaw_rate,
                ego_state.valid.astype(jnp.float32),
            ],
            axis=-1,
        )
        feats.append(jnp.where(ego_state.valid[..., None], status, 0.0))
    return jnp.concatenate(feats, axis=-1).astype(jnp.float32)


class VectorEncoder(nnx.Module):
    """Agents, map polylines and ego history -> Q_plan (B, 1, M, D).

    Args:
      config: the `model` config section.
      anchors: (M, T, 2) m, k-means mode anchors (`fit_mode_anchors`).
    """

    def __init__(self, config: ml_collections.ConfigDict, anchors, *, rngs: nnx.Rngs):
        d = config.d_model
        hidden = config.mlp_ratio * d
        anchors = jnp.asarray(anchors, jnp.float32)
        self.num_modes, self.horizon = anchors.shape[0], anchors.shape[1]
        self.history_steps = config.history_steps
        self.use_ego_status = config.use_ego_status
        self.use_history_kinematics = config.use_history_kinematics
        self.time_scale = float(config.history_steps * config.dt)
        self.position_scale = float(config.position_scale)
        self.size_scale = float(config.size_scale)
        self.velocity_scale = float(config.velocity_scale)
        self.acceleration_scale = float(config.acceleration_scale)
        ego_in = HISTORY_STEP_FEATURES * config.history_steps + (EGO_STATUS_FEATURES if config.use_ego_status else 0)
        ego_in += EGO_STATUS_FEATURES if config.use_history_kinematics else 0
        self.ego_mlp = MLP([ego_in, d, d], rngs=rngs)
        self.agent_mlp = MLP([AGENT_FEATURES, d, d], rngs=rngs)
        # Per-vertex work dominates the encoder (P * V vertices): keep it at width D / 2, widen after pooling.
        self.vertex_mlp = MLP([VERTEX_FEATURES, d // 2, d // 2], rngs=rngs)
        self.map_kind = Embedding(vocab.NUM_MAP_KINDS, d // 2, rngs=rngs)
        self.map_out = nnx.Linear(d // 2, d, rngs=rngs)
        self.token_type = Embedding(3, d, rngs=rngs)  # ego, agent, map
        self.scene_blocks = nnx.List(
            [
                _Block(d, config.num_heads, hidden, config.dropout, cross=False, rngs=rngs)
                for _ in range(config.scene_layers)
            ]
        )
        self.anchors = ModeAnchors(anchors)
        self.anchor_mlp = MLP([self.horizon * 2, d, d], rngs=rngs)
        self.mode_embed = nnx.Param(nnx.initializers.normal(0.02)(rngs.params(), (self.num_modes, d)))
        self.decoder_blocks = nnx.List(
            [
                _Block(d, config.num_heads, hidden, config.dropout, cross=True, rngs=rngs)
                for _ in range(config.decoder_layers)
            ]
        )
        self.out_norm = nnx.LayerNorm(d, rngs=rngs)

    def _check(self, sample: types.Sample) -> None:
        h = sample.ego_history.valid.shape[-1]
        if h != self.history_steps:
            raise ValueError(f"Sample.ego_history has {h} steps; model.history_steps is {self.history_steps}")
        if sample.agents.velocity.shape[-1:] != (2,):
            raise ValueError(f"Sample.agents.velocity must be (B, A, 2); got {sample.agents.velocity.shape}")
        if sample.map.points.ndim != 4:
            raise ValueError(f"Sample.map.points must be (B, P, V, 2); got {sample.map.points.shape}")

    def ego_token(self, sample: types.Sample) -> jnp.ndarray:
        """-> the ego token (B, D) before its token-type embedding."""
        with jax.named_scope("ego_encoder"):
            return self.ego_mlp(
                ego_features(
                    sample.ego_history,
                    sample.ego_state,
                    history_kinematics(sample.ego_history),
                    use_ego_status=self.use_ego_status,
                    use_history_kinematics=self.use_history_kinematics,
                    position_scale=self.position_scale,
                    velocity_scale=self.velocity_scale,
                    acceleration_scale=self.acceleration_scale,
                    time_scale=self.time_scale,
                )
            )

    def agent_tokens(self, agents: types.Agents) -> jnp.ndarray:
        """agents (B, A) -> agent tokens (B, A, D), token type included."""
        with jax.named_scope("agent_encoder"):
            feats = agent_features(
                agents,
                position_scale=self.position_scale,
                size_scale=self.size_scale,
                velocity_scale=self.velocity_scale,
            )
            return self.agent_mlp(feats) + self.token_type(jnp.ones((1,), jnp.int32))

    def polyline_tokens(
        self, polylines: types.Polylines, capacity: types.RowCapacity | None = None
    ) -> tuple[jnp.ndarray, jnp.ndarray]:
        """polylines (B, P, V) -> polyline tokens (B, P, D), token type included, and their valid mask (B, P).

        With a `capacity`, only the valid polylines are encoded (packed rows); an invalid one's token is then
        its token type alone (it is never a valid key either way)."""
        with jax.named_scope("polyline_encoder"):
            feats = vertex_features(polylines, position_scale=self.position_scale, size_scale=self.size_scale)
            kind = jnp.clip(polylines.kind, 0, vocab.NUM_MAP_KINDS - 1)
            poly_valid = jnp.any(polylines.valid, axis=-1)
            point_valid = polylines.valid
            if capacity is not None:
                layout = _rows.row_layout(poly_valid, groups=capacity.groups, capacity=capacity.polylines)
                feats, kind, point_valid = (_rows.gather_rows(x, layout) for x in (feats, kind, point_valid))
            pooled = jnp.max(jnp.where(point_valid[..., None], self.vertex_mlp(feats), _NEG), axis=-2)
            pooled = jnp.where(jnp.any(point_valid, axis=-1)[..., None], pooled, 0.0)
            polys = self.map_out(jax.nn.relu(pooled + self.map_kind(kind)))
            if capacity is not None:
                polys = _rows.scatter_rows(polys, layout)
            return polys + self.token_type(jnp.full((1,), 2, jnp.int32)), poly_valid

    def mix_scene(
        self, tokens: jnp.ndarray, valid: jnp.ndarray, *, deterministic: bool, layout: _rows.RowLayout | None = None
    ) -> jnp.ndarray:
        """Scene self-attention: tokens (B, N, D), valid (B, N) -> tokens (B, N, D); with a `layout`, the tokens'
        packed rows (R, D) -> (R, D)."""
        with jax.named_scope("scene_attention"):
            for block in self.scene_blocks:
                if layout is None:
                    tokens = block(tokens, valid, deterministic=deterministic)
                else:
                    tokens = block.packed(tokens, layout, valid, deterministic=deterministic)
            return tokens

    def decode_modes(
        self,
        ego: jnp.ndarray,
        tokens: jnp.ndarray,
        valid: jnp.ndarray,
        *,
        deterministic: bool,
        layout: _rows.RowLayout | None = None,
    ) -> jnp.ndarray:
        """Mode queries from the anchors and the ego token (B, D), attending to the scene tokens (B, N, D) -> Q_plan (B, 1, M, D).

        With a `layout`, tokens are the scene's packed rows (R, D)."""
        with jax.named_scope("decoder_attention"):
            anchors = self.anchors.get_value() / self.position_scale
            q = self.mode_embed[...] + self.anchor_mlp(anchors.reshape(self.num_modes, -1))
            q = q[None] + ego[:, None, :]
            q_valid = jnp.ones(q.shape[:2], bool)
            for block in self.decoder_blocks:
                q = block(q, q_valid, tokens, valid, deterministic=deterministic, memory_layout=layout)
            return self.out_norm(q)[:, None]

    def scene_tokens(
        self, sample: types.Sample, *, deterministic: bool
    ) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """-> ego token (B, D), scene tokens (B, 1 + A + P, D) after the scene attention, and their valid mask."""
        ego, tokens, valid = self.input_tokens(sample)
        return ego, self.mix_scene(tokens, valid, deterministic=deterministic), valid

    def input_tokens(
        self, sample: types.Sample, capacity: types.RowCapacity | None = None
    ) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """-> ego token (B, D), scene tokens (B, 1 + A + P, D) before the scene attention, and their valid mask.

        A store without agents (A = 0) or without a map (P = 0), such as the
        ego-only nuScenes trajectories, has no such tokens: nothing is
        encoded for them (shapes are static, so this is decided at trace time).
        """
        self._check(sample)
        ego = self.ego_token(sample)
        tokens = [ego[:, None, :] + self.token_type(jnp.zeros((1,), jnp.int32))]
        valid = [jnp.ones(ego.shape[:1] + (1,), bool)]
        if sample.agents.valid.shape[-1]:
            tokens.append(self.agent_tokens(sample.agents))
            valid.append(sample.agents.valid)
        if sample.map.valid.shape[-2]:
            polys, poly_valid = self.polyline_tokens(sample.map, capacity)
            tokens.append(polys)
            valid.append(poly_valid)
        return ego, jnp.concatenate(tokens, axis=1), jnp.concatenate(valid, axis=1)

    def __call__(
        self, sample: types.Sample, *, deterministic: bool, capacity: types.RowCapacity | None = None
    ) -> jnp.ndarray:
        """sample with batch dims (B,) -> Q_plan (B, 1, M, D).

        capacity: encode only the valid tokens, packed into that many rows per batch group (`nsjax.model._rows`):
        the same Q_plan up to float rounding, less work where the batch holds padding."""
        with jax.named_scope("vector_encoder"):
            if capacity is None:
                ego, tokens, valid = self.scene_tokens(sample, deterministic=deterministic)
                return self.decode_modes(ego, tokens, valid, deterministic=deterministic)
            ego, tokens, valid = self.input_tokens(sample, capacity)
            layout = _rows.row_layout(valid, groups=capacity.groups, capacity=capacity.tokens)
            rows = self.mix_scene(_rows.gather_rows(tokens, layout), valid, deterministic=deterministic, layout=layout)
            return self.decode_modes(ego, rows, valid, deterministic=deterministic, layout=layout)
