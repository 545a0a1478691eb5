"""The data-parallel train step.

Global-view code under `jax.jit`: the batch is sharded over the mesh axis
"data", parameters and optimiser state are replicated, and XLA inserts the
gradient all-reduce (the mean over the global batch), which is what a
pmapped step with `lax.pmean` of the gradients computes. One step per call,
no host round-trips inside; metrics stay on device until the loop pulls them.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from nsjax.workdir.state import TrainState

DATA_AXIS = "data"

# loss_fn(model, batch) -> (scalar loss, {term name: scalar})
LossFn = Callable[[nnx.Module, object], tuple[jnp.ndarray, dict]]


def make_mesh(num_devices: int = 0) -> Mesh:
    """A 1-D mesh over the first `num_devices` devices (0: all)."""
    devices = jax.devices()
    if num_devices:
        if num_devices > len(devices):
            raise ValueError(f"train.num_devices={num_devices} but only {len(devices)} devices are visible")
        devices = devices[:num_devices]
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def replicate(tree, mesh: Mesh):
    """Every leaf of a host-side pytree as a global array replicated over `mesh`.

    Across processes `device_put` cannot target devices of other hosts, so
    each process contributes its identical copy as its local data.
    """
    sharding = replicated(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):  # typed RNG keys: place their raw data
            return jax.random.wrap_key_data(put(jax.random.key_data(x)), impl=jax.random.key_impl(x))
        return jax.make_array_from_process_local_data(sharding, np.asarray(x))

    return jax.tree.map(put, tree)


def batch_sharded(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def shard_batch(batch, mesh: Mesh):
    """Places a host batch (numpy leaves, leading batch axis) on the mesh, split over "data".

    Each process passes its local part; the result is the global batch.
    """
    sharding = batch_sharded(mesh)
    n = mesh.devices.size // jax.process_count()
    for x in jax.tree.leaves(batch):
        if np.shape(x)[0] % n:
            raise ValueError(f"local batch of {np.shape(x)[0]} does not split over {n} local devices")
    if jax.process_count() == 1:  # the whole tree in one transfer: 1.5 vs 3.9 ms a leaf at a time (36 leaves)
        return jax.device_put(batch, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


def abstract_batch(batch, mesh: Mesh):
    """The global batch `shard_batch(batch, mesh)` places, as `jax.ShapeDtypeStruct`s (`batch`: this process's
    part, numpy leaves), for lowering the train step before the batch exists on devices."""
    sharding = batch_sharded(mesh)
    n = jax.process_count()  # each process holds an equal share of the global batch
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((np.shape(x)[0] * n,) + np.shape(x)[1:], np.asarray(x).dtype, sharding=sharding),
        batch,
    )


def _global_norm(tree) -> jnp.ndarray:
    return optax.tree.norm(tree)


def make_train_step(
    graphdef: nnx.GraphDef,
    tx: optax.GradientTransformation,
    loss_fn: LossFn,
    mesh: Mesh,
    *,
    schedule=None,
    augment=None,
    compiler_options: dict | None = None,
):
    """Returns jitted `train_step(state, batch, key) -> (state, metrics)`.

    augment: optional `augment(batch, key) -> batch`, applied inside the step
    with its own key per step (fold_in(key, step), then 1).
    compiler_options: XLA options of the step's compile (None: XLA's defaults;
    `nsjax.train.loop` passes what the config's `runtime` section decides).

    The dropout stream is reseeded with fold_in(key, step) every step, so a
    resumed run draws the same randomness as an uninterrupted one.
    `train_step.num_traces()` counts how often it was traced: more than one
    means the shapes or dtypes of its inputs changed between steps. (jit's own
    `_cache_size()` is no such count: on a multi-device mesh it holds a second
    dispatch entry after the first donated step without compiling again.)
    """
    traces = [0]

    def train_step(state: TrainState, batch, key):
        traces[0] += 1  # a Python side effect: runs once per trace, never per call
        # Merge once at the jit level (NNX variables may only be mutated at the
        # trace level that created them), then differentiate w.r.t. the Params.
        model = nnx.merge(graphdef, state.params, state.rest)
        step_key = jax.random.fold_in(key, state.step)
        nnx.reseed(model, dropout=step_key)
        if augment is not None:
            batch = augment(batch, jax.random.fold_in(step_key, 1))
        grad_fn = nnx.value_and_grad(loss_fn, argnums=nnx.DiffState(0, nnx.Param), has_aux=True)
        (loss, terms), grads = grad_fn(model, batch)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {
            "loss": loss,
            **{f"loss/{k}": v for k, v in terms.items()},
            "norm/grad": _global_norm(grads),
            "norm/param": _global_norm(params),
            "norm/update": _global_norm(updates),
        }
        if schedule is not None:
            metrics["learning_rate"] = schedule(state.step)
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    rep = replicated(mesh)
    jitted = jax.jit(train_step, out_shardings=(rep, rep), donate_argnums=(0,), compiler_options=compiler_options)
    jitted.num_traces = lambda: traces[0]
    return jitted
