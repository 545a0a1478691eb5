"""The inputs a training run needs, prepared on first use.

`inputs.source = "synthetic"` (the default): the synthetic scene generator
writes a nuScenes-format dataset, the devkit converter turns it into train
and validation stores (different seeds), and the template extractor
precomputes their decisions. `"ego-trajectories"`: the real nuScenes ego
keyframe trajectories (`inputs.ego_dir`, the train and val JSON files) are
converted into ego-only stores (no agents, no map: sizes 0) and their
decisions precomputed. `"store"`: use existing stores and decision
directories named in the config. Every step is skipped when its output is
complete, so re-running a job (or resuming it) does no work twice.

The validation split is prepared in a background process (at the lowest
CPU priority where `runtime.nice_background_split` is on) while this one
prepares the train split: it runs on what the train split leaves idle (a
core while the train scenes are written, loaded and converted, one process
at a time), and gives way where both cores are busy. Its store and decisions are the same as when made here; what it
prints is printed here once it is done.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import multiprocessing
import os
import pathlib

import ml_collections

from nsjax.data import convert, decisions as decisions_store
from nsjax.data import store as store_lib
from nsjax.reasoning import precompute
from nsjax.runtime import tuning


@dataclasses.dataclass(frozen=True)
class Inputs:
    train_store: pathlib.Path
    val_store: pathlib.Path
    train_decisions: pathlib.Path
    val_decisions: pathlib.Path


def _decisions(
    config: ml_collections.ConfigDict, store_dir: pathlib.Path, out_dir: pathlib.Path, *, progress: bool = True
) -> pathlib.Path:
    if decisions_store.decided_on(out_dir, store_lib.open_store(store_dir)):
        return out_dir
    # decisions of an older store (the dataset was written again) are replaced, not joined to the new one
    stale = (out_dir / decisions_store.DECISIONS_FILE).is_file()
    precompute.precompute(
        store_dir,
        out_dir,
        config=config.reasoning,
        extractor=config.inputs.extractor,
        progress=progress,
        overwrite=stale,
    )
    return out_dir


def ego_store(config: ml_collections.ConfigDict, split: str, out: pathlib.Path) -> pathlib.Path:
    """The ego trajectories of one split as a store at `out` (converted on first use; complete stores are kept)."""
    ego_dir = pathlib.Path(config.inputs.ego_dir)
    if not ego_dir.exists():
        raise FileNotFoundError(
            f"inputs.ego_dir={str(ego_dir)!r} does not exist (run from the repository root, or set it)"
        )
    data = config.data.copy_and_resolve_references()
    data.split = split
    convert.convert_source("ego-trajectories", out, config=data, input_path=ego_dir, progress=False)
    return out


def _make_store(
    config: ml_collections.ConfigDict, data_dir: pathlib.Path, split: str, *, progress: bool = True
) -> pathlib.Path:
    """The store of `split` ("train" or "val") under `data_dir` (made on first use)."""
    c = config.inputs
    if c.source == "ego-trajectories":
        return ego_store(config, split, data_dir / split / "store")
    scenes, seed = (
        (c.train_scenes, config.seed) if split == "train" else (c.val_scenes, config.seed + c.val_seed_offset)
    )
    return convert.synthetic_store(data_dir / split, num_scenes=scenes, seed=seed, seconds=config.data.synthetic_seconds,
                                   config=config.data, progress=progress)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class SplitDone:
    """What a background split preparation hands back: its store and decisions, what it printed, and where it ran."""

    store: pathlib.Path
    decisions: pathlib.Path
    output: str
    pid: int
    niceness: int


def _split(
    config: ml_collections.ConfigDict, data_dir: pathlib.Path, split: str, *, progress: bool = True
) -> tuple[pathlib.Path, pathlib.Path]:
    """(store, decisions) of a split under `data_dir`, each made on first use."""
    store_dir = _make_store(config, data_dir, split, progress=progress)
    return store_dir, _decisions(config, store_dir, data_dir / split / "decisions", progress=progress)


def _prepare_split(config: ml_collections.ConfigDict, data_dir: pathlib.Path, split: str) -> SplitDone:
    """`_split` without progress bars, its printed lines kept (runs in the background process)."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        store_dir, decisions = _split(config, data_dir, split, progress=False)
    return SplitDone(store=store_dir, decisions=decisions, output=printed.getvalue(), pid=os.getpid(),
                     niceness=os.nice(0))  # fmt: skip


class BackgroundSplit:
    """`_prepare_split` in one spawned process, its niceness raised as the config's `runtime` section decides, as a
    context manager: `result()` waits for it (and re-raises its error); leaving the block ends the process, done or
    not (after an error there, the split is not waited for). Spawned, not forked: the caller may hold JAX's threads."""

    def __init__(self, config: ml_collections.ConfigDict, data_dir: pathlib.Path, split: str):
        niceness = tuning.decide(config.get("runtime")).background_niceness()
        self._pool = multiprocessing.get_context("spawn").Pool(1, initializer=os.nice, initargs=(niceness,))
        self._job = self._pool.apply_async(_prepare_split, (config, data_dir, split))

    def __enter__(self) -> BackgroundSplit:
        return self

    def __exit__(self, *exc) -> None:
        self._pool.terminate()
        self._pool.join()

    def result(self) -> SplitDone:
        return self._job.get()


def prepare(config: ml_collections.ConfigDict, workdir, *, on_train_store=None, background: bool = True) -> Inputs:
    """Makes (or finds) the train/val stores and their decisions; prints where they are.

    on_train_store: called with the train store's path as soon as it exists, before its decisions are made
    (`nsjax.train.loop` lowers the train step there and compiles it beside them).
    background: prepare the validation split in a background process (see the module docstring) unless its
    decisions already exist; False: here, after the train split.
    """
    c = config.inputs
    notify = on_train_store if on_train_store is not None else (lambda store_dir: None)
    if c.source == "store":
        missing = [k for k in ("train_store", "val_store", "train_decisions", "val_decisions") if not c[k]]
        if missing:
            raise ValueError(f"inputs.source='store' needs inputs.{', inputs.'.join(missing)}")
        prepared = Inputs(
            *(pathlib.Path(c[k]) for k in ("train_store", "val_store", "train_decisions", "val_decisions"))
        )
        notify(prepared.train_store)
        return prepared
    if c.source not in ("synthetic", "ego-trajectories"):
        raise ValueError(f"inputs.source must be 'synthetic', 'ego-trajectories' or 'store', got {c.source!r}")

    data_dir = pathlib.Path(c.data_dir) if c.data_dir else pathlib.Path(workdir) / "data"
    val_decided = (data_dir / "val" / "decisions" / decisions_store.DECISIONS_FILE).is_file()
    in_background = background and not val_decided
    with BackgroundSplit(config, data_dir, "val") if in_background else contextlib.nullcontext() as val:
        train_store = _make_store(config, data_dir, "train")
        notify(train_store)
        train_decisions = _decisions(config, train_store, data_dir / "train" / "decisions")
        if val is None:
            val_store, val_decisions = _split(config, data_dir, "val")
        else:
            done = val.result()
            print(done.output, end="")
            val_store, val_decisions = done.store, done.decisions
    prepared = Inputs(train_store=train_store, val_store=val_store, train_decisions=train_decisions,
                      val_decisions=val_decisions)  # fmt: skip
    print(f"nsjax inputs: train store {prepared.train_store}, val store {prepared.val_store}, decisions beside them")
    return prepared
