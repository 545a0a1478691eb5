"""Default experiment: the full neuro-symbolic planner on the synthetic default data."""

from nsjax import configs


def get_config():
    return configs.default()
