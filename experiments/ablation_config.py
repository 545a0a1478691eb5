"""The ablation's variants and budgets, defined once: `get_config("variant=kbm,budget=small")`.

    nsjax train --config experiments/ablation_config.py:variant=kbm,budget=small --workdir DIR

Variants (the paper's Table 3 rows): `baseline` (direct displacement
regression, no decision), `kbm` (bicycle-model decoder, no decision; the
paper's stage 1), `kbm_asp` (bicycle model + ASP decision). Budgets: `default`
is `make train`'s size (`nsjax.configs.cpu_budget`); `tiny`, `small` and
`medium` are the sizes of experiments/ablation.py and notebooks/ablations.ipynb
(model width, steps, batch, and the synthetic scene counts they train and test
on). experiments/{baseline,kbm_only,kbm_asp}.py are this file at the default
budget.
"""

from nsjax import config as config_lib, configs

VARIANTS = {  # name -> (model.use_kbm, model.use_asp)
    "baseline": (False, False),
    "kbm": (True, False),
    "kbm_asp": (True, True),
}
# Model / training sizes, the synthetic data they use (train / test scenes of `seconds`), the seeds the ablation
# averages over. "small" is RESULTS.md's size on 2 shared CPU cores.
BUDGETS = {
    "tiny": {
        "steps": 2,
        "batch": 8,
        "d_model": 16,
        "heads": 2,
        "synth_train": 2,
        "synth_test": 1,
        "seconds": 12.0,
        "seeds": (0,),
    },
    "small": {
        "steps": 150,
        "batch": 16,
        "d_model": 32,
        "heads": 2,
        "synth_train": 16,
        "synth_test": 6,
        "seconds": 20.0,
        "seeds": (0, 1, 2),
    },
    # "medium": more training on the real ego data (experiments/ablation.py --parts ego,mini --transfer-from ego).
    "medium": {
        "steps": 500,
        "batch": 32,
        "d_model": 32,
        "heads": 2,
        "synth_train": 16,
        "synth_test": 6,
        "seconds": 20.0,
        "seeds": (0, 1, 2),
    },
}


def budget_config(budget: dict):
    """The default config at a budget's model / training / synthetic-data size."""
    c = configs.default()
    c.model.d_model = budget["d_model"]
    c.model.num_heads = budget["heads"]
    c.model.decoder_layers = 1
    c.train.batch_size = budget["batch"]
    c.train.num_steps = budget["steps"]
    c.train.warmup_steps = max(1, budget["steps"] // 20)
    c.train.log_every = max(1, min(50, budget["steps"]))
    c.train.checkpoint_every = budget["steps"]
    c.train.keep_checkpoints = 1
    c.train.allow_pooled_anchors = True  # small synthetic sets need not hold every command's futures
    c.inputs.train_scenes = budget["synth_train"]
    c.inputs.val_scenes = budget["synth_test"]
    c.data.synthetic_seconds = budget["seconds"]
    c.eval.batch_size = 128
    return c


def get_config(arg=None):
    a = config_lib.parse_arg(arg, variant="kbm_asp", budget="default")
    if a.variant not in VARIANTS:
        raise config_lib.ConfigError(f"variant={a.variant!r}: expected one of {', '.join(VARIANTS)}")
    if a.budget != "default" and a.budget not in BUDGETS:
        raise config_lib.ConfigError(f"budget={a.budget!r}: expected default or one of {', '.join(BUDGETS)}")
    c = configs.cpu_budget() if a.budget == "default" else budget_config(BUDGETS[a.budget])
    c.model.use_kbm, c.model.use_asp = VARIANTS[a.variant]
    return c
