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
    runs = {
        "kbm": [
            {"l2_avg": 1.0, "col_avg": 0.0, "frames": 7},
            {"l2_avg": 2.0, "col_avg": 1.0, "frames": 7},
            {"l2_avg": 3.0, "col_avg": 2.0, "frames": 7},
        ],
        "cv": [{"l2_avg": 0.5, "col_avg": None, "frames": 7}],
    }
    md = ablation.markdown_table(runs, keys=("l2_avg", "col_avg")).splitlines()
    assert md[2] == "| kbm (3) | 2.000 ± 1.000 | 1.000 ± 1.000 |"  # std with ddof 1: sqrt(((1)^2 + 0 + 1^2) / 2) = 1
    assert md[3] == "| cv (1) | 0.500 | n/a |"
    compact = ablation.compact_table(runs).splitlines()
    assert compact[0].startswith("| variant (seeds) | L2 1s (m) |") and compact[0].endswith("| frames |")
    assert compact[2].startswith("| kbm (3) | n/a | n/a | n/a | 2.000 ± 1.000 |") and compact[2].endswith("| 7 |")


def test_results_section_is_written_from_the_committed_json(tmp_path, monkeypatch):
    runs = {"kbm": [{"l2_avg": 1.0, "frames": 7}, {"l2_avg": 3.0, "frames": 7}], "cv": [{"l2_avg": 0.5, "frames": 7}]}
    results = {
        "budget": {
            "steps": 2,
            "batch": 8,
            "d_model": 16,
            "heads": 2,
            "synth_train": 2,
            "synth_test": 1,
            "seconds": 12.0,
            "seeds": [0, 1],
        },
        "machine": {"cpus": 2},
        "elapsed_s": 5.0,
        "commit": "abc1234",
        "date": "2026-12-16",
        "tables": {"ego": runs},
    }
    md = tmp_path / "RESULTS.md"
    md.write_text("# Results\n\nprose\n")
    monkeypatch.setattr(ablation, "RESULTS_MD", md)
    ablation.write_results_md("tiny", results)
    text = md.read_text()
    assert text.startswith("# Results\n\nprose\n\n<!-- ablation-tiny:begin (written by experiments/ablation.py) -->\n")
    assert "Commit abc1234, 2026-12-16" in text and "**Real nuScenes ego-trajectory validation split" in text
    assert "| kbm (2) | n/a | n/a | n/a | 2.000 ± 1.414 |" in text and text.endswith("<!-- ablation-tiny:end -->\n")
    ablation.write_results_md("tiny", dict(results, commit="def5678"))  # rewritten in place, prose kept
    assert (
        md.read_text().count("ablation-tiny:begin") == 1 and "def5678" in md.read_text() and "prose" in md.read_text()
    )


MINI = (
    "scene-0061",
    "scene-0103",
    "scene-0553",
    "scene-0655",
    "scene-0757",
    "scene-0796",
    "scene-0916",
    "scene-1077",
    "scene-1094",
    "scene-1100",
)  # the 10 scenes of nuScenes v1.0-mini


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
