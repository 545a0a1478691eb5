"""The default configuration, composed from the sections each part owns.

Each part of nsjax defines its own defaults in `nsjax/<part>/config.py` as
`get_section() -> ConfigDict`; experiment files in `experiments/` start from
`default()` and change what they study.
"""

from __future__ import annotations

import importlib

import ml_collections

# config key -> module whose get_section() provides it.
SECTIONS: dict[str, str] = {
    "kbm": "nsjax.kbm",
    "data": "nsjax.data.config",
    "metrics": "nsjax.metrics.config",
    "model": "nsjax.model.config",
    "loss": "nsjax.losses.config",
    "reasoning": "nsjax.reasoning.config",
    "train": "nsjax.train.config",
    "inputs": "nsjax.train.inputs",
    "eval": "nsjax.evaluate.config",
    "viz": "nsjax.viz.config",
}


def default() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0
    for key, module in SECTIONS.items():
        config[key] = importlib.import_module(module).get_section()
    return config
