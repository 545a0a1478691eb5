"""nsjax.model._rows and row packing: layouts by hand, the custom transposes against plain autodiff, the
padded planner's loss and gradients (dropout included) under jax.jit, and the host's capacity by hand."""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from nsjax import losses, model as model_lib, types
from nsjax.data import packing, pipeline
from nsjax.model import _rows
from tests.test_model import anchors, random_decision, random_sample, small_config
from tests.test_packing import _padded_batch

VALID = np.array([[False, True, False, True], [True, False, False, False]])  # (B=2, N=4): 3 valid entries


def test_layout_of_one_group_by_hand():
    lay = jax.jit(lambda v: _rows.row_layout(v, groups=1, capacity=4))(VALID)
    # the group's positions: 0..3 of sample 0, 4..7 of sample 1; valid: 1, 3, 4; then the first invalid one, 0
    np.testing.assert_array_equal(lay.take, [[1, 3, 4, 0]])
    np.testing.assert_array_equal(lay.put, [[4, 0, 4, 1, 2, 4, 4, 4]])  # 4 = C: the zero row
    np.testing.assert_array_equal(lay.inverse, [[3, 0, 4, 1, 2, 4, 4, 4]])  # position 0 was taken as filler row 3
    np.testing.assert_array_equal(lay.kept, [[True, True, True, False]])
    assert lay.grid == (2, 4)  # static: what scatter_rows and dropout_rows fill


def test_layout_of_two_groups_by_hand():
    lay = _rows.row_layout(VALID, groups=2, capacity=2)
    np.testing.assert_array_equal(lay.take, [[1, 3], [0, 1]])  # group 1 holds one valid entry, then filler 1
    np.testing.assert_array_equal(lay.put, [[2, 0, 2, 1], [0, 2, 2, 2]])
    np.testing.assert_array_equal(lay.kept, [[True, True], [True, False]])


def test_layout_rejects_bad_groups_and_capacity():
    with pytest.raises(ValueError, match="does not split into 3 row groups"):
        _rows.row_layout(VALID, groups=3, capacity=2)
    with pytest.raises(ValueError, match=r"row capacity 9 outside 0..8"):
        _rows.row_layout(VALID, groups=1, capacity=9)
    with pytest.raises(ValueError, match="RowCapacity.tokens=-1"):
        types.RowCapacity(groups=1, tokens=-1, polylines=0)


def test_gather_and_scatter_by_hand_under_jit():
    dense = jnp.arange(2 * 4 * 2, dtype=jnp.float32).reshape(2, 4, 2)  # entry (b, n) holds [8b + 2n, 8b + 2n + 1]
    lay = _rows.row_layout(VALID, groups=1, capacity=4)
    rows = jax.jit(_rows.gather_rows)(dense, lay)
    np.testing.assert_array_equal(rows, [[2, 3], [6, 7], [8, 9], [0, 1]])  # (0, 1), (0, 3), (1, 0), filler (0, 0)
    back = jax.jit(_rows.scatter_rows)(rows, lay)
    np.testing.assert_array_equal(back, np.where(VALID[..., None], dense, 0.0))  # invalid entries read the zero row
    kinds = _rows.gather_rows(jnp.array([[5, 6, 7, 8], [9, 10, 11, 12]]), lay)  # integers: a plain gather
    np.testing.assert_array_equal(kinds, [6, 8, 9, 5])


