"""Planning every sample of a store with a planner (restored by `nsjax.workdir.checkpoint.load_planner`)."""

from __future__ import annotations

import jax
import numpy as np
from flax import nnx

from nsjax import types


def _pad_to(tree, n: int):
    def pad(x):
        x = np.asarray(x)
        if x.shape[0] == n:
            return x
        return np.concatenate([x, np.repeat(x[-1:], n - x.shape[0], axis=0)], axis=0)

    return jax.tree.map(pad, tree)


def make_forward(model: nnx.Module):
    """A jitted `forward(sample, decision) -> Plan` of `model` (deterministic); reuse it to compile once."""
    graphdef, state = nnx.split(model)

    @jax.jit
    def forward(state, sample: types.Sample, decision: types.Decision) -> types.Plan:
        with jax.named_scope("plan"):
            return nnx.merge(graphdef, state)(sample, decision, deterministic=True)

    return lambda sample, decision: forward(state, sample, decision)


def plan_batches(model: nnx.Module, batches, *, batch_size: int, forward=None):
    """Plans every (sample, decision) batch; yields (Plan with numpy leaves, count) per batch.

    Batches shorter than `batch_size` are padded so the forward compiles once;
    pass `forward` (from `make_forward(model)`) to reuse a compiled one.
    """
    forward = forward if forward is not None else make_forward(model)
    for sample, decision in batches:
        n = int(np.shape(sample.command)[0])
        if n > batch_size:
            raise ValueError(f"plan_batches: a batch of {n} samples exceeds batch_size={batch_size}")
        plan = forward(_pad_to(sample, batch_size), _pad_to(decision, batch_size))
        yield jax.tree.map(lambda x: np.asarray(x)[:n], jax.device_get(plan)), n
