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
        boxes=types.Boxes(center=cut(ag.boxes.center), size=cut(ag.boxes.size), yaw=cut(ag.boxes.yaw), valid=cut(ag.boxes.valid)),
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
