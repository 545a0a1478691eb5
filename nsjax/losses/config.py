"""Defaults of the losses (config key `loss`)."""

from __future__ import annotations

import ml_collections


def get_section() -> ml_collections.ConfigDict:
    """Terms and weights (`loss.weights`, names of `nsjax.losses.TERMS`) and their hyper-parameters."""
    c = ml_collections.ConfigDict()
    c.weights = ml_collections.ConfigDict(
        {
            "trajectory": 1.0,  # per m of L1 error of the WTA mode
            "mode_cls": 0.5,  # focal loss of the mode scores
            "residual": 0.1,  # per m of weighted |residual|
            "smoothness": 0.1,  # per (m/s^2)^2 / rad^2 of step-to-step control change
            "action_cls": 0.1,  # auxiliary action cross-entropy (nats)
        }
    )
    c.trajectory_norm = "l1"  # "l1" | "l2"
    # True: on a frame without a past pose every mode of the command is regressed (not the WTA winner), so
    # the mode the scorer picks there learns the command's typical motion, not one cluster of it.
    c.no_history_all_modes = False
    c.focal_gamma = 2.0  # focusing exponent; 0 gives plain cross-entropy
    c.residual_longitudinal_weight = 1.0  # per m of |r_x|
    c.residual_lateral_weight = 10.0  # per m of |r_y|: lateral deviation from physics costs 10x
    c.smoothness_acceleration_weight = 1.0  # per (m/s^2)^2
    c.smoothness_steering_weight = 10.0  # per rad^2; steering ranges ~10x smaller than acceleration
    return c
