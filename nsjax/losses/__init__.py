"""Composable loss terms of the planner.

total, metrics = total_loss(plan, sample, decision, config.loss)
"""

from nsjax.losses._combine import TERMS, LossTerm, UnknownLossTermError, check_weights, combine, register, total_loss
from nsjax.losses._terms import (
    action_classification,
    anisotropic_residual,
    control_smoothness,
    focal_mode_classification,
    masked_mean,
    trajectory_regression,
    winner_mode,
)
from nsjax.losses.config import get_section

__all__ = [
    "TERMS",
    "LossTerm",
    "UnknownLossTermError",
    "action_classification",
    "anisotropic_residual",
    "check_weights",
    "combine",
    "control_smoothness",
    "focal_mode_classification",
    "get_section",
    "masked_mean",
    "register",
    "total_loss",
    "trajectory_regression",
    "winner_mode",
]
