"""Packing a batch to the agents, polylines and map points it really holds.

A store pads every sample to its shapes (`data.max_agents` agents,
`data.max_polylines` polylines of `data.points_per_polyline` points); on the
default data most of that is padding, and the encoder masks it: an invalid
agent or polyline is never a valid key of any attention, and an invalid
point never wins the polyline's max-pool. Encoding only the valid ones
therefore gives the same plan and loss, for a fraction of the work.

`pack_batch` moves each sample's valid agents and valid polylines to the
front (a stable sort on validity: their order is kept) and cuts the agent,
polyline and point axes to the batch's largest valid count, rounded up to a
bucket: a multiple of ceil(size / buckets). Shapes therefore take at most
`buckets` values per axis (the train step compiles at most buckets^3 times,
in practice a few: a batch's largest count varies little), and each batch's
shapes depend on that batch alone, so a resumed run repeats the same steps.
Points are cut, never reordered: a polyline's vertex order is its geometry;
only trailing points invalid in every polyline of the batch go. The future
GT boxes (`future_boxes`, read by the metrics, not the model) are kept.

Numpy in, numpy out: it runs on the host, before the batch is placed on
devices, since shapes must be known when the step is traced.

Row packing goes further and keeps the shapes: `fit_row_capacity` sizes, once
per run from the store, how many valid scene tokens and polylines a group of
B / G samples holds (mean + 4 standard deviations of a group's count), and
`row_capacity` hands that `RowCapacity` to each batch that fits it (the
encoder then packs its valid tokens into those rows, `nsjax.model._rows`:
the same loss and gradients up to rounding, the same dropout masks) and
None to one that does not (it trains padded, compiled once more). One
capacity per run: one compile.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from nsjax import types


@dataclasses.dataclass(frozen=True)
class PackedSizes:
    """Axis sizes of a packed batch: agents A', polylines P', points per polyline V'."""

    agents: int
    polylines: int
    points: int


def bucket(count: int, size: int, buckets: int) -> int:
    """`count` (0..size) rounded up to a multiple of ceil(size / buckets), at least one bucket, at most `size`."""
    if buckets < 1:
        raise ValueError(f"buckets={buckets} must be >= 1")
    if size == 0:
        return 0
    step = math.ceil(size / buckets)
    return min(size, max(1, math.ceil(count / step)) * step)


def packed_sizes(sample: types.Sample, buckets: int) -> PackedSizes:
    """The bucketed sizes `pack_batch` cuts `sample` (numpy, batch dims (B,)) to."""
    agents_valid = np.asarray(sample.agents.valid)
    points_valid = np.asarray(sample.map.valid)
    a, (p, v) = agents_valid.shape[-1], points_valid.shape[-2:]
    n_agents = int(agents_valid.sum(-1).max(initial=0))
    n_polys = int(points_valid.any(-1).sum(-1).max(initial=0))
    # Points: up to the last point valid in any polyline of the batch.
    any_point = points_valid.reshape(-1, v).any(0) if points_valid.size else np.zeros(v, bool)
    n_points = int(np.nonzero(any_point)[0].max() + 1) if any_point.any() else 0
    return PackedSizes(agents=bucket(n_agents, a, buckets), polylines=bucket(n_polys, p, buckets),
                       points=bucket(n_points, v, buckets))  # fmt: skip


def _valid_first(valid: np.ndarray) -> np.ndarray:
    """(B, N) bool -> (B, N) indices putting each row's valid entries first, in their order."""
    return np.argsort(~valid, axis=-1, kind="stable")


def _take(x, order: np.ndarray, n: int):
    """x (B, N, ...) reordered along axis 1 by order (B, N), cut to the first n."""
    x = np.asarray(x)
    idx = order[:, :n].reshape(order.shape[:1] + (n,) + (1,) * (x.ndim - 2))
    return np.take_along_axis(x, idx, axis=1)


