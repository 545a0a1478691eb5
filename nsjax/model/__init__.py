"""The neural planner: perception encoder -> Q_plan, decision embedder, heads, KBM decoder.

    anchors = fit_mode_anchors(future_xy, future_valid, command, modes_per_command=6, seed=0)
    planner = Planner(config.model, anchors, rngs=nnx.Rngs(params=seed, dropout=seed + 1))
    plan = planner(sample, decision, deterministic=False)   # nsjax.types.Plan

Layout: M = 3 K modes, mode m belongs to command m // K (`vocab.COMMANDS`
order), the layout of the anchors; inference takes the best-scoring mode of
the sample's command (`select_mode`).

v0: with `use_ego_status` off (the default, the paper's fair comparison)
the bicycle model starts from the speed estimated from the ego history
alone (`estimate_initial_speed`, second-order backward difference); with it
on, from `ego_state.speed` where valid. The decision's velocity bias is
added to that: v0' = v0 + b_v (`Plan.initial_speed`, `Plan.velocity_bias`).

Speed levels (`vocab.SPEEDS`, `config.SPEED_TARGETS`): current = keep v0
(b_v = 0); zero = 0 m/s (stop); creep = 1.5 m/s; slow = 4 m/s; normal =
8 m/s; fast = 12 m/s. b_v moves v0 a learned fraction of the way to the
target, at most `max_velocity_bias`.
"""

from nsjax.model._anchors import AnchorFitError, fit_mode_anchors, kmeans
from nsjax.model._decision import DecisionEmbedder, speed_target_table, velocity_bias
from nsjax.model._encoder import ModeAnchors, VectorEncoder
from nsjax.model._heads import PlanHeads, kbm_trajectories, make_plan, mode_commands, select_mode
from nsjax.model._planner import Planner, estimate_initial_speed, initial_speed
from nsjax.model.config import SPEED_TARGETS, get_section

__all__ = [
    "AnchorFitError",
    "DecisionEmbedder",
    "ModeAnchors",
    "PlanHeads",
    "Planner",
    "SPEED_TARGETS",
    "VectorEncoder",
    "estimate_initial_speed",
    "fit_mode_anchors",
    "get_section",
    "initial_speed",
    "kbm_trajectories",
    "kmeans",
    "make_plan",
    "mode_commands",
    "select_mode",
    "speed_target_table",
    "velocity_bias",
]
