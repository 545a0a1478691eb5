"""Smoke test: the whole job (data, decisions, train, eval) on a tiny budget, about a minute here."""

from nsjax import configs


def get_config():
    c = configs.default()
    c.inputs.train_scenes = 3
    c.inputs.val_scenes = 1
    c.data.synthetic_seconds = 12.0
    c.model.d_model = 32
    c.model.num_heads = 2
    c.model.decoder_layers = 1
    c.train.batch_size = 8
    c.train.num_steps = 20
    c.train.warmup_steps = 5
    c.train.log_every = 5
    c.train.checkpoint_every = 10
    c.train.allow_pooled_anchors = True  # 3 scenes need not contain every command
    return c
