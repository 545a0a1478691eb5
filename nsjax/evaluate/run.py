"""`evaluate(config, workdir)`: plan every sample of a split and score it.

Writes under `WORKDIR/eval/` (or `out_dir`):
  metrics.json      the "stp3" protocol with both TPC modes (`tpc_*` MomAD's,
                    `tpc_scene_*` scene-reset), the "uniad" L2 and collision
                    values (`uniad_*`), the per-step curves behind them
                    (`per_step`), kinematic feasibility, the planner's
                    throughput over the split (the online loop with the
                    reasoning engine is a benchmark: benchmarks/bench_inference.py),
                    provenance (checkpoint step, data manifest, each
                    protocol's record), the rule report; with `disable_axiom`,
                    a `counterfactual` entry; `decisions`, how the decisions agree
                    with the driver's GT future (`nsjax.reasoning.score`).
  predictions.npz   per frame: token, scene token, chosen plan (N, T, 2) m,
                    chosen mode, GT (N, T, 2) m and its mask, per-step L2
                    (N, T) m, the stp3 collisions (N, T) bool (the plan's box
                    hits an agent the GT's does not), and the decision it was conditioned on
                    (action / speed / tier codes of `nsjax.vocab`, found).
  rule_report.json  how often each axiom fired, won, was overridden (from the
                    decisions' traces.jsonl, when present).
and prints the table in the layout of the paper's Table 1.
"""

from __future__ import annotations

import json
import os
import pathlib

import jax
import numpy as np

from nsjax import io
from nsjax.data import store as store_lib
from nsjax.data import decisions as decisions_lib, perception as perception_lib
from nsjax.data.decisions import read_traces
from nsjax.evaluate import counterfactual as cf, explain, predict
from nsjax.evaluate.scoring import EvaluationError, decisions_from_codes, load_decisions, plan_all, score, take
from nsjax.reasoning import score as decision_score
from nsjax.workdir import checkpoint, inputs as inputs_lib
from nsjax.workdir.config import check_config

HORIZONS = (1, 2, 3)  # s, the columns of Table 1 (a 3 s plan); longer plans add their whole seconds (`horizons`)


def horizons(result: dict) -> tuple[int, ...]:
    """The whole seconds h = 1, 2, ... with an `l2_{h}s` value in `result`: (1, 2, 3) for a 3 s plan, 1-6 for a 6 s
    one; `HORIZONS` where there is none."""
    found = []
    while f"l2_{len(found) + 1}s" in result:
        found.append(len(found) + 1)
    return tuple(found) or HORIZONS


def table1(result: dict, *, tpc_key: str = "tpc", scene_tpc: bool = True) -> str:
    """The paper's Table 1 layout: L2 (m) / Col. (%) / TPC (m) at 1, 2, 3 s (every whole second of the plan:
    `horizons`) and Avg.

    The TPC row is MomAD's mode (what the paper reports); with `scene_tpc`
    and a `tpc_scene_*` entry a second row gives the scene-reset,
    ego-motion-compensated mode.
    """
    seconds = horizons(result)
    head = f"{'':12}" + "".join(f"{f'{h}s':>8}" for h in seconds) + f"{'Avg.':>8}"
    rows = [head]
    lines = [("L2 (m)", "l2"), ("Col. (%)", "col"), ("TPC (m)", tpc_key)]
    if scene_tpc and "tpc_scene_avg" in result:
        lines.append(("TPC-sc (m)", "tpc_scene"))
    for label, key in lines:
        vals = [result.get(f"{key}_{h}s", float("nan")) for h in seconds] + [result.get(f"{key}_avg", float("nan"))]
        rows.append(f"{label:12}" + "".join(f"{v:8.3f}" for v in vals))
    return "\n".join(rows)


# --- evaluation ------------------------------------------------------------------------------


