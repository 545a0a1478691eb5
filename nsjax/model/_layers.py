"""Small building blocks shared by the encoder, the embedder and the heads."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from nsjax.model import _rows

# Output layers of the regression heads start small, so an untrained planner
# predicts near-zero controls / residuals / displacements instead of noise.
SMALL_INIT = nnx.initializers.variance_scaling(0.01, "fan_in", "truncated_normal")
# The control head on top of a physics prior starts smaller still: the untrained planner is the prior
# (raw controls ~1e-3, i.e. ~0.01 m/s^2), yet every weight has a gradient from the first step.
TINY_INIT = nnx.initializers.variance_scaling(1e-6, "fan_in", "truncated_normal")


def _as_rows(x: jnp.ndarray) -> jnp.ndarray:
    """(..., F) -> (N, F) with N the product of the leading dims (an explicit size: zero-size inputs stay valid).

    XLA:CPU runs a dense layer's backward several times faster on a 2-D
    operand than on an N-D one (the kernel gradient then contracts one axis,
    not all leading ones): benchmarks/bench_profile.py measured the polyline
    encoder's backward at over 10x its forward before this.
    """
    return jnp.reshape(x, (math.prod(x.shape[:-1]), x.shape[-1]))


class MLP(nnx.Module):
    """Linear -> ReLU -> ... -> Linear over the last axis (run on the rows of a 2-D view)."""

    def __init__(self, features: list[int] | tuple[int, ...], *, rngs: nnx.Rngs, out_init=None):
        layers = []
        for i, (fan_in, fan_out) in enumerate(zip(features[:-1], features[1:])):
            last = i == len(features) - 2
            kwargs = {"kernel_init": out_init} if (last and out_init is not None) else {}
            layers.append(nnx.Linear(fan_in, fan_out, rngs=rngs, **kwargs))
        self.layers = nnx.List(layers)

    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        lead = x.shape[:-1]
        x = _as_rows(x)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = jax.nn.relu(x)
        return jnp.reshape(x, lead + x.shape[-1:])


class FeedForward(nnx.Module):
    def __init__(self, d: int, hidden: int, dropout: float, *, rngs: nnx.Rngs):
        self.norm = nnx.LayerNorm(d, rngs=rngs)
        self.up = nnx.Linear(d, hidden, rngs=rngs)
        self.down = nnx.Linear(hidden, d, rngs=rngs)
        self.drop = nnx.Dropout(dropout, rngs=rngs)

    def __call__(self, x, *, deterministic: bool):
        h = self._hidden(_as_rows(x))
        return x + self.drop(jnp.reshape(h, x.shape), deterministic=deterministic)

    def packed(self, rows, layout: _rows.RowLayout, *, deterministic: bool):
        """`__call__` of the padded grid (B, N, D) on its packed rows (R, D), the same dropout mask."""
        h = self._hidden(rows)
        if not deterministic and self.drop.rate > 0.0:
            h = _rows.dropout_rows(h, layout, rate=self.drop.rate, key=self.drop.rngs())
        return rows + h

    def _hidden(self, rows):
        """(R, D) -> (R, D): norm, up, GELU, down."""
        return self.down(jax.nn.gelu(self.up(self.norm(rows))))


# Added to the logits of masked keys: their weight underflows to exactly 0 (as with Flax's finfo.min), finite so no
# inf - inf appears. Every row keeps a valid key (the ego token), so no row is all masked.
MASKED_LOGIT = -1e9


def heads_major_attention(
    query, key, value, mask, *, dropout_rng, dropout_rate: float, broadcast_dropout: bool, deterministic: bool
):
    """What `nnx.dot_product_attention` computes (same numbers, same dropout mask) with the heads axis moved in
    front of the positions first: query (..., Q, H, d), key / value (..., K, H, d), mask broadcastable to
    (..., H, Q, K) bool -> (..., Q, H, d).

    XLA:CPU runs the two batched contractions faster when each head's (positions, d) block is contiguous, and
    fuses an additive mask into the softmax where it runs a select as a pass of its own: at batch 32, 8 heads
    of 16, 161 tokens the weights-times-values product took 6.6 ms against 15.9 ms in Flax's (..., K, H, d)
    layout, and a scene block's forward 31 ms against 110 ms; with `Attention`'s 2-D projections the train
    step at `make train`'s config ran 123 against 112 samples/s (2 cores, one process, alternating blocks).
    """
    q, k, v = (jnp.swapaxes(x, -3, -2) for x in (query, key, value))  # (..., H, N, d)
    dtype = q.dtype
    q = q / jnp.sqrt(q.shape[-1]).astype(dtype)
    logits = jnp.einsum("...hqd,...hkd->...hqk", q, k)
    logits = logits + jnp.where(mask, 0.0, MASKED_LOGIT).astype(dtype)  # additive, not a select (see above)
    weights = jax.nn.softmax(logits).astype(dtype)
    if not deterministic and dropout_rate > 0.0:
        keep_prob = 1.0 - dropout_rate
        # Flax's mask: one (Q, K) draw broadcast over batch and heads (or one per weight)
        shape = (1,) * (weights.ndim - 2) + weights.shape[-2:] if broadcast_dropout else weights.shape
        keep = jax.random.bernoulli(dropout_rng, keep_prob, shape)
        weights = weights * (keep.astype(dtype) / jnp.asarray(keep_prob, dtype=dtype))
    out = jnp.einsum("...hqk,...hkd->...hqd", weights, v)
    return jnp.swapaxes(out, -3, -2)


class Attention(nnx.Module):
    """Pre-norm residual multi-head attention; keys masked by `key_valid`."""

    def __init__(self, d: int, num_heads: int, dropout: float, *, cross: bool, rngs: nnx.Rngs):
        self.norm_q = nnx.LayerNorm(d, rngs=rngs)
        self.norm_kv = nnx.LayerNorm(d, rngs=rngs) if cross else None
        # Holds the parameters and the dropout stream; `_attend` computes its call (its own call is never made).
        self.attn = nnx.MultiHeadAttention(num_heads, d, dropout_rate=dropout, decode=False, rngs=rngs)

    def __call__(self, q, kv, key_valid, *, deterministic: bool):
        """q (B, Q, D), kv (B, K, D) (None: self-attention), key_valid (B, K) bool -> (B, Q, D).

        Every row needs one valid key (the ego token is always valid)."""
        qn = self.norm_q(q)
        kvn = qn if self.norm_kv is None else self.norm_kv(kv)
        return q + self._attend(qn, kvn, key_valid[..., None, None, :], deterministic=deterministic)

    def packed_self(self, rows, layout: _rows.RowLayout, key_valid, *, deterministic: bool):
        """Self-attention of the padded grid (B, N, D) on its packed rows (R, D) -> (R, D); key_valid (B, N).

        Norms and projections run on the rows; the products of every (query, key) pair on the grid."""
        a = self.attn
        qn = self.norm_q(rows)
        qkv = jnp.stack([a.query(qn), a.key(qn), a.value(qn)], axis=1)  # (R, 3, H, d): one scatter for the three
        q, k, v = jnp.unstack(_rows.scatter_rows(qkv, layout), axis=2)
        x = self._weigh(q, k, v, key_valid[..., None, None, :], deterministic=deterministic)
        return rows + a.out(_rows.gather_rows(x, layout))

    def packed_cross(self, q, memory_rows, layout: _rows.RowLayout, key_valid, *, deterministic: bool):
        """`__call__(q, memory, key_valid)` with the memory (B, N, D) given as its packed rows (R, D)."""
        a = self.attn
        qn = self.norm_q(q)
        kvn = self.norm_kv(memory_rows)
        k, v = jnp.unstack(_rows.scatter_rows(jnp.stack([a.key(kvn), a.value(kvn)], axis=1), layout), axis=2)
        query = jnp.reshape(a.query(_as_rows(qn)), qn.shape[:-1] + (a.num_heads, a.head_dim))
        x = self._weigh(query, k, v, key_valid[..., None, None, :], deterministic=deterministic)
        return q + jnp.reshape(a.out(jnp.reshape(x, (-1,) + x.shape[-2:])), q.shape)

    def _attend(self, qn, kvn, mask, *, deterministic: bool):
        """What `self.attn(qn, kvn, mask=mask)` computes, from the same parameters and dropout stream, with its
        projections on 2-D rows (`_as_rows`: their gradients contract one axis, not batch and positions)."""
        a = self.attn
        heads = (a.num_heads, a.head_dim)
        q, k, v = (
            jnp.reshape(proj(_as_rows(x)), x.shape[:-1] + heads)
            for proj, x in ((a.query, qn), (a.key, kvn), (a.value, kvn))
        )
        x = self._weigh(q, k, v, mask, deterministic=deterministic)
        return jnp.reshape(a.out(jnp.reshape(x, (-1,) + heads)), qn.shape)

    def _weigh(self, q, k, v, mask, *, deterministic: bool):
        """Projected q (..., Q, H, d), k / v (..., K, H, d) -> (..., Q, H, d), `self.attn`'s dropout."""
        a = self.attn
        dropout = not deterministic and a.dropout_rate > 0.0
        return heads_major_attention(
            q,
            k,
            v,
            mask,
            dropout_rng=a.rngs() if dropout else None,
            dropout_rate=a.dropout_rate,
            broadcast_dropout=a.broadcast_dropout,
            deterministic=not dropout,
        )


class Embedding(nnx.Module):
    """Lookup table (num, d); lookups keep the table's dtype (float64 under x64 gradient checks)."""

    def __init__(self, num: int, d: int, *, rngs: nnx.Rngs):
        self.table = nnx.Param(nnx.initializers.normal(1.0)(rngs.params(), (num, d)))

    def __call__(self, codes: jnp.ndarray) -> jnp.ndarray:
        return jnp.take(self.table[...], codes, axis=0)
