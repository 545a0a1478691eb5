"""Encoding only the valid tokens: a (B, N) grid's valid entries gathered into packed rows and back.

Most scene tokens of a batch are padding (on `make train`'s synthetic data
about 4 in 10 of the 161 per sample: absent agents and polylines), yet the
per-token work (layer norms, the attention projections, the feed-forward,
the decoder's key / value projections of the scene, the polyline encoder's
vertex MLP) is most of a train step. With a `RowCapacity` the encoder runs
that work on each group's valid tokens only, gathered into C rows, and
scatters them back to the (B, N) grid where attention needs it: the same
plan, loss and gradients up to float rounding (an invalid token is never a
valid key, and nothing reads its output), and the same dropout masks (drawn
over the padded shape, then gathered; `dropout_rows`).

The batch is cut into G contiguous groups of B / G samples (one per data
shard), so a gather never crosses a device. The capacity is static (a
shape): the host picks one that holds every group of the batch
(`nsjax.data.packing.row_capacity`); rows past a group's count are filler,
computed and never read.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RowLayout:
    """Where a (B, N) grid's valid entries sit in G groups of C packed rows.

    Attributes:
      take: (G, C) int32, each packed row's position in its group's M = B / G * N
        positions: the valid ones first, in order, then invalid ones (filler rows).
      put: (G, M) int32, each valid position's packed row; C (a zero row) where invalid.
      inverse: (G, M) int32, each position's packed row where it was taken (valid or filler), else C.
      kept: (G, C) bool, rows holding a valid position (not filler).
      grid: static (B, N), the shape of the grid the rows came from (and scatter back to).
    """

    take: jnp.ndarray
    put: jnp.ndarray
    inverse: jnp.ndarray
    kept: jnp.ndarray
    grid: tuple[int, int] = struct.field(pytree_node=False)


def row_layout(valid: jnp.ndarray, *, groups: int, capacity: int) -> RowLayout:
    """valid (B, N) bool -> the layout of its valid entries in `groups` groups of `capacity` rows.

    The caller guarantees that no group holds more than `capacity` valid entries
    (`nsjax.data.packing.row_capacity` picks it so); a larger count is not detected here.
    """
    b, n = valid.shape
    if b % groups:
        raise ValueError(f"batch of {b} samples does not split into {groups} row groups")
    grouped = valid.reshape(groups, (b // groups) * n)
    m = grouped.shape[1]
    if not 0 <= capacity <= m:
        raise ValueError(f"row capacity {capacity} outside 0..{m} (positions per group)")
    order = jnp.argsort(~grouped, axis=1, stable=True).astype(jnp.int32)  # valid first, each in its order
    rank = jnp.argsort(order, axis=1).astype(jnp.int32)  # position -> its place in `order`
    inverse = jnp.where(rank < capacity, rank, capacity)
    return RowLayout(
        take=order[:, :capacity],
        put=jnp.where(grouped, inverse, capacity),
        inverse=inverse,
        kept=jnp.arange(capacity)[None, :] < jnp.sum(grouped, axis=1, keepdims=True),
        grid=(b, n),
    )


def _gather(x: jnp.ndarray, index: jnp.ndarray) -> jnp.ndarray:
    """x (G, M, F), index (G, C) -> (G, C, F)."""
    return jnp.take_along_axis(x, index[..., None], axis=1)


def _with_zero_row(rows: jnp.ndarray) -> jnp.ndarray:
    """(G, C, F) -> (G, C + 1, F), row C zero."""
    return jnp.concatenate([rows, jnp.zeros_like(rows[:, :1])], axis=1)


@jax.custom_vjp
def _pack(dense: jnp.ndarray, layout: RowLayout) -> jnp.ndarray:
    """dense (G, M, F) -> rows (G, C, F)."""
    return _gather(dense, layout.take)


def _pack_fwd(dense, layout):
    return _pack(dense, layout), layout


def _pack_bwd(layout, ct_rows):
    # The transpose of a gather by an injective index is a gather by its inverse (no scatter-add, which
    # XLA:CPU runs as a serial loop); positions not taken get the zero row.
    return _gather(_with_zero_row(ct_rows), layout.inverse), None


_pack.defvjp(_pack_fwd, _pack_bwd)


@jax.custom_vjp
def _unpack(rows: jnp.ndarray, layout: RowLayout) -> jnp.ndarray:
    """rows (G, C, F) -> dense (G, M, F), zero at invalid positions."""
    return _gather(_with_zero_row(rows), layout.put)


def _unpack_fwd(rows, layout):
    return _unpack(rows, layout), layout


def _unpack_bwd(layout, ct_dense):
    # Each kept row was read at exactly one position (take); filler rows were read nowhere.
    ct = _gather(ct_dense, layout.take)
    return jnp.where(layout.kept[..., None], ct, 0.0).astype(ct_dense.dtype), None


_unpack.defvjp(_unpack_fwd, _unpack_bwd)


def gather_rows(dense: jnp.ndarray, layout: RowLayout) -> jnp.ndarray:
    """dense (B, N, ...) -> rows (G * C, ...): each group's valid entries first (filler rows after them)."""
    g, c = layout.take.shape
    feature = dense.shape[2:]
    grouped = jnp.reshape(dense, (g, -1, math.prod(feature)))
    if jnp.issubdtype(dense.dtype, jnp.inexact):
        rows = _pack(grouped, layout)
    else:
        rows = _gather(grouped, layout.take)
    return jnp.reshape(rows, (g * c,) + feature)


def scatter_rows(rows: jnp.ndarray, layout: RowLayout) -> jnp.ndarray:
    """rows (G * C, ...) -> dense (B, N, ...) on the layout's grid, zero at invalid entries."""
    g, c = layout.take.shape
    feature = rows.shape[1:]
    grouped = jnp.reshape(rows, (g, c, math.prod(feature)))
    dense = _unpack(grouped, layout)
    return jnp.reshape(dense, layout.grid + feature)


def dropout_rows(rows: jnp.ndarray, layout: RowLayout, *, rate: float, key) -> jnp.ndarray:
    """`nnx.Dropout(rate)` of the padded (B, N, F) tensor, applied to its packed rows (G * C, F).

    The keep mask is drawn over the padded shape with the same key, then gathered: a packed
    step drops exactly the units the padded step drops.
    """
    keep_prob = 1.0 - rate
    keep = jax.random.bernoulli(key, p=keep_prob, shape=layout.grid + rows.shape[1:])
    keep = gather_rows(keep, layout)
    return jax.lax.select(keep, rows / keep_prob, jnp.zeros_like(rows))
