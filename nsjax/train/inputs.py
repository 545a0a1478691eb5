"""The inputs a training run needs, prepared on first use.

`inputs.source = "synthetic"` (the default): the synthetic scene generator
writes a nuScenes-format dataset, the devkit converter turns it into train
and validation stores (different seeds), and the template extractor
precomputes their decisions. `"store"`: use existing stores and decision
directories named in the config. Every step is skipped when its output is
complete, so re-running a job (or resuming it) does no work twice.
"""

from __future__ import annotations

import dataclasses
import pathlib

import ml_collections


@dataclasses.dataclass(frozen=True)
class Inputs:
    train_store: pathlib.Path
    val_store: pathlib.Path
    train_decisions: pathlib.Path
    val_decisions: pathlib.Path


def get_section() -> ml_collections.ConfigDict:
    """Defaults of input preparation (config key `inputs`)."""
    c = ml_collections.ConfigDict()
    c.source = "synthetic"  # "synthetic" | "store"
    c.data_dir = ""  # where prepared inputs go; "" -> <workdir>/data
    c.train_scenes = 24  # synthetic scenes for training
    c.val_scenes = 6  # synthetic scenes for validation (other seeds)
    c.val_seed_offset = 10_000  # validation seed = config.seed + this
    # For source = "store": existing directories.
    c.train_store = ""
    c.val_store = ""
    c.train_decisions = ""
    c.val_decisions = ""
    c.extractor = "template"  # rule extractor used to precompute decisions
    return c
