"""Constructing the planner of a config: mode anchors fitted on the training futures, then the `Planner`."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from nsjax import vocab
from nsjax.data import store as store_lib
from nsjax.model._anchors import fit_mode_anchors
from nsjax.model._planner import Planner
from nsjax.runtime import tuning

ANCHOR_SAMPLES = 20000  # at most this many training futures feed the k-means anchors


def fit_anchors(config: ml_collections.ConfigDict, store_dir) -> np.ndarray:
    """Mode anchors from k-means over the training GT futures, per command."""
    store = store_lib.open_store(store_dir)
    n = len(store)
    idx = (
        np.arange(n)
        if n <= ANCHOR_SAMPLES
        else np.random.default_rng(config.seed).choice(n, ANCHOR_SAMPLES, replace=False)
    )
    samples = store.samples(np.sort(idx))
    return fit_mode_anchors(
        np.asarray(samples.future.xy),
        np.asarray(samples.future.valid),
        np.asarray(samples.command),
        modes_per_command=config.model.modes_per_command,
        seed=config.seed,
        allow_pooled=config.train.allow_pooled_anchors,
    )


@dataclasses.dataclass(frozen=True)
class Initializer:
    """The planner's jitted initialisation, traced and lowered but not yet compiled.

    The compile (`compile()`, seconds at `make train`'s config) is XLA's, with the GIL released: it can run on a
    worker thread while the caller goes on (`nsjax.train.loop` compiles it beside the input preparation).

    Attributes:
      graphdef: the planner's graph (static; captured while tracing).
      lowered: anchors (M, T, 2) float32 -> the planner's `nnx.State`, parameters drawn from `config.seed`.
      anchors_shape: (M, T, 2), what `lowered` takes.
      compiler_options: XLA options of the compile, as the config's `runtime` section decides (None: XLA's defaults).
    """

    graphdef: nnx.GraphDef
    lowered: jax.stages.Lowered
    anchors_shape: tuple[int, ...]
    compiler_options: dict | None = None

    def abstract_model(self) -> nnx.Module:
        """The planner with `jax.ShapeDtypeStruct` leaves (nothing compiled or drawn)."""
        return nnx.merge(self.graphdef, self.lowered.out_info)

    def compile(self) -> jax.stages.Compiled:
        """`lowered` compiled with `compiler_options`."""
        return self.lowered.compile(compiler_options=self.compiler_options)

    def build(self, anchors, compiled: jax.stages.Compiled | None = None) -> nnx.Module:
        """The planner with `anchors`, from `compiled` (this initialisation's compile; None: compiled here)."""
        anchors = np.asarray(anchors, np.float32)
        if anchors.shape != self.anchors_shape:
            raise ValueError(
                f"anchors shape {anchors.shape} != {self.anchors_shape}, the shape this initialisation was "
                "lowered for (3 * model.modes_per_command, model.horizon, 2)"
            )
        compiled = self.compile() if compiled is None else compiled
        return nnx.merge(self.graphdef, compiled(jnp.asarray(anchors)))


def lower_initialization(
    config: ml_collections.ConfigDict, anchors_shape: tuple[int, ...] | None = None
) -> Initializer:
    """`build_model`'s initialisation for anchors of `anchors_shape` (default: the config's (3 K, T, 2)), lowered.

    Anchors are an argument, not a constant, so the initialisation can be lowered (and compiled) before they are
    fitted: it needs only their shape. A shape the config rejects fails here, named (`Planner`'s checks)."""
    if anchors_shape is None:
        anchors_shape = (vocab.NUM_COMMANDS * config.model.modes_per_command, config.model.horizon, 2)
    captured = {}

    def initialize(anchors):
        graphdef, state = nnx.split(_planner(config, anchors))
        captured["graphdef"] = graphdef  # a Python side effect: runs once, while tracing
        return state

    # One compilation instead of one per initializer op (~40, seconds each on 2 busy cores).
    anchors_shape = tuple(anchors_shape)
    lowered = jax.jit(initialize).lower(jax.ShapeDtypeStruct(anchors_shape, jnp.float32))
    options = tuning.decide(config.get("runtime")).init_compiler_options()  # jit without a mesh: the default backend
    return Initializer(
        graphdef=captured["graphdef"], lowered=lowered, anchors_shape=anchors_shape, compiler_options=options
    )


def build_model(config: ml_collections.ConfigDict, anchors) -> nnx.Module:
    """The planner of `config.model` with `anchors`, its parameters drawn from `config.seed`."""
    return lower_initialization(config, np.shape(anchors)).build(anchors)


def abstract_model(config: ml_collections.ConfigDict, anchors) -> nnx.Module:
    """`build_model`'s planner with `jax.ShapeDtypeStruct` leaves: its structure without drawing (or compiling) an
    initialisation, for restoring a checkpoint into (~1 s against the ~8 s of `build_model`'s compile)."""
    return nnx.eval_shape(lambda: _planner(config, anchors))


def _planner(config: ml_collections.ConfigDict, anchors) -> Planner:
    # Separate streams: parameters from `seed`, dropout reseeded every step by the train step.
    return Planner(config.model, anchors, rngs=nnx.Rngs(params=config.seed, dropout=config.seed + 1))
