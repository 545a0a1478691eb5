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
"""

from __future__ import annotations

import dataclasses
import pathlib

import ml_collections

from nsjax.data import convert, decisions as decisions_store
from nsjax.reasoning import precompute


@dataclasses.dataclass(frozen=True)
class Inputs:
    train_store: pathlib.Path
    val_store: pathlib.Path
    train_decisions: pathlib.Path
    val_decisions: pathlib.Path


def _decisions(config: ml_collections.ConfigDict, store_dir: pathlib.Path, out_dir: pathlib.Path) -> pathlib.Path:
    if (out_dir / decisions_store.DECISIONS_FILE).is_file():
        return out_dir
    precompute.precompute(store_dir, out_dir, config=config.reasoning, extractor=config.inputs.extractor)
    return out_dir


def ego_store(config: ml_collections.ConfigDict, split: str, out: pathlib.Path) -> pathlib.Path:
    """The ego trajectories of one split as a store at `out` (converted on first use; complete stores are kept)."""
    ego_dir = pathlib.Path(config.inputs.ego_dir)
    if not ego_dir.exists():
        raise FileNotFoundError(f"inputs.ego_dir={str(ego_dir)!r} does not exist (run from the repository root, or set it)")
    data = config.data.copy_and_resolve_references()
    data.split = split
    convert.convert_source("ego-trajectories", out, config=data, input_path=ego_dir, progress=False)
    return out


def prepare(config: ml_collections.ConfigDict, workdir, *, on_train_store=None) -> Inputs:
    """Makes (or finds) the train/val stores and their decisions; prints where they are.

    on_train_store: called with the train store's path as soon as it exists, before its decisions and the
    validation store are made (`nsjax.train.loop` lowers the train step there and compiles it beside them).
    """
    c = config.inputs
    notify = on_train_store if on_train_store is not None else (lambda store_dir: None)
    if c.source == "store":
        missing = [k for k in ("train_store", "val_store", "train_decisions", "val_decisions") if not c[k]]
        if missing:
            raise ValueError(f"inputs.source='store' needs inputs.{', inputs.'.join(missing)}")
        prepared = Inputs(*(pathlib.Path(c[k]) for k in ("train_store", "val_store", "train_decisions", "val_decisions")))
        notify(prepared.train_store)
        return prepared
    if c.source not in ("synthetic", "ego-trajectories"):
        raise ValueError(f"inputs.source must be 'synthetic', 'ego-trajectories' or 'store', got {c.source!r}")

    data_dir = pathlib.Path(c.data_dir) if c.data_dir else pathlib.Path(workdir) / "data"

    def make_store(split: str) -> pathlib.Path:
        if c.source == "ego-trajectories":
            return ego_store(config, split, data_dir / split / "store")
        scenes, seed = (c.train_scenes, config.seed) if split == "train" else (c.val_scenes, config.seed + c.val_seed_offset)
        return convert.synthetic_store(
            data_dir / split, num_scenes=scenes, seed=seed, seconds=config.data.synthetic_seconds, config=config.data
        )

    train_store = make_store("train")
    notify(train_store)
    train_decisions = _decisions(config, train_store, data_dir / "train" / "decisions")
    val_store = make_store("val")
    prepared = Inputs(
        train_store=train_store,
        val_store=val_store,
        train_decisions=train_decisions,
        val_decisions=_decisions(config, val_store, data_dir / "val" / "decisions"),
    )
    print(f"nsjax inputs: train store {prepared.train_store}, val store {prepared.val_store}, decisions beside them")
    return prepared
