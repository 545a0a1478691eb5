"""Ablation: bicycle-model decoder, no decision input. Also the paper's stage 1."""

from nsjax import configs


def get_config():
    c = configs.cpu_budget()
    c.model.use_kbm = True
    c.model.use_asp = False
    return c
