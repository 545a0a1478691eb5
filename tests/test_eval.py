"""`nsjax eval` end to end on a tiny trained run: metrics.json against an independent recomputation,
predictions with decisions, the printed Table 1, rule reports, throughput, and the counterfactual
evaluation with an axiom disabled.

One tiny run (2 train scenes, 1 val scene, d_model 16, 2 steps) is trained once per test process by
`trained_run` and shared with tests/test_explain.py.
"""

from __future__ import annotations

import functools
import json
import pathlib

import numpy as np
import pytest

from nsjax import cli, metrics, vocab
from nsjax import config as config_lib
from tests.conftest import REPO_ROOT

SMOKE = REPO_ROOT / "experiments" / "smoke.py"
TINY = (
    "inputs.train_scenes=2",
    "inputs.val_scenes=1",
    "data.synthetic_seconds=10.0",
    "model.d_model=16",
    "model.num_heads=2",
    "train.num_steps=2",
    "train.warmup_steps=1",
    "train.log_every=1",
    "train.checkpoint_every=2",
    "eval.batch_size=16",
)


def tiny_args(workdir) -> list[str]:
    """`--config` / `--workdir` / overrides of the tiny run (for the CLI)."""
    return ["--config", str(SMOKE), "--workdir", str(workdir), f"inputs.data_dir={str(workdir / 'data')!r}", *TINY]


def tiny_config(workdir):
    return config_lib.load_config(SMOKE, [f"inputs.data_dir={str(workdir / 'data')!r}", *TINY])


@functools.cache
def _train(workdir: pathlib.Path) -> pathlib.Path:
    from nsjax.train import loop

    loop.train(tiny_config(workdir), workdir, progress=False)
    return workdir


def trained_run(tmp_path_factory) -> pathlib.Path:
    """The workdir of the tiny run, trained on first use in this process (then reused)."""
    return _train(tmp_path_factory.getbasetemp() / "tiny-eval-run")


def load_traces(path) -> dict:
    return {row["token"]: row["trace"] for row in map(json.loads, open(path))}


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """The tiny run evaluated by the CLI: `nsjax eval ... --disable-axiom A`, A the axiom that won most often."""
    import contextlib
    import io

    from nsjax.workdir import inputs

    workdir = trained_run(tmp_path_factory)
    config = tiny_config(workdir)
    prepared = inputs.prepare(config, workdir)
    traces = load_traces(prepared.val_decisions / "traces.jsonl")
    wins: dict = {}
    for t in traces.values():
        src = t["winner"]["source"]
        if src.startswith("axiom:") and src != "axiom:default":
            wins[src[6:]] = wins.get(src[6:], 0) + 1
    assert wins, "the tiny val scene has no frame won by an axiom; the counterfactual test would be empty"
    axiom = max(wins, key=wins.get)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(["eval", *tiny_args(workdir), "--disable-axiom", axiom])
    assert rc == 0, buf.getvalue()
    out = workdir / "eval"
    return {
        "workdir": workdir,
        "config": config,
        "prepared": prepared,
        "traces": traces,
        "axiom": axiom,
        "stdout": buf.getvalue(),
        "metrics": json.loads((out / "metrics.json").read_text()),
        "pred": dict(np.load(out / "predictions.npz")),
        "out": out,
    }


def _samples(prepared):
    from nsjax.data import store as store_lib

    store = store_lib.open_store(prepared.val_store)
    return store, store.samples(np.arange(len(store)))


