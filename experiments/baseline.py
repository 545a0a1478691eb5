"""Ablation: no bicycle model, no decision (direct displacement regression, SparseDrive/MomAD style).

Defined in experiments/ablation_config.py (variant=baseline at the default budget), with the other variants.
"""

import pathlib

from nsjax import config as config_lib


def get_config():
    return config_lib.load_config_file(
        pathlib.Path(__file__).with_name("ablation_config.py").as_posix() + ":variant=baseline"
    )
