"""Defaults of evaluation (config key `eval`)."""

from __future__ import annotations

import ml_collections


def get_section() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.batch_size = 64  # planning batch; the last one is padded so the forward compiles once
    c.split = "val"  # which prepared inputs to evaluate: "val" | "train"
    c.disable_axiom = ""  # counterfactual: re-decide and re-plan the split without this axiom ("" = none)
    return c
