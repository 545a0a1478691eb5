"""Restoring a trained planner and planning every sample of a store."""

from __future__ import annotations

import pathlib

import jax
import ml_collections
import numpy as np
from flax import nnx

from nsjax import types
from nsjax.train import checkpoint, loop, optim, step as step_lib


def load_planner(config: ml_collections.ConfigDict, workdir) -> tuple[nnx.Module, int]:
    """The planner of the latest checkpoint in `workdir`, and its step."""
    workdir = pathlib.Path(workdir)
    anchors_path = workdir / "anchors.npy"
    if not anchors_path.is_file():
        raise FileNotFoundError(f"{anchors_path} not found: train first (nsjax train --workdir {workdir})")
    model = loop.build_model(config, np.load(anchors_path))
    tx = optim.make_optimizer(config.train)
    graphdef, abstract = step_lib.init_state(model, tx)
    manager = checkpoint.make_manager(workdir, keep=config.train.keep_checkpoints)
    state = checkpoint.restore(manager, abstract)
    return nnx.merge(graphdef, state.params, state.rest), int(state.step)


def _pad_to(tree, n: int):
    def pad(x):
        x = np.asarray(x)
        if x.shape[0] == n:
            return x
        return np.concatenate([x, np.repeat(x[-1:], n - x.shape[0], axis=0)], axis=0)

    return jax.tree.map(pad, tree)


def plan_batches(model: nnx.Module, batches, *, batch_size: int):
    """Plans every (sample, decision) batch; yields (Plan with numpy leaves, count) per batch.

    Batches shorter than `batch_size` are padded so the forward compiles once.
    """
    graphdef, state = nnx.split(model)

    @jax.jit
    def forward(state, sample: types.Sample, decision: types.Decision) -> types.Plan:
        return nnx.merge(graphdef, state)(sample, decision, deterministic=True)

    for sample, decision in batches:
        n = int(np.shape(sample.command)[0])
        plan = forward(state, _pad_to(sample, batch_size), _pad_to(decision, batch_size))
        yield jax.tree.map(lambda x: np.asarray(x)[:n], jax.device_get(plan)), n
