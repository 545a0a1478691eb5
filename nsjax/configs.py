"""The default configuration, composed from the sections each part owns.

Each part of nsjax defines its own defaults in `nsjax/<part>/config.py` as
`get_section() -> ConfigDict`; experiment files in `experiments/` start from
`default()` and change what they study. `default()` holds the paper's sizes
(D = 256, 3,000 steps: a GPU budget); `cpu_budget()` is what `make train`
and the ablation configs run on a 2-core CPU in about 10 minutes.
"""

from __future__ import annotations

import importlib

import ml_collections

# config key -> module whose get_section() provides it ("module:function" for another function's name).
SECTIONS: dict[str, str] = {
    "data": "nsjax.data.config",
    "metrics": "nsjax.metrics.config",
    "model": "nsjax.model.config",
    "loss": "nsjax.losses.config",
    "reasoning": "nsjax.reasoning.config",
    "train": "nsjax.train.config",
    "inputs": "nsjax.workdir.config",
    "eval": "nsjax.evaluate.config",
    "viz": "nsjax.viz.config",
    "runtime": "nsjax.runtime.config",
}


# One owner per quantity: the data section declares the time grid, and the sections that repeat it hold a
# reference to it (ml_collections FieldReference), so `model.horizon=12` and `data.num_future=12` set both.
SHARED: dict[str, str] = {
    "model.dt": "data.dt",
    "model.horizon": "data.num_future",
    "model.history_steps": "data.num_history",
    "metrics.planning.dt": "data.dt",
}


def _link(config: ml_collections.ConfigDict, key: str, owner: str) -> None:
    *owner_path, owner_leaf = owner.split(".")
    *path, leaf = key.split(".")
    node, source = config, config
    for part in path:
        node = node[part]
    for part in owner_path:
        source = source[part]
    node[leaf] = source.get_ref(owner_leaf)


def default() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0
    for key, where in SECTIONS.items():
        module, _, function = where.partition(":")
        config[key] = getattr(importlib.import_module(module), function or "get_section")()
    for key, owner in SHARED.items():
        _link(config, key, owner)
    return config


def cpu_budget(config: ml_collections.ConfigDict | None = None) -> ml_collections.ConfigDict:
    """`config` (default: `default()`) at the size `make train` trains in ~10 min on 2 CPU cores.

    Measured here (2 cores, shared): D = 256 runs ~3 samples/s, D = 128
    ~25-50 samples/s; 800 steps of 32 samples are ~13 epochs of 48 scenes.
    """
    c = default() if config is None else config
    c.model.d_model = 128
    c.model.num_heads = 4
    c.inputs.train_scenes = 48
    c.train.num_steps = 800
    c.train.warmup_steps = 50
    c.train.checkpoint_every = 200
    return c
