"""`make train` at a 6 s horizon: 12 future keyframes at 0.5 s, every other setting of experiments/default.py.

The model's horizon (its decoder and the KBM rollout) follows `data.num_future`
(`nsjax.configs.SHARED`); `nsjax eval` then reports L2 / collision at 1-6 s.
`make train CONFIG=experiments/default_6s.py WORKDIR=runs/default-6s`.
"""

from nsjax import configs


def get_config():
    c = configs.cpu_budget()
    c.data.num_future = 12
    return c
