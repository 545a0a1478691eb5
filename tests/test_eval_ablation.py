"""experiments/ablation.py: the constant-velocity reference, the seed tables and the mini split, by hand."""

from __future__ import annotations

import sys

import jax
import numpy as np
import pytest

from nsjax import metrics
from tests.conftest import REPO_ROOT
from test_viz_frames import DT, T, V0, make_sample

sys.path.insert(0, str(REPO_ROOT / "experiments"))
import ablation  # noqa: E402


def test_constant_velocity_is_straight_ahead_at_the_history_speed():
    one = make_sample()  # its ego history moves at exactly V0 m/s
    batch = jax.tree.map(lambda x: np.stack([np.asarray(x)] * 2), one)
    pred = ablation.constant_velocity(batch, dt=DT, horizon=T)
    want = np.stack([V0 * DT * np.arange(1, T + 1), np.zeros(T)], axis=-1)
    np.testing.assert_allclose(pred, np.stack([want, want]), rtol=1e-5, atol=1e-6)


def test_feasible_fraction_reads_what_the_metric_writes():
    t = np.arange(1, 7) * 0.5
    smooth = np.stack([5.0 * t, np.zeros(6)], axis=-1)  # 5 m/s straight: within every limit
    jerky = smooth.copy()
    jerky[3, 1] = 4.0  # a 4 m lateral jump in one step: curvature and yaw rate far past any limit
    feas = metrics.kinematic_feasibility(np.stack([smooth, jerky]), dt=0.5)
    assert ablation.feasible_fraction(feas) == pytest.approx(0.5)


def test_tables_mean_and_sample_std_over_seeds():
    runs = {"kbm": [{"l2_avg": 1.0, "col_avg": 0.0, "frames": 7}, {"l2_avg": 2.0, "col_avg": 1.0, "frames": 7},
                    {"l2_avg": 3.0, "col_avg": 2.0, "frames": 7}],
            "cv": [{"l2_avg": 0.5, "col_avg": None, "frames": 7}]}
    md = ablation.markdown_table(runs, keys=("l2_avg", "col_avg")).splitlines()
    assert md[2] == "| kbm (3) | 2.000 ± 1.000 | 1.000 ± 1.000 |"  # std with ddof 1: sqrt(((1)^2 + 0 + 1^2) / 2) = 1
    assert md[3] == "| cv (1) | 0.500 | n/a |"
    compact = ablation.compact_table(runs).splitlines()
    assert compact[0].startswith("| variant (seeds) | L2 1s (m) |") and compact[0].endswith("| frames |")
    assert compact[2].startswith("| kbm (3) | n/a | n/a | n/a | 2.000 ± 1.000 |") and compact[2].endswith("| 7 |")


MINI = ("scene-0061", "scene-0103", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-0916",
        "scene-1077", "scene-1094", "scene-1100")  # the 10 scenes of nuScenes v1.0-mini


def test_mini_scenes_split_by_the_ego_training_scenes(shared_data):
    import json

    tokens = ablation.ego_train_scene_tokens(shared_data)
    by_name = {}
    for split in ("train", "val"):
        data = json.loads((shared_data / "nuscenes-ego-trajectories" / f"ego_trajectories_{split}.json").read_text())
        for entries in data["scenes"].values():
            by_name.update({e["scene_name"]: (split, e["scene_token"]) for e in entries})
    assert len(tokens) == 700 and tokens == {t for s, t in by_name.values() if s == "train"}
    seen = [n for n in MINI if by_name[n][1] in tokens]
    # RESULTS.md's "mini_unseen" table: the 4 mini scenes of the nuScenes val split.
    assert seen == ["scene-0061", "scene-0655", "scene-0757", "scene-1077", "scene-1094", "scene-1100"]
    assert [n for n in MINI if n not in seen] == ["scene-0103", "scene-0553", "scene-0796", "scene-0916"]
