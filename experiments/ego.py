"""The full planner (bicycle model + ASP decision) on the real nuScenes ego trajectories.

    nsjax train --config experiments/ego.py --workdir runs/ego

Trains on the ego train split (28,130 keyframes of 700 scenes) and evaluates
on the 6,019 validation keyframes (5,119 with a full 3 s future), read from
`inputs.ego_dir` (default ../shared/data/nuscenes-ego-trajectories, relative
to the repository root): both are converted into ego-only stores and their
decisions precomputed on first use, under <workdir>/data. Writes the
checkpoints, eval/predictions.npz and eval/metrics.json. Sized for train +
eval within 25 minutes on a 2-core CPU from a fresh workdir (data
preparation included); RESULTS.md gives the measured time.
The ego-only store has no agents and no map, so the step encodes only the
ego token (`VectorEncoder.scene_tokens`).
"""

from nsjax import configs


def get_config():
    c = configs.cpu_budget()
    c.inputs.source = "ego-trajectories"
    c.model.use_kbm = True
    c.model.use_asp = True
    c.model.d_model = 64
    c.model.num_heads = 4
    c.model.decoder_layers = 1
    # One mode per command: an ego-only frame has no agents or map to tell modes apart, so the scorer's pick
    # is best the command's conditional mean (held-out train scenes, experiments/ego_tune.py: L2 Avg. 0.506
    # with 6 modes, 0.500 with one).
    c.model.modes_per_command = 1
    c.train.batch_size = 64
    c.train.num_steps = 6000  # 384,000 samples, 13.7 epochs of the 28,130 train keyframes
    c.train.warmup_steps = 200
    c.train.learning_rate = 1e-3
    # Gradient norms run 3-10 here: a clip at 1 scaled every step down; 10 clips only outliers.
    c.train.grad_clip_norm = 10.0
    # A scene's first keyframe (no past pose, no agents, no map) gives its modes nothing to tell them apart:
    # regress all of the command's modes there, so the chosen one learns the command's typical motion.
    c.loss.no_history_all_modes = True
    # The metric's norm (per-step Euclidean distance) rather than per-coordinate L1 (0.499 vs 0.500 there).
    c.loss.trajectory_norm = "l2"
    c.train.checkpoint_every = 2000
    c.train.log_every = 200
    c.eval.batch_size = 256
    return c
