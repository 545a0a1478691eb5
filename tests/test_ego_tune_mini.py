"""experiments/ego_tune.py (held-out train scenes) and experiments/ego_mini.py (the ego-input view of a scene)."""

from __future__ import annotations

import importlib.util
import json
import pathlib

import jax
import numpy as np
import pytest

from tests.test_viz_frames import make_sample

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


tune = _load("ego_tune")
mini = _load("ego_mini")


def _scene(token: str, n: int = 3) -> dict:
    return {"scene_token": token, "scene_name": f"scene-{token}", "timestamps": [k * 500_000 for k in range(n)],
            "trajectory": [[2.0 * k, 0.0, 0.0] for k in range(n)]}  # fmt: skip


def test_holdout_split_is_disjoint_by_scene_token_and_deterministic(tmp_path):
    ego = tmp_path / "ego"
    ego.mkdir()
    scenes = {"boston": [_scene(f"b{i:02d}") for i in range(7)], "singapore": [_scene(f"s{i:02d}") for i in range(5)]}
    (ego / "ego_trajectories_train.json").write_text(json.dumps({"split": "train", "num_scenes": 12, "scenes": scenes}))
    out = tune.split_train_json(ego, tmp_path / "a", holdout=3)
    tokens = {}
    for split in ("train", "val"):
        body = json.loads((out / f"ego_trajectories_{split}.json").read_text())
        tokens[split] = [e["scene_token"] for lst in body["scenes"].values() for e in lst]
        assert body["num_scenes"] == len(tokens[split])
    assert len(tokens["val"]) == 3 and len(tokens["train"]) == 9
    assert not set(tokens["val"]) & set(tokens["train"])
    assert sorted(tokens["val"] + tokens["train"]) == sorted(e["scene_token"] for lst in scenes.values() for e in lst)
    again = tune.split_train_json(ego, tmp_path / "b", holdout=3)  # a fresh folder: the same permutation
    assert (again / "ego_trajectories_val.json").read_text() == (out / "ego_trajectories_val.json").read_text()
    with pytest.raises(ValueError, match="--holdout 12"):
        tune.split_train_json(ego, tmp_path / "c", holdout=12)


def test_ego_inputs_only_withholds_agents_and_map_but_keeps_the_future_boxes():
    batch = jax.tree.map(lambda *x: np.stack(x), make_sample(), make_sample())
    cut = mini.ego_inputs_only(batch)
    assert cut.agents.valid.shape == (2, 0) and cut.agents.boxes.center.shape == (2, 0, 2)
    assert cut.map.points.shape == (2, 0, 5, 2) and cut.map.kind.shape == (2, 0)
    np.testing.assert_array_equal(cut.future_boxes.center, batch.future_boxes.center)  # collisions still scored
    np.testing.assert_array_equal(cut.ego_history.xy, batch.ego_history.xy)
