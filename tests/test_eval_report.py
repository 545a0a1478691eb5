"""`nsjax.evaluate.run.report_from_plans` and the writer, on three hand-built frames with hand-made plans.

The report is computed with no planner and no file: every plan is the GT
future moved sideways by a known distance, so each L2 value follows by hand.
The writer then lays the report out as `nsjax eval` does.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from nsjax import config as config_lib, types, vocab
from nsjax.evaluate import run as run_lib
from tests.conftest import REPO_ROOT
from test_viz_frames import T, make_sample

OFFSETS = np.array([1.0, 2.0, 3.0])  # m, each frame's plan = its GT moved left by this much
TOKENS, SCENES = ["a", "b", "c"], ["s", "s", "s"]
PLAN_SECONDS = 0.5  # s, as if planning the three frames had taken this long


def three_frames() -> types.Sample:
    """Three consecutive frames of one scene, each with a fully valid future (the stp3 protocol scores only those)."""
    one = make_sample()
    frames = jax.tree.map(lambda x: np.stack([np.asarray(x)] * 3), one)
    future = frames.future.replace(valid=np.ones((3, T), bool))
    return frames.replace(
        future=future,
        index=np.arange(3, dtype=np.int32),
        frame_index=np.arange(3, dtype=np.int32),
        timestamp=one.timestamp + 0.5 * np.arange(3),
    )


def hand_plans(samples) -> dict:
    gt = np.asarray(samples.future.xy)
    chosen = gt + np.stack([np.zeros(3), OFFSETS], -1)[:, None, :]
    return {"chosen": chosen, "chosen_mode": np.array([12, 13, 14]), "velocity_bias": np.array([0.0, -0.5, 0.5])}


def hand_decisions() -> types.Decision:
    return types.Decision(
        action=np.array([0, 1, 2], np.int32),
        speed=np.array([1, 1, 0], np.int32),
        tier=np.array([0, 0, 1], np.int32),
        valid=np.ones(3, bool),
    )


def trace(winner: str) -> dict:
    return {
        "fired_axioms": ["default", winner],
        "suggestions": [{"source": f"axiom:{winner}"}],
        "winner": {"source": f"axiom:{winner}", "tier": vocab.RULE_TYPES[0]},
        "overridden": [],
    }


@pytest.fixture(scope="module")
def report():
    config = config_lib.load_config(REPO_ROOT / "experiments" / "smoke.py", [])
    samples = three_frames()
    traces = {"a": trace("default"), "b": trace("keep_lane"), "c": trace("keep_lane")}
    source = {
        "checkpoint_step": 7,
        "workdir": "w",
        "split": "val",
        "store": "st",
        "decisions": "d",
        "data_manifest": {"count": 3},
    }
    return run_lib.report_from_plans(
        config,
        samples,
        hand_decisions(),
        hand_plans(samples),
        tokens=TOKENS,
        scene_tokens=SCENES,
        traces=traces,
        source=source,
        throughput=run_lib.planner_throughput(3, PLAN_SECONDS, 16, ["cpu:0"]),
    )


def test_report_holds_hand_derived_values_and_writes_nothing(report, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # anything written to a relative path would land here
    m, pred = report.metrics, report.predictions
    # Every step of frame i is OFFSETS[i] from its GT: the stp3 L2 is their mean at every step and horizon.
    np.testing.assert_allclose(pred["l2"], np.repeat(OFFSETS[:, None], T, axis=1), rtol=1e-6)
    np.testing.assert_allclose(m["per_step"]["l2"], np.full(T, OFFSETS.mean()), rtol=1e-6)
    for h in ("1s", "2s", "3s", "avg"):
        assert m[f"l2_{h}"] == pytest.approx(2.0, rel=1e-6)
    assert m["provenance"]["stp3"]["samples_evaluated"] == 3
    assert m["throughput"] == {"planner_frames_per_s": 6.0, "frames": 3, "batch_size": 16, "devices": ["cpu:0"]}
    p = m["provenance"]
    assert [k for k in p][:6] == ["checkpoint_step", "workdir", "split", "store", "decisions", "data_manifest"]
    assert p["checkpoint_step"] == 7 and p["model"] == {"use_kbm": True, "use_asp": True}
    # predictions.npz's arrays: the decisions and plans as given, in frame order
    assert list(pred["token"]) == TOKENS and list(pred["scene_token"]) == SCENES
    np.testing.assert_array_equal(pred["action"], [0, 1, 2])
    np.testing.assert_array_equal(pred["chosen_mode"], [12, 13, 14])
    assert pred["decision_found"].all() and pred["collided"].shape == (3, T)
    # the rule report counts the three traces
    rules = report.rule_report
    assert rules["frames"] == 3 and rules["axioms"]["default"]["fired"] == 3
    assert rules["axioms"]["keep_lane"]["won"] == 2
    assert rules["winners"] == {"axiom:keep_lane": 2, "axiom:default": 1} and m["rule_report"] == rules
    assert m["decisions"]["frames"] == 3 and report.counterfactual is None
    assert list(tmp_path.iterdir()) == []


def test_writer_lays_out_the_report(report, tmp_path):
    out = tmp_path / "eval"
    doc = run_lib.write_report(report, out)
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "predictions.npz", "rule_report.json"]
    assert json.loads((out / "metrics.json").read_text()) == json.loads(json.dumps(doc, default=str))
    assert doc["rule_report"] == {**report.rule_report, "written": str(out / "rule_report.json")}
    assert "written" not in report.metrics["rule_report"]  # the report itself names no file
    assert json.loads((out / "rule_report.json").read_text()) == report.rule_report
    with np.load(out / "predictions.npz") as z:
        assert sorted(z.files) == sorted(report.predictions)
        np.testing.assert_array_equal(z["l2"], report.predictions["l2"])
    lines = run_lib.summary_lines(report, out)
    assert lines[0] == "nsjax eval: 3 val frames, checkpoint step 7 (stp3 protocol; TPC mode momad, TPC-sc mode scene)"
    assert lines[2] == "nsjax eval: planner 6 frames/s"
    files = ", ".join(str(out / f) for f in ("metrics.json", "predictions.npz", "rule_report.json"))
    assert lines[3] == f"nsjax eval: wrote {files}"


def test_without_traces_there_is_no_rule_report(tmp_path):
    config = config_lib.load_config(REPO_ROOT / "experiments" / "smoke.py", [])
    samples = three_frames()
    r = run_lib.report_from_plans(
        config,
        samples,
        hand_decisions(),
        hand_plans(samples),
        tokens=TOKENS,
        scene_tokens=SCENES,
        traces=None,
        source={},
        throughput=run_lib.planner_throughput(3, PLAN_SECONDS, 16, []),
    )
    assert r.rule_report is None and "rule_report" not in r.metrics
    run_lib.write_report(r, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json", "predictions.npz"]
