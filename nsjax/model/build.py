"""Constructing the planner of a config: mode anchors fitted on the training futures, then the `Planner`."""

from __future__ import annotations

import ml_collections
import numpy as np
from flax import nnx

from nsjax.data import store as store_lib
from nsjax.model._anchors import fit_mode_anchors
from nsjax.model._planner import Planner

ANCHOR_SAMPLES = 20000  # at most this many training futures feed the k-means anchors


def fit_anchors(config: ml_collections.ConfigDict, store_dir) -> np.ndarray:
    """Mode anchors from k-means over the training GT futures, per command."""
    store = store_lib.open_store(store_dir)
    n = len(store)
    idx = np.arange(n) if n <= ANCHOR_SAMPLES else np.random.default_rng(config.seed).choice(n, ANCHOR_SAMPLES, replace=False)
    samples = store.samples(np.sort(idx))
    return fit_mode_anchors(
        np.asarray(samples.future.xy),
        np.asarray(samples.future.valid),
        np.asarray(samples.command),
        modes_per_command=config.model.modes_per_command,
        seed=config.seed,
        allow_pooled=config.train.allow_pooled_anchors,
    )


def build_model(config: ml_collections.ConfigDict, anchors) -> nnx.Module:
    """The planner of `config.model` with `anchors`, its parameters drawn from `config.seed`."""
    # Built under jit: one compilation instead of one per initializer op (~40, seconds each on 2 busy cores).
    return nnx.jit(lambda: _planner(config, anchors))()


def abstract_model(config: ml_collections.ConfigDict, anchors) -> nnx.Module:
    """`build_model`'s planner with `jax.ShapeDtypeStruct` leaves: its structure without drawing (or compiling) an
    initialisation, for restoring a checkpoint into (~1 s against the ~8 s of `build_model`'s compile)."""
    return nnx.eval_shape(lambda: _planner(config, anchors))


def _planner(config: ml_collections.ConfigDict, anchors) -> Planner:
    # Separate streams: parameters from `seed`, dropout reseeded every step by the train step.
    return Planner(config.model, anchors, rngs=nnx.Rngs(params=config.seed, dropout=config.seed + 1))
