"""What a checkpoint holds: the `TrainState` a training run carries between steps, and its abstract twin
(shapes and dtypes only) that a checkpoint restores into."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct


@struct.dataclass
class TrainState:
    """Everything the optimisation carries between steps.

    Attributes:
      step: () int32, number of updates applied.
      params: nnx.State of the model's `nnx.Param` variables.
      rest: nnx.State of the model's other variables (RNG streams, constants
        such as mode anchors); not optimised.
      opt_state: optax state of `params`.
    """

    step: jnp.ndarray
    params: nnx.State
    rest: nnx.State
    opt_state: optax.OptState


def init_state(model: nnx.Module, tx: optax.GradientTransformation) -> tuple[nnx.GraphDef, TrainState]:
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    return graphdef, TrainState(
        step=jnp.zeros((), jnp.int32), params=params, rest=rest, opt_state=jax.jit(tx.init)(params)
    )


def abstract_state(model: nnx.Module, tx: optax.GradientTransformation, sharding) -> tuple[nnx.GraphDef, TrainState]:
    """`init_state` of a model of `jax.ShapeDtypeStruct` leaves (`model.abstract_model`), each leaf placed on
    `sharding`: the target a checkpoint restores into, with nothing computed."""
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    state = TrainState(
        step=jax.ShapeDtypeStruct((), jnp.int32), params=params, rest=rest, opt_state=jax.eval_shape(tx.init, params)
    )
    return graphdef, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), state)
