"""Checkpoints: model parameters, optimiser state, step and the grain iterator, saved together."""

from __future__ import annotations

import pathlib

import grain
import jax
import numpy as np
import orbax.checkpoint as ocp

from nsjax.train.step import TrainState


def make_manager(workdir, *, keep: int) -> ocp.CheckpointManager:
    directory = pathlib.Path(workdir).resolve() / "checkpoints"
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(directory, options=options)


def save(manager: ocp.CheckpointManager, state: TrainState, data_iterator=None, *, force: bool = False) -> bool:
    step = int(jax.device_get(state.step))
    items = {"state": ocp.args.StandardSave(state)}
    if data_iterator is not None:
        items["data"] = grain.checkpoint.CheckpointSave(data_iterator)
    saved = manager.save(step, args=ocp.args.Composite(**items), force=force)
    manager.wait_until_finished()
    return saved


def restore(manager: ocp.CheckpointManager, abstract_state: TrainState, data_iterator=None, *, step: int | None = None) -> TrainState:
    """Restores the latest (or `step`) checkpoint into the shapes/shardings of `abstract_state`;
    the data iterator, when given, is restored in place."""
    step = manager.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {manager.directory}")
    items = {"state": ocp.args.StandardRestore(abstract_state)}
    if data_iterator is not None:
        items["data"] = grain.checkpoint.CheckpointRestore(data_iterator)
    restored = manager.restore(step, args=ocp.args.Composite(**items))
    return restored["state"]


def _path_key(path) -> tuple[str, ...]:
    """A pytree path as the tuple of names orbax stores it under."""
    return tuple(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def _overlay(target, source_flat: dict, *, skip=()) -> tuple[object, list[str], list[str]]:
    """Copies every leaf of `source_flat` whose path and shape match into `target`."""
    copied, fresh = [], []

    def pick(path, x):
        key = _path_key(path)
        src = source_flat.get(key)
        if src is not None and not any(s in key for s in skip) and np.shape(src) == np.shape(x):
            copied.append("/".join(key))
            return jax.numpy.asarray(src, dtype=x.dtype)
        fresh.append("/".join(key))
        return x

    return jax.tree_util.tree_map_with_path(pick, target), copied, fresh


def restore_params_from(directory, state: TrainState) -> TrainState:
    """Stage 2: parameters (and constants such as mode anchors) of another run's
    latest checkpoint, wherever path and shape match; the rest (e.g. the
    decision embedder a stage-1 model lacks) keeps its fresh initialisation,
    and the optimiser and step start afresh."""
    from flax import traverse_util

    ckpt = pathlib.Path(directory) / "checkpoints"
    manager = make_manager(directory, keep=1) if ckpt.is_dir() else None
    if manager is None or manager.latest_step() is None:
        raise FileNotFoundError(f"train.init_from={directory!s}: no checkpoint under {ckpt}")
    raw = manager.restore(manager.latest_step(), args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
    params, copied, fresh = _overlay(state.params, traverse_util.flatten_dict(raw["params"]))
    if not copied:
        raise ValueError(f"train.init_from={directory!s}: no parameter of that checkpoint matches this model")
    rest, _, _ = _overlay(state.rest, traverse_util.flatten_dict(raw["rest"]), skip=("rngs",))
    modules = sorted({f.split("/")[0] for f in fresh})
    print(f"nsjax train: {len(copied)} parameter arrays from {ckpt}; {len(fresh)} initialised fresh ({', '.join(modules) or 'none'})")
    return state.replace(params=params, rest=rest)