@pytest.mark.parametrize("groups, capacity", [(1, 3), (1, 5), (2, 2), (2, 4)])
def test_transposes_equal_autodiff_of_plain_gathers(groups, capacity):
    """The custom VJPs (gathers both ways) against jax's own transpose of take_along_axis (a scatter-add)."""
    rng = np.random.default_rng(groups * 10 + capacity)
    valid = rng.random((4, 5)) < 0.4
    valid[:, 0] = True  # every group holds some
    counts = valid.reshape(groups, -1).sum(1)
    if counts.max() > capacity:
        valid = np.zeros_like(valid)
        valid[:, 0] = True
    lay = _rows.row_layout(valid, groups=groups, capacity=capacity)
    dense = jnp.asarray(rng.normal(size=(4, 5, 3)), jnp.float32)

    def plain_gather(x):
        return jnp.take_along_axis(x.reshape(groups, -1, 3), lay.take[..., None], axis=1).reshape(-1, 3)

    def plain_scatter(r):
        padded = jnp.concatenate([r.reshape(groups, capacity, 3), jnp.zeros((groups, 1, 3))], axis=1)
        return jnp.take_along_axis(padded, lay.put[..., None], axis=1).reshape(4, 5, 3)

    ct_rows = jnp.asarray(rng.normal(size=(groups * capacity, 3)), jnp.float32)  # filler rows too
    ct_dense = jnp.asarray(rng.normal(size=(4, 5, 3)), jnp.float32)  # invalid entries too
    got = jax.jit(lambda x, c: jax.vjp(lambda y: _rows.gather_rows(y, lay), x)[1](c))(dense, ct_rows)
    want = jax.vjp(plain_gather, dense)[1](ct_rows)
    np.testing.assert_array_equal(got[0], want[0])
    rows = plain_gather(dense)
    got = jax.jit(lambda r, c: jax.vjp(lambda y: _rows.scatter_rows(y, lay), r)[1](c))(rows, ct_dense)
    want = jax.vjp(plain_scatter, rows)[1](ct_dense)
    np.testing.assert_array_equal(got[0], want[0])


def test_dropout_on_rows_drops_what_padded_dropout_drops():
    dense = jnp.asarray(np.random.default_rng(0).normal(size=(2, 4, 6)), jnp.float32) + 3.0  # no exact zeros
    lay = _rows.row_layout(VALID, groups=1, capacity=3)
    key = jax.random.PRNGKey(7)
    padded = nnx.Dropout(0.5)(dense, deterministic=False, rngs=key)
    rows = jax.jit(lambda r, k: _rows.dropout_rows(r, lay, rate=0.5, key=k))(_rows.gather_rows(dense, lay), key)
    np.testing.assert_array_equal(rows, _rows.gather_rows(padded, lay))
    assert 0 < int(jnp.sum(rows == 0)) < rows.size  # some dropped, some kept


def _loss_and_grads(model_config, batch, capacity, *, deterministic: bool, seed: int = 3):
    planner = model_lib.Planner(model_config, anchors(), rngs=nnx.Rngs(0))
    graphdef, params, rest = nnx.split(planner, nnx.Param, ...)
    loss_config = losses.get_section()

    @jax.jit
    def run(params, rest, key):
        model = nnx.merge(graphdef, params, rest)
        nnx.reseed(model, dropout=key)

        def f(m):
            plan = m(batch.sample, batch.decision, deterministic=deterministic, capacity=capacity)
            return losses.total_loss(plan, batch.sample, batch.decision, loss_config)[0]

        return nnx.value_and_grad(f, argnums=nnx.DiffState(0, nnx.Param))(model)

    return run(params, rest, jax.random.PRNGKey(seed))


@pytest.mark.parametrize("groups", [1, 2])
@pytest.mark.parametrize("dropout, deterministic", [(0.0, True), (0.3, False)])
def test_packed_rows_give_the_padded_loss_and_gradients_under_jit(groups, dropout, deterministic):
    config = copy.deepcopy(small_config())
    config.dropout = dropout
    batch = _padded_batch(1)  # valid agents / polylines scattered among noise-filled padding
    s = batch.sample
    n_agents, n_polys = s.agents.valid.sum(-1), s.map.valid.any(-1).sum(-1)
    tokens = (1 + n_agents + n_polys).reshape(groups, -1).sum(-1).max()
    grid = 1 + s.agents.valid.shape[1] + s.map.valid.shape[1]
    cap = types.RowCapacity(
        groups=groups, tokens=int(tokens) + 1, polylines=int(n_polys.reshape(groups, -1).sum(-1).max())
    )
    assert cap.tokens * groups < 0.8 * len(n_agents) * grid  # the padding really is cut
    want, want_grads = _loss_and_grads(config, batch, None, deterministic=deterministic)
    got, got_grads = _loss_and_grads(config, batch, cap, deterministic=deterministic)
    np.testing.assert_allclose(float(got), float(want), rtol=1e-5)
    scale = max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(want_grads))
    jax.tree.map(
        lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6 * scale),
        got_grads,
        want_grads,
    )


