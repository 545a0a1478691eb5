"""Checkpoints: model parameters, optimiser state, step and the grain iterator, saved together.

Restoring takes the newest checkpoint that loads: a damaged one (a truncated
or missing file, say after a disk filled up) is reported by name on stderr and
the previous one is used (docs/guarantees.md). When training resumes, the
damaged step directories are moved aside to `WORKDIR/checkpoints_damaged/`
(kept for inspection, out of orbax's way) so the run can write those steps again.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import pathlib
import shutil
import sys
import threading
import time

import grain
import jax
import numpy as np
import ml_collections
import orbax.checkpoint as ocp
from flax import nnx, traverse_util

from nsjax import model as model_lib, optim
from nsjax.errors import UserError, one_line
from nsjax.workdir import state as state_lib
from nsjax.workdir.state import TrainState

DAMAGED_DIR = "checkpoints_damaged"


class CheckpointError(UserError):
    """No checkpoint of a workdir can be used; the message names the workdir (and each damaged step)."""


def checkpoint_dir(workdir) -> pathlib.Path:
    return pathlib.Path(workdir).resolve() / "checkpoints"


def saved_steps(workdir) -> list[int]:
    """Steps with a finished checkpoint directory (orbax writes into a temporary name, then renames)."""
    directory = checkpoint_dir(workdir)
    if not directory.is_dir():
        return []
    return sorted(int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit())


def require_trained(workdir) -> None:
    """CheckpointError at once (before any data work) unless `workdir` holds a trained planner."""
    workdir = pathlib.Path(workdir)
    missing = [n for n in ("anchors.npy",) if not (workdir / n).is_file()]
    if missing or not saved_steps(workdir):
        what = f"{workdir / missing[0]}" if missing else f"a checkpoint in {checkpoint_dir(workdir)}"
        raise CheckpointError(
            f"workdir {workdir} is not trained (no {what}): run nsjax train --workdir {workdir} first"
        )


# What shapes a planner's parameters: a config that differs here from the run's cannot load its checkpoints.
SHAPING_DATA_KEYS = ("num_future", "num_history", "max_agents", "max_polylines", "points_per_polyline")


def check_matches_run(config: ml_collections.ConfigDict, workdir) -> None:
    """CheckpointError naming the keys where `config` differs from the run's own (WORKDIR/config.json) in what
    shapes the planner (`model.*`, the data shapes), before any checkpoint is read: restoring into other
    shapes fails deep in orbax with thousands of lines of tracebacks, and a training run would take its
    checkpoints for damaged ones. A workdir without config.json is not checked."""
    path = pathlib.Path(workdir) / "config.json"
    try:
        saved = traverse_util.flatten_dict(json.loads(path.read_text()), sep=".")
    except (OSError, ValueError):
        return
    now = traverse_util.flatten_dict(json.loads(config.to_json_best_effort()), sep=".")
    keys = [
        k
        for k in sorted(set(saved) | set(now))
        if (k.startswith("model.") or k in {f"data.{d}" for d in SHAPING_DATA_KEYS}) and saved.get(k) != now.get(k)
    ]
    if keys:
        shown = "; ".join(f"{k} {now.get(k)!r} here, {saved.get(k)!r} in the run" for k in keys[:4])
        raise CheckpointError(
            f"the config does not match the run in {workdir} ({path.name}): {shown}"
            + (f"; {len(keys) - 4} more" if len(keys) > 4 else "")
            + "; use the run's config, or another --workdir"
        )


def make_manager(workdir, *, keep: int) -> ocp.CheckpointManager:
    directory = pathlib.Path(workdir).resolve() / "checkpoints"
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(directory, options=options)


def save(manager: ocp.CheckpointManager, state: TrainState, data_iterator=None, *, force: bool = False) -> bool:
    """Writes the checkpoint of `state`'s step (and the data iterator's position); False when the manager's
    interval skips it. A disk that fills up mid-write is one OSError (ENOSPC) naming the step's directory, the
    half-written directory is removed, and the finished checkpoints stay as they were."""
    step = int(jax.device_get(state.step))
    items = {"state": ocp.args.StandardSave(state)}
    if data_iterator is not None:
        items["data"] = grain.checkpoint.CheckpointSave(data_iterator)
    with _quiet_writer_threads():
        try:
            saved = manager.save(step, args=ocp.args.Composite(**items), force=force)
            manager.wait_until_finished()
        except (ValueError, OSError) as e:
            if not _out_of_space(e):
                raise
            _remove_partial(pathlib.Path(manager.directory), step)
            raise OSError(
                errno.ENOSPC,
                f"no space left on device writing checkpoint step {step}",
                str(pathlib.Path(manager.directory) / str(step)),
            ) from e
    return saved


def _out_of_space(e: BaseException) -> bool:
    """Whether a write failed for a full disk or quota: an OSError's errno, or tensorstore's status text (orbax
    raises its RESOURCE_EXHAUSTED as a ValueError that carries the OS error code)."""
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    text = str(e)
    return "RESOURCE_EXHAUSTED" in text or "No space left on device" in text or "Disk quota exceeded" in text


def _remove_partial(directory: pathlib.Path, step: int) -> None:
    """Removes what a failed save of `step` left (orbax's temporary directory, never a finished step)."""
    for p in directory.glob(f"{step}.orbax-checkpoint-tmp*"):
        shutil.rmtree(p, ignore_errors=True)


@contextlib.contextmanager
def _quiet_writer_threads():
    """Within: orbax's writer threads do not print their exception and absl's log does not repeat it (the
    failure reaches the caller once, as the save's own exception; outside, both behave as before)."""
    hook, absl_logger = threading.excepthook, logging.getLogger("absl")
    level = absl_logger.level
    threading.excepthook = lambda args: None
    absl_logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        threading.excepthook = hook
        absl_logger.setLevel(level)


def _restore_step(manager, step: int, abstract_state: TrainState, data_iterator) -> TrainState:
    items = {"state": ocp.args.StandardRestore(abstract_state)}
    if data_iterator is not None:
        items["data"] = grain.checkpoint.CheckpointRestore(data_iterator)
    return manager.restore(step, args=ocp.args.Composite(**items))["state"]


def restore(
    manager: ocp.CheckpointManager,
    abstract_state: TrainState,
    data_iterator=None,
    *,
    step: int | None = None,
    move_damaged: bool = False,
) -> TrainState:
    """Restores the newest checkpoint that loads (or exactly `step`) into the shapes/shardings of
    `abstract_state`; the data iterator, when given, is restored in place.

    A checkpoint that fails to load is named in a warning on stderr and the next older one is
    tried; with `move_damaged` (the training run, the workdir's one writer) the damaged step
    directories are moved to `checkpoints_damaged/`. CheckpointError when none loads.
    """
    directory = pathlib.Path(manager.directory)
    steps = [step] if step is not None else sorted(manager.all_steps(), reverse=True)
    if not steps:
        raise CheckpointError(f"no checkpoint in {directory}")
    damaged = []
    for s in steps:
        try:
            state = _restore_step(manager, s, abstract_state, data_iterator)
        except Exception as e:  # orbax/tensorstore/grain raise many types for a damaged file: the step is unusable
            damaged.append((s, f"{type(e).__name__}: {one_line(e)[:300]}"))
            print(
                f"nsjax: warning: checkpoint {directory / str(s)} does not load ({damaged[-1][1]})"
                + ("; trying the previous one" if s != steps[-1] else ""),
                file=sys.stderr,
            )
            continue
        if damaged:
            print(
                f"nsjax: warning: using checkpoint {directory / str(s)} (step {s}) instead of the damaged "
                f"{', '.join(str(d) for d, _ in damaged)}",
                file=sys.stderr,
            )
            if move_damaged:
                _move_aside(manager, [d for d, _ in damaged])
        return state
    raise CheckpointError(f"no checkpoint in {directory} loads: " + "; ".join(f"step {d}: {why}" for d, why in damaged))


def _move_aside(manager: ocp.CheckpointManager, steps: list[int]) -> None:
    directory = pathlib.Path(manager.directory)
    aside = directory.parent / DAMAGED_DIR
    aside.mkdir(exist_ok=True)
    for s in steps:
        target = aside / f"{s}-{time.strftime('%Y%m%dT%H%M%S')}"
        shutil.move(str(directory / str(s)), str(target))
        print(f"nsjax: moved the damaged checkpoint to {target}", file=sys.stderr)
    manager.reload()  # forget the moved steps, so they can be written again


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
    print(
        f"nsjax train: {len(copied)} parameter arrays from {ckpt}; {len(fresh)} initialised fresh ({', '.join(modules) or 'none'})"
    )
    return state.replace(params=params, rest=rest)


def load_planner(
    config: ml_collections.ConfigDict, workdir, *, abstract_model: nnx.Module | None = None
) -> tuple[nnx.Module, int]:
    """The planner of the latest checkpoint in `workdir`, and its step.

    `abstract_model`: the planner's shapes (`jax.ShapeDtypeStruct` leaves) where the caller has them, e.g. the
    training run's `model.Initializer.abstract_model()`; default: traced here from `config` (~1 s)."""
    workdir = pathlib.Path(workdir)
    require_trained(workdir)
    check_matches_run(config, workdir)
    if abstract_model is None:  # shapes only: the checkpoint holds the values
        abstract_model = model_lib.abstract_model(config, np.load(workdir / "anchors.npy"))
    tx = optim.make_optimizer(config.train)
    graphdef, abstract = state_lib.abstract_state(
        abstract_model, tx, jax.sharding.SingleDeviceSharding(jax.devices()[0])
    )
    manager = make_manager(workdir, keep=config.train.keep_checkpoints)
    state = restore(manager, abstract)
    return nnx.merge(graphdef, state.params, state.rest), int(state.step)
