"""A run's config: the defaults of its inputs (config key `inputs`) and the values that cannot work.

`check_config` is shared by everything that starts on a workdir (training, evaluation), so bad values fail
before any data work whichever command reads them first.
"""

from __future__ import annotations

import ml_collections

from nsjax.config import ConfigError
from nsjax.reasoning.config import check_section
from nsjax.runtime import config as runtime_config


def get_section() -> ml_collections.ConfigDict:
    """Defaults of input preparation (config key `inputs`; `nsjax.workdir.inputs` prepares them)."""
    c = ml_collections.ConfigDict()
    c.source = "synthetic"  # "synthetic" | "ego-trajectories" | "store"
    c.data_dir = ""  # where prepared inputs go; "" -> <workdir>/data
    c.train_scenes = 24  # synthetic scenes for training
    c.val_scenes = 6  # synthetic scenes for validation (other seeds)
    c.val_seed_offset = 10_000  # validation seed = config.seed + this
    # For source = "ego-trajectories": the folder of ego_trajectories_{train,val}.json (relative: to the working directory).
    c.ego_dir = "../shared/data/nuscenes-ego-trajectories"
    # For source = "store": existing directories.
    c.train_store = ""
    c.val_store = ""
    c.train_decisions = ""
    c.val_decisions = ""
    c.extractor = "template"  # rule extractor used to precompute decisions
    return c


# dotted key -> (kind, bound): checked by `check_config` before any data work (num_steps=-5 used
# to "train" and write a checkpoint line, log_every=0 failed with ZeroDivisionError after data preparation).
_CHECKS = {
    "train.num_steps": "int>=1",
    "train.batch_size": "int>=1",
    "train.log_every": "int>=1",
    "train.checkpoint_every": "int>=1",
    "train.keep_checkpoints": "int>=1",
    "train.warmup_steps": "int>=0",
    "train.learning_rate": ">=0",
    "train.num_devices": "int>=0",
    "train.pack_buckets": "int>=0",
    "data.num_future": "int>=1",
    "data.num_history": "int>=1",
    "data.dt": ">0",
    "data.max_agents": "int>=1",
    "data.max_gt_boxes": "int>=1",
    "data.max_polylines": "int>=1",
    "data.points_per_polyline": "int>=2",
    "data.scenes_per_shard": "int>=1",
    "data.synthetic_scenes": "int>=1",
    "data.synthetic_seconds": ">0",
    "eval.batch_size": "int>=1",
    "train.mirror_probability": "0..1",
}


def _lookup(config, dotted: str):
    node = config
    for part in dotted.split("."):
        if not hasattr(node, "get") or part not in node:
            return _MISSING
        node = node[part]
    return node


_MISSING = object()


def check_config(config) -> None:
    """ConfigError naming the first key of an experiment config whose value cannot work (counts < 1, ...)."""
    for key, rule in _CHECKS.items():
        v = _lookup(config, key)
        if v is _MISSING:
            continue
        if rule.startswith("int"):
            low = int(rule.split(">=")[1])
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ConfigError(f"{key}={v!r}: must be an integer >= {low}")
        elif rule == "0..1":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
                raise ConfigError(f"{key}={v!r}: must be a number between 0 and 1")
        elif rule == ">=0":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
                raise ConfigError(f"{key}={v!r}: must be a number >= 0")
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise ConfigError(f"{key}={v!r}: must be a number > 0")
    if "reasoning" in config:
        check_section(config.reasoning, prefix="reasoning.")
    if "runtime" in config:
        runtime_config.check_section(config.runtime)
