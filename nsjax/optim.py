"""The optimiser: AdamW, warm-up + cosine schedule, global-norm clipping.

Below the workdir: its state is part of every checkpoint, so restoring a planner (`nsjax.workdir.checkpoint`)
builds it for the shapes as training does."""

from __future__ import annotations

import ml_collections
import optax


def learning_rate_schedule(config: ml_collections.ConfigDict) -> optax.Schedule:
    """Linear warm-up from 0 to the peak, then cosine decay over the remaining steps."""
    warmup = max(min(config.warmup_steps, config.num_steps - 1), 0)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=config.learning_rate,
        warmup_steps=warmup,
        decay_steps=max(config.num_steps, warmup + 1),
        end_value=config.learning_rate * config.end_lr_factor,
    )


def make_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
    """`config` is the `train` section."""
    return optax.chain(
        optax.clip_by_global_norm(config.grad_clip_norm),
        optax.adamw(learning_rate_schedule(config), b1=config.b1, b2=config.b2, weight_decay=config.weight_decay),
    )