def pack_sample(sample: types.Sample, sizes: PackedSizes) -> types.Sample:
    """`sample` (numpy, batch dims (B,)) with valid agents and polylines first and the axes cut to `sizes`."""
    ag, mp = sample.agents, sample.map
    order = _valid_first(np.asarray(ag.valid))
    cut = lambda x: _take(x, order, sizes.agents)  # noqa: E731
    agents = types.Agents(
        boxes=types.Boxes(
            center=cut(ag.boxes.center), size=cut(ag.boxes.size), yaw=cut(ag.boxes.yaw), valid=cut(ag.boxes.valid)
        ),
        velocity=cut(ag.velocity),
        category=cut(ag.category),
        valid=cut(ag.valid),
    )
    points_valid = np.asarray(mp.valid)
    order = _valid_first(points_valid.any(-1))
    v = sizes.points
    polylines = types.Polylines(
        points=_take(mp.points, order, sizes.polylines)[:, :, :v],
        kind=_take(mp.kind, order, sizes.polylines),
        valid=_take(points_valid, order, sizes.polylines)[:, :, :v],
    )
    return sample.replace(agents=agents, map=polylines)


def pack_batch(batch, buckets: int):
    """A `pipeline.Batch` packed (see the module docstring); buckets <= 0 returns it unchanged."""
    if buckets <= 0:
        return batch
    sample = batch.sample
    if np.ndim(sample.command) != 1:
        raise ValueError(f"pack_batch needs batch dims (B,); got sample.command of shape {np.shape(sample.command)}")
    return batch.replace(sample=pack_sample(sample, packed_sizes(sample, buckets)))


def _sample_counts(agents_valid: np.ndarray, points_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, A), (B, P, V) bool -> valid scene tokens (ego + agents + polylines) and polylines per sample, (B,) each."""
    polys = points_valid.any(-1).sum(-1)
    return 1 + agents_valid.sum(-1) + polys, polys


def fit_row_capacity(
    store, *, batch_size: int, groups: int, probe: int = 512, sigmas: float = 4.0, align: int = 8
) -> types.RowCapacity | None:
    """The row capacity of a run on `store`: per group of batch_size / groups samples, mean + `sigmas` standard
    deviations of its valid tokens and polylines (from `probe` samples spread over the store), rounded up to
    `align`. None where it would save less than a tenth of the padded rows, or the store has no agents and no map.
    """
    if batch_size % groups:
        raise ValueError(f"batch_size={batch_size} does not split into {groups} row groups")
    n = len(store)
    if n == 0:
        return None
    index = np.unique(np.linspace(0, n - 1, min(probe, n)).astype(np.int64))  # spread over scenes, no randomness
    sample = store.samples(index)
    agents_valid, points_valid = np.asarray(sample.agents.valid), np.asarray(sample.map.valid)
    a, p = agents_valid.shape[-1], points_valid.shape[-2]
    if a + p == 0:
        return None
    per = batch_size // groups
    tokens, polys = _sample_counts(agents_valid, points_valid)

    def bound(counts: np.ndarray, size: int) -> int:
        cap = per * counts.mean() + sigmas * counts.std() * math.sqrt(per)
        return int(min(per * size, align * math.ceil(cap / align)))

    cap_tokens, cap_polys = bound(tokens, 1 + a + p), bound(polys, p)
    if cap_tokens > 0.9 * per * (1 + a + p):
        return None
    return types.RowCapacity(groups=groups, tokens=cap_tokens, polylines=cap_polys)


def row_capacity(batch, fitted: types.RowCapacity | None) -> types.RowCapacity | None:
    """`fitted` where every group of `batch` (a `pipeline.Batch`, numpy, batch dims (B,)) fits in it, else None.

    Depends on the batch alone, so a resumed run packs exactly as an uninterrupted one. After `pack_batch` the
    capacity is cut to the group's padded size (the token grid is smaller then)."""
    if fitted is None:
        return None
    agents_valid, points_valid = np.asarray(batch.sample.agents.valid), np.asarray(batch.sample.map.valid)
    b = agents_valid.shape[0]
    if b % fitted.groups:
        raise ValueError(f"batch of {b} samples does not split into {fitted.groups} row groups")
    tokens, polys = (c.reshape(fitted.groups, -1).sum(-1) for c in _sample_counts(agents_valid, points_valid))
    if tokens.max() > fitted.tokens or polys.max() > fitted.polylines:
        return None
    per = b // fitted.groups
    size_tokens = per * (1 + agents_valid.shape[-1] + points_valid.shape[-2])
    return dataclasses.replace(
        fitted, tokens=min(fitted.tokens, size_tokens), polylines=min(fitted.polylines, per * points_valid.shape[-2])
    )
