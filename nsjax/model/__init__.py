"""The neural planner: perception encoder -> Q_plan, decision embedder, heads, KBM decoder.

    anchors = fit_mode_anchors(future_xy, future_valid, command, modes_per_command=6, seed=0)
    planner = Planner(config.model, anchors, rngs=nnx.Rngs(params=seed, dropout=seed + 1))
    plan = planner(sample, decision, deterministic=False)   # nsjax.types.Plan

Layout: M = 3 K modes, mode m belongs to command m // K (`vocab.COMMANDS`
order), the layout of the anchors; inference takes the best-scoring mode of
the sample's command (`select_mode`).

Start state: with `use_ego_status` off (the default) the bicycle model
starts from the speed, acceleration and yaw rate derived from the timed ego
history (`history_kinematics`: real timestamps, uneven-gap second-order
differences); with it on, from `ego_state` where valid. A scene's first
keyframe (no past pose) gets a speed learned from the scene and the
navigation command (`Planner.start_speed`). The
controls start from constant turn rate and acceleration (`ctra_controls`,
`model.ctra_prior`), so an untrained head rolls out CTRA. The decision's
velocity bias is added to v0: v0' = v0 + b_v (`Plan.initial_speed`,
`Plan.velocity_bias`); its gate sees the decision, v0 and the scene.
`model.use_history_kinematics` feeds those derived kinematics to the ego
token (on by default; off is the paper's "no ego status" setting).

Speed levels (`vocab.SPEEDS`, `config.SPEED_TARGETS`): current = keep v0
(b_v = 0); zero = 0 m/s (stop); creep = 1.5 m/s; slow = 4 m/s; normal =
8 m/s; fast = 12 m/s. b_v moves v0 a learned fraction of the way to the
target, at most `max_velocity_bias`.
"""

from nsjax.model._anchors import AnchorFitError, fit_mode_anchors, kmeans
from nsjax.model._decision import DecisionEmbedder, speed_target_table, velocity_bias
from nsjax.model._encoder import ModeAnchors, VectorEncoder
from nsjax.model._heads import PlanHeads, kbm_trajectories, make_plan, mode_commands, select_mode
from nsjax.model._kinematics import HistoryKinematics, ctra_controls, history_kinematics, history_step_features
from nsjax.model._planner import Planner, StartState, estimate_initial_speed, initial_speed, start_state
from nsjax.model.build import (
    ANCHOR_SAMPLES,
    Initializer,
    abstract_model,
    build_model,
    fit_anchors,
    lower_initialization,
)
from nsjax.model.config import SPEED_TARGETS, get_section

__all__ = [
    "ANCHOR_SAMPLES",
    "AnchorFitError",
    "HistoryKinematics",
    "Initializer",
    "abstract_model",
    "build_model",
    "fit_anchors",
    "StartState",
    "ctra_controls",
    "history_kinematics",
    "history_step_features",
    "start_state",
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
    "lower_initialization",
    "make_plan",
    "mode_commands",
    "select_mode",
    "speed_target_table",
    "velocity_bias",
]
