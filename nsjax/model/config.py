"""Defaults of the neural planner (config key `model`)."""

from __future__ import annotations

import ml_collections

from nsjax import kbm

# Physical meaning of the decision's speed levels (`vocab.SPEEDS`), as the
# initial-speed target that path 2 of the decision embedder pulls v0 toward.
# "current" has no target: keep the measured speed (bias 0).
SPEED_TARGETS = {
    "zero": 0.0,  # m/s, stop / stay stopped
    "creep": 1.5,  # m/s (~5 km/h), walking pace: inching forward, creeping into a gap
    "slow": 4.0,  # m/s (~15 km/h), cautious: near pedestrians, in turns, through crossings
    "normal": 8.0,  # m/s (~30 km/h), ordinary urban cruising (nuScenes' typical speed)
    "fast": 12.0,  # m/s (~45 km/h), free road at an urban limit of 50 km/h
}


def get_section() -> ml_collections.ConfigDict:
    """Defaults of `nsjax.model.Planner`."""
    c = ml_collections.ConfigDict()
    # Flags of the ablations.
    c.use_kbm = True  # False: direct per-step displacement regression (SparseDrive/MomAD baseline)
    c.use_asp = True  # False: the decision is not an input
    c.use_ego_status = (
        False  # True: feed the source's ego_state (CAN bus where there is one) to the encoder and start the KBM from it
    )
    # Speed / acceleration / yaw rate derived from the timed past poses as ego-token features: they reveal
    # nothing the history does not hold. False: the paper's setting (no ego status of any kind).
    c.use_history_kinematics = True
    c.ctra_prior = (
        True  # KBM controls start from constant turn rate and acceleration (an untrained head rolls out CTRA)
    )
    # The prior's acceleration is this fraction of the one measured from three poses: that estimate is noisy
    # and decays over 3 s (on the ego train split, CTRA with the halved acceleration is the better physics
    # reference; experiments/ego_references.py).
    c.prior_acceleration_scale = 0.5
    # Sizes.
    c.d_model = 256  # D, width of every token and query
    c.num_heads = 8
    c.mlp_ratio = 4  # feed-forward width = mlp_ratio * D
    c.scene_layers = 1  # self-attention blocks over the scene tokens (ego, agents, map)
    c.decoder_layers = 2  # blocks of (mode self-attention, mode->scene cross-attention, FFN)
    c.dropout = 0.1  # in attention and feed-forward layers while training
    c.modes_per_command = 6  # M = modes_per_command * 3 commands
    c.horizon = 6  # T future steps
    c.history_steps = 4  # H past poses in Sample.ego_history
    # Input normalisation: divide raw features by these.
    c.position_scale = 50.0  # m
    c.velocity_scale = 10.0  # m/s
    c.size_scale = 5.0  # m
    c.acceleration_scale = 3.0  # m/s^2
    # Bicycle-model decoder.
    c.dt = kbm.DT  # s per step
    c.wheelbase = kbm.WHEELBASE  # m
    c.kbm_substeps = 2  # RK2 sub-steps per dt
    c.a_max = kbm.MAX_ACCELERATION  # m/s^2, |a| bound
    c.delta_max = kbm.MAX_STEERING  # rad, |delta| bound
    c.residual_scale = 1.0  # m, lambda of the residual lambda * tanh(r)
    # Decision embedder.
    c.decision_fusion = "add"  # "add": Q_plan + d; "concat": Linear([Q_plan, d])
    c.max_velocity_bias = 4.0  # m/s, |b_v| bound
    c.speed_targets = ml_collections.ConfigDict(dict(SPEED_TARGETS))  # m/s per speed level
    return c
