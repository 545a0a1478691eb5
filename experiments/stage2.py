"""The paper's stage 2: ASP conditioning fine-tuned from a stage-1 (kbm_only) run.

nsjax train --config experiments/kbm_only.py --workdir runs/stage1
nsjax train --config experiments/stage2.py --workdir runs/stage2 train.init_from=runs/stage1
"""

from nsjax import configs


def get_config():
    c = configs.cpu_budget()
    c.model.use_kbm = True
    c.model.use_asp = True
    c.train.init_from = "runs/stage1"
    c.train.num_steps = 400
    c.train.learning_rate = 2e-4
    c.train.warmup_steps = 50
    return c
