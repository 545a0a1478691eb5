"""Ablation: no bicycle model, no decision (direct displacement regression, SparseDrive/MomAD style)."""

from nsjax import configs


def get_config():
    c = configs.cpu_budget()
    c.model.use_kbm = False
    c.model.use_asp = False
    return c
