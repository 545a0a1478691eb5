"""Checkpoints: model parameters, optimiser state, step and the grain iterator, saved together."""

from __future__ import annotations

import pathlib

import grain
import jax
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


def restore_params_from(directory, abstract_state: TrainState) -> TrainState:
    """Stage 2: the parameters (and untrained state) of another run's latest checkpoint;
    the optimiser and step start afresh."""
    manager = make_manager(directory, keep=1) if (pathlib.Path(directory) / "checkpoints").is_dir() else None
    if manager is None or manager.latest_step() is None:
        raise FileNotFoundError(f"train.init_from={directory!s}: no checkpoint under {directory}/checkpoints")
    items = {"state": ocp.args.StandardRestore(abstract_state)}
    loaded = manager.restore(manager.latest_step(), args=ocp.args.Composite(**items))["state"]
    return abstract_state.replace(params=loaded.params, rest=loaded.rest)