def _check_writable(out: pathlib.Path) -> None:
    """EvaluationError naming `out` unless files can be created in it."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise EvaluationError(f"output directory {out} is not writable ({e.strerror})") from None


def _check_decided_on(store, decisions_dir) -> None:
    """EvaluationError when the decisions were precomputed on another store, or on other perceived agents than
    the ones planned from."""
    try:
        decisions_lib.check_decided_on(decisions_dir, store)
    except decisions_lib.DecisionStoreError as e:
        raise EvaluationError(str(e)) from None
    path = pathlib.Path(decisions_dir) / decisions_lib.MANIFEST_FILE
    decided = json.loads(path.read_text()).get("perception") if path.is_file() else None
    planned = store.manifest.get("perception") if isinstance(store, perception_lib.PerceivedStore) else None

    def key(p):
        return None if p is None else (p["sha256"], float(p["score_threshold"]))

    def name(p):
        return "the store's own agents" if p is None else f"{p['file']} (score >= {p['score_threshold']:g})"

    if key(decided) != key(planned):
        raise EvaluationError(f"{decisions_dir}: decided on {name(decided)} but planning from {name(planned)}; "
                              "precompute the decisions with the same --perception and --score-threshold")


def evaluate_store(config, workdir, *, store_dir, decisions_dir, out_dir=None, split: str = "val",
                   disable_axiom: str | None = None, model=None, step: int | None = None,
                   verbose: bool = True, perception=None,
                   score_threshold: float = 0.0, abstract_model=None) -> dict:
    """Plans and scores every sample of the store at `store_dir` with the decisions in `decisions_dir`.

    `perception`: a nuScenes detection / tracking results file whose boxes are
    the planner's agents (`nsjax.data.perception.PerceivedStore`; the future
    GT boxes stay the collision reference); the decisions must have been
    precomputed on the same file.

    `model`/`step` default to the latest checkpoint of `workdir`, restored into `abstract_model` where given
    (`checkpoint.load_planner`). Writes the
    files of the module docstring under `out_dir` (default WORKDIR/eval) and
    returns the metrics.json dict.
    """
    workdir = pathlib.Path(workdir)
    if disable_axiom:
        cf.check_axiom(config.reasoning, disable_axiom)  # before any planning: a typo fails at once
    _check_writable(pathlib.Path(out_dir) if out_dir is not None else workdir / "eval")  # now, not after planning
    if model is None:
        model, step = checkpoint.load_planner(config, workdir, abstract_model=abstract_model)
    store = perception_lib.perceived(store_lib.open_store(store_dir), perception, score_threshold)
    _check_decided_on(store, decisions_dir)
    if len(store) == 0:
        raise EvaluationError(f"{store_dir}: the store has no samples")
    samples = store.samples(np.arange(len(store)))
    decisions = load_decisions(store.tokens, decisions_dir)
    bs = int(config.eval.batch_size)
    forward = predict.make_forward(model)
    plans, plan_seconds = plan_all(model, samples, decisions, batch_size=bs, forward=forward)
    result = score(config, samples, plans["chosen"])
    prov = result.pop("_provenance")
    collided = result.pop("_per_frame")["collided"]
    result["throughput"] = {"planner_frames_per_s": len(store) / plan_seconds, "frames": len(store), "batch_size": bs,
                            "devices": [str(d) for d in jax.devices()]}
    result["provenance"] = {
        "checkpoint_step": step, "workdir": str(workdir), "split": split, "store": str(store_dir),
        "decisions": str(decisions_dir), "data_manifest": store.manifest, **prov,
        "model": {"use_kbm": bool(config.model.use_kbm), "use_asp": bool(config.model.use_asp)},
    }
    out = pathlib.Path(out_dir) if out_dir is not None else workdir / "eval"
    out.mkdir(parents=True, exist_ok=True)
    traces = read_traces(decisions_dir)
    if traces is not None:
        report = explain.rule_report(traces[str(t)] for t in store.tokens if str(t) in traces)
        io.write_text(out / "rule_report.json", json.dumps(report, indent=1) + "\n")
        result["rule_report"] = {**report, "written": str(out / "rule_report.json")}
    result["decisions"] = decision_score.score_arrays(
        decision_score.sample_arrays(samples, store.tokens, store.scene_tokens),
        (decisions.action, decisions.speed, decisions.tier), config.reasoning, traces=traces)
    if disable_axiom:
        result["counterfactual"] = cf.evaluate_disabled(config, model, store, samples, decisions, plans, traces,
                                                        axiom=disable_axiom, out_dir=out, batch_size=bs, base=result,
                                                        forward=forward)
    gt_valid = np.asarray(samples.future.valid)
    l2 = np.where(gt_valid, np.linalg.norm(plans["chosen"] - np.asarray(samples.future.xy), axis=-1), np.nan)
    io.write_text(out / "metrics.json", json.dumps(result, indent=2, default=str) + "\n")
    io.savez(out / "predictions.npz", token=np.asarray(store.tokens, str), scene_token=np.asarray(store.scene_tokens, str),
                  chosen=plans["chosen"], chosen_mode=plans["chosen_mode"], velocity_bias=plans["velocity_bias"],
                  gt=np.asarray(samples.future.xy), gt_valid=gt_valid, l2=l2, collided=collided,
                  command=np.asarray(samples.command),
                  action=decisions.action, speed=decisions.speed, tier=decisions.tier, decision_found=decisions.valid)
    if verbose:
        print(f"nsjax eval: {len(store)} {split} frames, checkpoint step {step} (stp3 protocol; TPC mode momad, "
              "TPC-sc mode scene)")
        print(table1(result))
        print(f"nsjax eval: planner {result['throughput']['planner_frames_per_s']:.0f} frames/s")
        print(f"nsjax eval: wrote {out / 'metrics.json'}, {out / 'predictions.npz'}"
              + (f", {out / 'rule_report.json'}" if traces is not None else ""))
    return result


def evaluate(config, workdir, *, split: str | None = None, disable_axiom: str | None = None, model=None,
             step: int | None = None, prepared: inputs_lib.Inputs | None = None, abstract_model=None) -> dict:
    """Evaluates the latest checkpoint of `workdir` (or `model` at `step`) on the prepared `split` ("val" | "train").

    `prepared`: the inputs the training run of this process prepared (default: `inputs.prepare`, which finds
    each store complete or makes it); `abstract_model`: the planner's shapes, where the caller has them
    (`evaluate_store`)."""
    split = split or config.eval.split
    if split not in ("val", "train"):
        raise EvaluationError(f"eval.split must be 'val' or 'train', got {split!r}")
    check_config(config)
    checkpoint.require_trained(workdir)  # before preparing (maybe generating) any data
    prepared = prepared if prepared is not None else inputs_lib.prepare(config, workdir)
    store_dir, decisions_dir = {
        "val": (prepared.val_store, prepared.val_decisions),
        "train": (prepared.train_store, prepared.train_decisions),
    }[split]
    return evaluate_store(config, workdir, store_dir=store_dir, decisions_dir=decisions_dir, split=split,
                          disable_axiom=disable_axiom or config.eval.disable_axiom or None, model=model, step=step,
                          abstract_model=abstract_model)


__all__ = ["EvaluationError", "decisions_from_codes", "evaluate", "evaluate_store", "horizons", "load_decisions",
           "plan_all", "read_traces", "score", "table1", "take"]
