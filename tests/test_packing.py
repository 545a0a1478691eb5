"""nsjax.data.packing: buckets by hand, the valid-first cut by hand, and the same loss and gradients under jax.jit."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx

from nsjax import losses, model as model_lib
from nsjax.data import packing, pipeline
from tests.test_model import anchors, random_decision, random_sample, small_config


@pytest.mark.parametrize("count, size, buckets, want", [
    (0, 64, 4, 16), (16, 64, 4, 16), (17, 64, 4, 32), (64, 64, 4, 64), (5, 20, 4, 5), (6, 20, 4, 10),
    (7, 10, 3, 8), (10, 10, 3, 10), (3, 0, 4, 0), (95, 96, 1, 96), (1, 96, 96, 1),
])  # fmt: skip
def test_bucket_rounds_up_to_a_multiple_of_the_step(count, size, buckets, want):
    assert packing.bucket(count, size, buckets) == want


def test_bucket_rejects_zero_buckets():
    with pytest.raises(ValueError, match="buckets=0"):
        packing.bucket(3, 8, 0)


def test_valid_agents_and_polylines_move_to_the_front_in_order():
    s = random_sample(0, (2,))  # A = 5 agents, P = 4 polylines of V = 3 points
    agent_valid = np.array([[False, True, False, True, False], [True, False, False, False, False]])
    center = np.arange(2 * 5 * 2, dtype=np.float32).reshape(2, 5, 2)
    point_valid = np.zeros((2, 4, 3), bool)
    point_valid[0, 2, 0] = point_valid[0, 3, 1] = True  # sample 0: polylines 2, 3 (last point used: 1)
    point_valid[1, 1, 0] = True  # sample 1: polyline 1
    points = np.arange(2 * 4 * 3 * 2, dtype=np.float32).reshape(2, 4, 3, 2)
    s = s.replace(agents=s.agents.replace(valid=agent_valid, boxes=s.agents.boxes.replace(center=center, valid=agent_valid)),
                  map=s.map.replace(valid=point_valid, points=points, kind=np.array([[0, 1, 2, 3], [4, 5, 6, 7]])))  # fmt: skip
    sizes = packing.packed_sizes(s, buckets=5)  # steps of 1: the exact counts
    assert sizes == packing.PackedSizes(agents=2, polylines=2, points=2)
    p = packing.pack_sample(s, sizes)
    np.testing.assert_array_equal(p.agents.boxes.center[0], center[0, [1, 3]])  # valid ones, in order
    np.testing.assert_array_equal(p.agents.boxes.center[1, 0], center[1, 0])
    np.testing.assert_array_equal(p.agents.valid, [[True, True], [True, False]])
    np.testing.assert_array_equal(p.map.kind, [[2, 3], [5, 4]])  # sample 1: polyline 1, then the first invalid one
    np.testing.assert_array_equal(p.map.points[0], points[0, [2, 3], :2])
    np.testing.assert_array_equal(p.map.valid[0], point_valid[0, [2, 3], :2])
    assert p.agents.category.shape == (2, 2) and p.agents.velocity.shape == (2, 2, 2)
    assert p.future_boxes.center.shape == s.future_boxes.center.shape  # not the model's: kept


def _padded_batch(seed: int, b: int = 8) -> pipeline.Batch:
    """A random batch whose valid agents / polylines are scattered among garbage-filled padding (as a perturbed store can be)."""
    rng = np.random.default_rng(seed)
    s = random_sample(seed, (b,))
    extra_a, extra_p, extra_v = 7, 5, 4

    def pad(x, axis, n):  # n more entries of noise along `axis`
        shape = list(np.shape(x))
        shape[axis] = n
        noise = (
            rng.normal(size=shape).astype(np.asarray(x).dtype) if np.asarray(x).dtype != bool else np.zeros(shape, bool)
        )
        if np.issubdtype(np.asarray(x).dtype, np.integer):
            noise = rng.integers(0, 3, size=shape).astype(np.asarray(x).dtype)
        return np.concatenate([np.asarray(x), noise], axis=axis)

    agents = jax.tree.map(lambda x: pad(x, 1, extra_a), s.agents)
    polys = jax.tree.map(lambda x: pad(x, 1, extra_p), s.map)
    polys = polys.replace(points=pad(polys.points, 2, extra_v), valid=pad(polys.valid, 2, extra_v))
    perm = lambda n: np.argsort(rng.random((b, n)), axis=1)  # noqa: E731
    pa, pp = perm(agents.valid.shape[1]), perm(polys.kind.shape[1])
    shuffle = lambda x, order: np.take_along_axis(x, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=1)  # noqa: E731
    agents = jax.tree.map(lambda x: shuffle(x, pa), agents)
    polys = jax.tree.map(lambda x: shuffle(x, pp), polys)
    return pipeline.Batch(sample=s.replace(agents=agents, map=polys), decision=random_decision(seed, (b,)))


def test_packed_batch_gives_the_same_loss_and_gradients_under_jit():
    config = small_config()
    planner = model_lib.Planner(config, anchors(), rngs=nnx.Rngs(0))
    graphdef, params, rest = nnx.split(planner, nnx.Param, ...)
    loss_config = losses.get_section()

    @jax.jit
    def loss_and_grads(params, batch):
        def f(p):
            plan = nnx.merge(graphdef, p, rest)(batch.sample, batch.decision, deterministic=True)
            return losses.total_loss(plan, batch.sample, batch.decision, loss_config)[0]

        return jax.value_and_grad(f)(params)

    batch = _padded_batch(0)
    packed = packing.pack_batch(batch, buckets=3)
    a, p, v = packed.sample.agents.valid.shape[1], *packed.sample.map.valid.shape[1:]
    assert a < 12 and p < 9 and v < 7, (a, p, v)  # padding was really cut
    want, want_grads = loss_and_grads(params, batch)
    got, got_grads = loss_and_grads(params, packed)
    np.testing.assert_allclose(float(got), float(want), rtol=1e-5)
    jax.tree.map(
        lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6),
        got_grads,
        want_grads,
    )
    assert packing.pack_batch(batch, buckets=0) is batch  # 0: off


def test_pack_batch_needs_one_batch_dim():
    s = random_sample(0, (2, 2))
    with pytest.raises(ValueError, match=r"batch dims \(B,\)"):
        packing.pack_batch(pipeline.Batch(sample=s, decision=random_decision(0, (2, 2))), buckets=2)