class _Store:
    """The two methods `fit_row_capacity` reads."""

    def __init__(self, sample):
        self.sample = sample

    def __len__(self):
        return int(np.shape(self.sample.command)[0])

    def samples(self, index):
        return jax.tree.map(lambda x: np.asarray(x)[index], self.sample)


def _counted_batch(agents_per_sample, polys_per_sample, *, a: int = 5, p: int = 4) -> pipeline.Batch:
    """Samples (A = a <= 5, P = p <= 4) whose first agents / polylines are the valid ones, as many as given."""
    b = len(agents_per_sample)
    s = random_sample(0, (b,))
    s = s.replace(
        agents=jax.tree.map(lambda x: np.asarray(x)[:, :a], s.agents),
        map=jax.tree.map(lambda x: np.asarray(x)[:, :p], s.map),
    )
    agents_valid = np.arange(a)[None, :] < np.asarray(agents_per_sample)[:, None]
    points_valid = np.zeros((b, p, 3), bool)
    points_valid[..., 0] = np.arange(p)[None, :] < np.asarray(polys_per_sample)[:, None]
    s = s.replace(agents=s.agents.replace(valid=agents_valid), map=s.map.replace(valid=points_valid))
    return pipeline.Batch(sample=s, decision=random_decision(0, (b,)))


def test_fitted_capacity_by_hand():
    # tokens per sample 1 + agents + polylines: 3, 5 (mean 4, sd 1); polylines 1, 2 (mean 1.5, sd 0.5)
    store = _Store(_counted_batch([1, 2], [1, 2]).sample)
    cap = packing.fit_row_capacity(store, batch_size=4, groups=1, sigmas=4.0, align=1)
    assert cap == types.RowCapacity(groups=1, tokens=24, polylines=10)  # 4 * 4 + 4 * 1 * 2; 4 * 1.5 + 4 * 0.5 * 2
    cap = packing.fit_row_capacity(store, batch_size=4, groups=2, sigmas=2.0, align=4)
    assert cap == types.RowCapacity(groups=2, tokens=12, polylines=8)  # 8 + 2 * 1.41 -> 12; 3 + 1.41 -> 8 (= 2 * P)
    # no padding worth the gather: every sample nearly full
    assert packing.fit_row_capacity(_Store(_counted_batch([5, 5], [4, 3]).sample), batch_size=2, groups=1) is None


def test_a_batch_gets_the_capacity_only_where_every_group_fits():
    fitted = types.RowCapacity(groups=2, tokens=10, polylines=5)
    assert packing.row_capacity(_counted_batch([1, 2, 3, 0], [1, 2, 1, 1]), fitted) == fitted  # groups: 8 / 7 tokens
    assert packing.row_capacity(_counted_batch([3, 3, 0, 0], [1, 2, 1, 1]), fitted) is None  # group 0: 11 tokens
    assert packing.row_capacity(_counted_batch([0, 0, 0, 0], [3, 3, 0, 0]), fitted) is None  # group 0: 6 polylines
    assert packing.row_capacity(_counted_batch([1, 2, 3, 0], [1, 2, 1, 1]), None) is None
    small = packing.row_capacity(
        _counted_batch([1, 1], [1, 1], a=1, p=2), types.RowCapacity(groups=1, tokens=9, polylines=9)
    )
    assert small == types.RowCapacity(groups=1, tokens=8, polylines=4)  # cut to the grid: 2 * (1 + 1 + 2), 2 * 2