def test_metrics_match_an_independent_recomputation(evaluated):
    m, pred = evaluated["metrics"], evaluated["pred"]
    store, samples = _samples(evaluated["prepared"])
    n = len(store)
    assert pred["chosen"].shape == (n, 6, 2) and list(pred["token"]) == [str(t) for t in store.tokens]
    np.testing.assert_allclose(pred["gt"], np.asarray(samples.future.xy))
    # L2 by hand (stp3): frames with a fully valid future; "@H s" = mean of the first 2H per-step means.
    full = pred["gt_valid"].all(axis=1)
    e = np.linalg.norm(pred["chosen"] - pred["gt"], axis=-1)[full].mean(axis=0)
    for h in (1, 2, 3):
        assert m[f"l2_{h}s"] == pytest.approx(e[: 2 * h].mean(), rel=1e-5)
    assert m["l2_avg"] == pytest.approx(np.mean([e[:2].mean(), e[:4].mean(), e[:6].mean()]), rel=1e-5)
    np.testing.assert_allclose(m["per_step"]["l2"], e, rtol=1e-5)
    per_frame = np.linalg.norm(pred["chosen"] - pred["gt"], axis=-1)
    np.testing.assert_allclose(pred["l2"][pred["gt_valid"]], per_frame[pred["gt_valid"]], rtol=1e-6)
    assert np.isnan(pred["l2"][~pred["gt_valid"]]).all()
    # Every collision / TPC value equals evaluate_planning's on the written plans, for both TPC modes.
    boxes = samples.future_boxes
    common = dict(
        pred=pred["chosen"],
        gt=pred["gt"],
        gt_valid=pred["gt_valid"],
        agent_boxes=np.asarray(boxes.as_array()),
        agent_valid=np.asarray(boxes.valid),
        scene_index=np.asarray(samples.scene_index),
        ego_pose=np.asarray(samples.ego_pose),
    )
    ref = metrics.evaluate_planning(**common, protocol="stp3", tpc_mode="momad")
    ref_scene = metrics.evaluate_planning(**common, protocol="stp3", tpc_mode="scene")
    ref_uniad = metrics.evaluate_planning(**common, protocol="uniad")
    for h in ("1s", "2s", "3s", "avg"):
        assert m[f"col_{h}"] == pytest.approx(ref[f"col_{h}"]) and m[f"tpc_{h}"] == pytest.approx(ref[f"tpc_{h}"])
        assert m[f"tpc_scene_{h}"] == pytest.approx(ref_scene[f"tpc_{h}"])
        assert m[f"uniad_l2_{h}"] == pytest.approx(ref_uniad[f"l2_{h}"])
        assert m[f"uniad_col_{h}"] == pytest.approx(ref_uniad[f"col_{h}"])
    # TPC (momad) at 1 s by hand: the previous plan starts at zeros and is never reset.
    prev = np.concatenate([np.zeros((1, 6, 2)), pred["chosen"][:-1]])
    tpc = np.linalg.norm(pred["chosen"] - prev, axis=-1)[full].mean(axis=0)
    assert m["tpc_1s"] == pytest.approx(tpc[:2].mean(), rel=1e-5)
    feas = metrics.kinematic_feasibility(pred["chosen"], 0.5, **evaluated["config"].metrics.feasibility.to_dict())
    assert m["feasibility"] == json.loads(json.dumps(feas, default=str))


def test_provenance_and_throughput(evaluated):
    m, config = evaluated["metrics"], evaluated["config"]
    store, _ = _samples(evaluated["prepared"])
    p = m["provenance"]
    assert p["checkpoint_step"] == 2 and p["split"] == "val"
    assert p["data_manifest"]["fingerprint"] == store.manifest["fingerprint"]
    assert p["data_manifest"]["count"] == len(store)
    assert p["stp3"]["protocol"] == "stp3" and p["stp3"]["tpc_mode"] == "momad"
    assert p["stp3_scene_tpc"]["tpc_mode"] == "scene" and p["uniad"]["protocol"] == "uniad"
    assert p["stp3"]["samples_evaluated"] + p["stp3"]["samples_skipped"] == len(store)
    assert p["stp3"]["samples_evaluated"] == int(evaluated["pred"]["gt_valid"].all(axis=1).sum())
    assert p["model"] == {"use_kbm": True, "use_asp": True}
    t = m["throughput"]
    assert t["frames"] == len(store) and t["batch_size"] == config.eval.batch_size and t["planner_frames_per_s"] > 0
    # the online loop with the reasoning engine is timed by benchmarks/bench_inference.py, not by each evaluation
    assert set(t) == {"planner_frames_per_s", "frames", "batch_size", "devices"}


