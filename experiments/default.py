"""Default experiment (`make train`): the full neuro-symbolic planner on the synthetic default data.

At the CPU budget of `configs.cpu_budget` (D = 128, 800 steps); for the
paper's sizes on a GPU: `nsjax train --config experiments/default.py
--workdir DIR model.d_model=256 model.num_heads=8 train.num_steps=3000`.
"""

from nsjax import configs


def get_config():
    return configs.cpu_budget()
