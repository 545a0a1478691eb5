"""Ablation: the full neuro-symbolic planner (bicycle model + ASP decision), trained from scratch."""

from nsjax import configs


def get_config():
    c = configs.cpu_budget()
    c.model.use_kbm = True
    c.model.use_asp = True
    return c