def test_predictions_carry_the_decisions_and_the_command_mode(evaluated):
    from nsjax.data.decisions import load_decisions

    pred, traces = evaluated["pred"], evaluated["traces"]
    action, speed, tier, found = load_decisions(evaluated["prepared"].val_decisions).lookup(pred["token"])
    assert found.all() and pred["decision_found"].all()
    np.testing.assert_array_equal(pred["action"], action)
    np.testing.assert_array_equal(pred["speed"], speed)
    np.testing.assert_array_equal(pred["tier"], tier)
    for i, tok in enumerate(pred["token"]):  # the decision is the trace's winner, its speed lowered by any caps
        w = traces[str(tok)]["winner"]
        assert vocab.ACTIONS[pred["action"][i]] == w["action"]
        if not traces[str(tok)]["lowered_by"]:
            assert vocab.SPEEDS[pred["speed"][i]] == w["speed"]
    # The chosen mode belongs to the frame's command (mode m serves command m // 6).
    np.testing.assert_array_equal(pred["chosen_mode"] // 6, pred["command"])
    assert np.isfinite(pred["velocity_bias"]).all() and np.abs(pred["velocity_bias"]).max() > 0


def test_printed_table1(evaluated):
    m, out = evaluated["metrics"], evaluated["stdout"]
    lines = out.splitlines()
    head = next(i for i, x in enumerate(lines) if x.split() == ["1s", "2s", "3s", "Avg."])
    rows = {" ".join(x.split()[:-4]): [float(v) for v in x.split()[-4:]] for x in lines[head + 1 : head + 5]}
    assert list(rows) == ["L2 (m)", "Col. (%)", "TPC (m)", "TPC-sc (m)"]
    for label, key in (("L2 (m)", "l2"), ("Col. (%)", "col"), ("TPC (m)", "tpc"), ("TPC-sc (m)", "tpc_scene")):
        np.testing.assert_allclose(
            rows[label], [m[f"{key}_1s"], m[f"{key}_2s"], m[f"{key}_3s"], m[f"{key}_avg"]], atol=5e-4
        )
    assert "nsjax eval: planner" in out and "frames/s" in out and "with the reasoning engine" not in out
    assert f"wrote {evaluated['out'] / 'metrics.json'}" in out


def test_rule_report_counts_the_traces(evaluated):
    traces = evaluated["traces"]
    report = json.loads((evaluated["out"] / "rule_report.json").read_text())
    assert {k: v for k, v in evaluated["metrics"]["rule_report"].items() if k != "written"} == report
    assert report["frames"] == len(traces) == len(evaluated["pred"]["token"])
    for name, row in report["axioms"].items():
        assert row["fired"] == sum(name in t["fired_axioms"] for t in traces.values())
        assert row["won"] == sum(t["winner"]["source"] == f"axiom:{name}" for t in traces.values())
        assert row["overridden"] == sum(
            any(o["suggestion"]["source"] == f"axiom:{name}" for o in t["overridden"]) for t in traces.values()
        )
    assert sum(report["winners"].values()) == len(traces) == sum(report["winner_tiers"].values())
    assert report["axioms"]["default"]["fired"] == len(traces)  # the default axiom always fires


def test_decisions_section_scores_the_decisions_against_the_driver(evaluated):
    from nsjax.reasoning import score as S

    d = evaluated["metrics"]["decisions"]
    store, samples = _samples(evaluated["prepared"])
    pred = evaluated["pred"]
    # the same report as nsjax reason score's on these frames and the decisions the plans were conditioned on
    arrays = S.sample_arrays(samples, store.tokens, store.scene_tokens)
    ref = S.score_arrays(
        arrays, (pred["action"], pred["speed"], pred["tier"]), evaluated["config"].reasoning, traces=evaluated["traces"]
    )
    assert json.loads(json.dumps(ref)) == d
    assert d["labelled_frames"] == int(pred["gt_valid"].all(axis=1).sum())  # every frame with a full 3 s future
    assert sum(g["frames"] for g in d["per_winner"].values()) == d["labelled_frames"]


def test_counterfactual_without_an_axiom(evaluated):
    axiom, traces, pred = evaluated["axiom"], evaluated["traces"], evaluated["pred"]
    cf = evaluated["metrics"]["counterfactual"]
    d = evaluated["out"] / f"counterfactual-{axiom}"
    after = dict(np.load(d / "predictions.npz"))
    cf_traces = load_traces(d / "decisions" / "traces.jsonl")
    assert cf["axiom"] == axiom and cf["frames"] == len(pred["token"])
    # The axiom is gone everywhere: it never fires, suggests or wins.
    for t in cf_traces.values():
        assert axiom not in t["fired_axioms"] and all(s["source"] != f"axiom:{axiom}" for s in t["suggestions"])
    assert axiom not in cf["rule_report_without_axiom"]["axioms"]
    fired = np.array([axiom in traces[str(t)]["fired_axioms"] for t in pred["token"]])
    won = np.array([traces[str(t)]["winner"]["source"] == f"axiom:{axiom}" for t in pred["token"]])
    assert cf["fired_frames"] == fired.sum() and cf["won_frames"] == won.sum() >= 1
    # "Mattered": the decision changed, which can only happen where the axiom had fired.
    changed = (after["action"] != pred["action"]) | (after["speed"] != pred["speed"])
    np.testing.assert_array_equal(after["changed"], changed)
    assert cf["mattered_frames"] == changed.sum() and not (changed & ~fired).any()
    # Frames whose decision stayed keep their plan exactly (same inputs, same compiled forward); the
    # decision-conditioned planner moves the others.
    moved = np.abs(after["chosen"] - pred["chosen"]).max(axis=(1, 2))
    assert (moved[~changed] <= 1e-6).all() and (moved[changed] > 1e-6).all()
    assert cf["plan_changed_frames"] == changed.sum()
    # The change on the mattered frames, recomputed from the two prediction files.
    full = pred["gt_valid"].all(axis=1) & changed
    sub = cf["on_mattered_frames"]
    if full.any():

        def l2_3s(xy):
            return np.linalg.norm(xy[full] - pred["gt"][full], axis=-1).mean()

        assert sub["with_axiom"]["l2_3s"] == pytest.approx(l2_3s(pred["chosen"]), rel=1e-5)
        assert sub["without_axiom"]["l2_3s"] == pytest.approx(l2_3s(after["chosen"]), rel=1e-5)
        for k, v in sub["change"].items():
            assert v == pytest.approx(sub["without_axiom"][k] - sub["with_axiom"][k])
    else:
        assert sub["change"] is None
    base = evaluated["metrics"]
    for k, v in cf["split"]["change"].items():
        assert v == pytest.approx(cf["split"]["without_axiom"][k] - base[k], abs=1e-9)
    assert f"without axiom {axiom!r}" in evaluated["stdout"]


def test_unknown_or_protected_axiom_fails_before_planning(evaluated, capsys):
    workdir = evaluated["workdir"]
    assert cli.main(["eval", *tiny_args(workdir), "--disable-axiom", "no_such_axiom"]) == 2
    err = capsys.readouterr().err
    assert "unknown axiom 'no_such_axiom'" in err and "default" not in err.split("defines:")[0]
    assert cli.main(["eval", *tiny_args(workdir), "--disable-axiom", "default"]) == 2
    assert "axiom 'default' cannot be disabled" in capsys.readouterr().err
    assert cli.main(["eval", *tiny_args(workdir), "--out", str(workdir / "x")]) == 2
    assert "--out needs --store" in capsys.readouterr().err
