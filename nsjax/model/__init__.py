"""The neural planner: perception encoder -> Q_plan, decision embedder, heads, KBM decoder.

    anchors = fit_mode_anchors(future_xy, future_valid, command, modes_per_command=6, seed=0)
    planner = Planner(config.model, anchors, rngs=nnx.Rngs(config.seed))
    plan = planner(sample, decision, deterministic=False)   # nsjax.types.Plan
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
