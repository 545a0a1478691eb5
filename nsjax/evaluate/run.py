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

Computing is apart from writing: `evaluate_planner` returns an `EvalReport`
without touching a file, `write_report` writes it, `evaluate_store` does both.
"""

from __future__ import annotations

import dataclasses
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
        raise EvaluationError(
            f"{decisions_dir}: decided on {name(decided)} but planning from {name(planned)}; "
            "precompute the decisions with the same --perception and --score-threshold"
        )


@dataclasses.dataclass(frozen=True)
class EvalReport:
    """What one evaluation found, before any file is written (`write_report` writes it).

    N is the number of frames, in store order; T the plan's future steps.

    Attributes:
      metrics: the metrics.json document of the module docstring, less the paths of the files written beside
        it (`metrics_document` adds them): the protocols' L2 (m), Col. (%) and TPC (m) values at each
        horizon, `per_step` curves, `feasibility`, `throughput` (the planner's frames/s over the split),
        `provenance`, `rule_report` (the counts of `rule_report`), `decisions` and, with an axiom disabled,
        `counterfactual` (its summary).
      predictions: the arrays of predictions.npz: token, scene_token (N,) str; chosen (N, T, 2) m and
        chosen_mode (N,); velocity_bias (N,) m/s; gt (N, T, 2) m and gt_valid (N, T) bool; l2 (N, T) m, NaN
        where the GT step is invalid; collided (N, T) bool (stp3: the plan's box hits an agent the GT's does
        not); command (N,); action, speed, tier (N,) codes of `nsjax.vocab` and decision_found (N,) bool.
      rule_report: rule_report.json's document (`explain.rule_report` of the decisions' traces); None
        where the decisions carry no traces.
      counterfactual: the split re-decided and re-planned without one axiom; None without one.
    """

    metrics: dict
    predictions: dict
    rule_report: dict | None = None
    counterfactual: cf.Counterfactual | None = None


def planner_throughput(frames: int, seconds: float, batch_size: int, devices) -> dict:
    """metrics.json's `throughput`: frames/s of planning the whole split (compilation excluded)."""
    return {
        "planner_frames_per_s": frames / seconds,
        "frames": frames,
        "batch_size": batch_size,
        "devices": [str(d) for d in devices],
    }


def frame_l2(chosen, gt_xy, gt_valid) -> np.ndarray:
    """(N, T) m distance of each planned step from the GT; NaN where the GT step is invalid."""
    return np.where(gt_valid, np.linalg.norm(np.asarray(chosen) - np.asarray(gt_xy), axis=-1), np.nan)


def report_from_plans(
    config, samples, decisions, plans, *, tokens, scene_tokens, traces, throughput: dict, source: dict
) -> EvalReport:
    """Scores `plans` of `samples` (N,) planned with `decisions` and assembles the report; reads and writes no file.

    `plans`: `plan_all`'s dict; `traces`: {token: trace} of the decisions, or None; `source`: the
    provenance entries naming what was evaluated (checkpoint step, workdir, split, store, decisions, data
    manifest), which lead metrics.json's `provenance`.
    """
    metrics = score(config, samples, plans["chosen"])
    protocols = metrics.pop("_provenance")
    collided = metrics.pop("_per_frame")["collided"]
    metrics["throughput"] = throughput
    metrics["provenance"] = {
        **source,
        **protocols,
        "model": {"use_kbm": bool(config.model.use_kbm), "use_asp": bool(config.model.use_asp)},
    }
    rules = None
    if traces is not None:
        rules = explain.rule_report(traces[str(t)] for t in tokens if str(t) in traces)
        metrics["rule_report"] = rules
    metrics["decisions"] = decision_score.score_arrays(
        decision_score.sample_arrays(samples, tokens, scene_tokens),
        (decisions.action, decisions.speed, decisions.tier),
        config.reasoning,
        traces=traces,
    )
    gt, gt_valid = np.asarray(samples.future.xy), np.asarray(samples.future.valid)
    predictions = dict(
        token=np.asarray(tokens, str),
        scene_token=np.asarray(scene_tokens, str),
        chosen=plans["chosen"],
        chosen_mode=plans["chosen_mode"],
        velocity_bias=plans["velocity_bias"],
        gt=gt,
        gt_valid=gt_valid,
        l2=frame_l2(plans["chosen"], gt, gt_valid),
        collided=collided,
        command=np.asarray(samples.command),
        action=decisions.action,
        speed=decisions.speed,
        tier=decisions.tier,
        decision_found=decisions.valid,
    )
    return EvalReport(metrics=metrics, predictions=predictions, rule_report=rules)


def evaluate_planner(
    config, model, store, decisions, traces, *, source: dict, disable_axiom: str | None = None
) -> EvalReport:
    """Plans every sample of the opened `store` with `decisions` (N,), scores it and, with `disable_axiom`,
    adds the counterfactual without that axiom; writes no file."""
    samples = store.samples(np.arange(len(store)))
    bs = int(config.eval.batch_size)
    forward = predict.make_forward(model)  # compiled once for the split and its counterfactual
    plans, plan_seconds = plan_all(model, samples, decisions, batch_size=bs, forward=forward)
    throughput = planner_throughput(len(store), plan_seconds, bs, jax.devices())
    report = report_from_plans(
        config,
        samples,
        decisions,
        plans,
        tokens=store.tokens,
        scene_tokens=store.scene_tokens,
        traces=traces,
        throughput=throughput,
        source=source,
    )
    if not disable_axiom:
        return report
    without = cf.evaluate_disabled(
        config,
        model,
        store,
        samples,
        decisions,
        plans,
        traces,
        axiom=disable_axiom,
        batch_size=bs,
        base=report.metrics,
        forward=forward,
    )
    metrics = {**report.metrics, "counterfactual": without.summary}
    return dataclasses.replace(report, metrics=metrics, counterfactual=without)


def output_paths(report: EvalReport, out) -> dict[str, pathlib.Path]:
    """{name: path} of every output of `report` under `out`: metrics, predictions, and where present
    rule_report and counterfactual (a folder)."""
    out = pathlib.Path(out)
    paths = {"metrics": out / "metrics.json", "predictions": out / "predictions.npz"}
    if report.rule_report is not None:
        paths["rule_report"] = out / "rule_report.json"
    if report.counterfactual is not None:
        paths["counterfactual"] = cf.folder(out, report.counterfactual.summary["axiom"])
    return paths


def metrics_document(report: EvalReport, out) -> dict:
    """metrics.json as written under `out`: `report.metrics` with the paths of the files written beside it."""
    paths = output_paths(report, out)
    doc = dict(report.metrics)
    for name in ("rule_report", "counterfactual"):
        if name in paths:
            doc[name] = {**doc[name], "written": str(paths[name])}
    return doc


def write_report(report: EvalReport, out) -> dict:
    """Writes every output of `report` under `out` atomically (nsjax.io); returns the metrics.json written."""
    paths = output_paths(report, out)
    pathlib.Path(out).mkdir(parents=True, exist_ok=True)
    if report.rule_report is not None:
        io.write_text(paths["rule_report"], json.dumps(report.rule_report, indent=1) + "\n")
    if report.counterfactual is not None:
        cf.write_counterfactual(report.counterfactual, out)
    doc = metrics_document(report, out)
    io.write_text(paths["metrics"], json.dumps(doc, indent=2, default=str) + "\n")
    io.savez(paths["predictions"], **report.predictions)
    return doc


def summary_lines(report: EvalReport, out) -> list[str]:
    """What `nsjax eval` prints: the counterfactual, the frames and checkpoint, Table 1, throughput, the files."""
    m, paths = report.metrics, output_paths(report, out)
    p = m["provenance"]
    lines = cf.summary_lines(m["counterfactual"], paths["counterfactual"]) if report.counterfactual is not None else []
    lines.append(
        f"nsjax eval: {m['throughput']['frames']} {p['split']} frames, checkpoint step {p['checkpoint_step']} "
        "(stp3 protocol; TPC mode momad, TPC-sc mode scene)"
    )
    lines.append(table1(m))
    lines.append(f"nsjax eval: planner {m['throughput']['planner_frames_per_s']:.0f} frames/s")
    files = [paths[k] for k in ("metrics", "predictions", "rule_report") if k in paths]
    lines.append("nsjax eval: wrote " + ", ".join(map(str, files)))
    return lines


def evaluate_store(
    config,
    workdir,
    *,
    store_dir,
    decisions_dir,
    out_dir=None,
    split: str = "val",
    disable_axiom: str | None = None,
    model=None,
    step: int | None = None,
    verbose: bool = True,
    perception=None,
    score_threshold: float = 0.0,
    abstract_model=None,
) -> dict:
    """Plans and scores every sample of the store at `store_dir` with the decisions in `decisions_dir`.

    `perception`: a nuScenes detection / tracking results file whose boxes are
    the planner's agents (`nsjax.data.perception.PerceivedStore`; the future
    GT boxes stay the collision reference); the decisions must have been
    precomputed on the same file.

    `model`/`step` default to the latest checkpoint of `workdir`, restored into `abstract_model` where given
    (`checkpoint.load_planner`). Writes the files of the module docstring under `out_dir` (default
    WORKDIR/eval; `write_report`) and returns the metrics.json dict; `evaluate_planner` is the same
    evaluation without files.
    """
    workdir = pathlib.Path(workdir)
    out = pathlib.Path(out_dir) if out_dir is not None else workdir / "eval"
    if disable_axiom:
        cf.check_axiom(config.reasoning, disable_axiom)  # before any planning: a typo fails at once
    _check_writable(out)  # now, not after planning
    if model is None:
        model, step = checkpoint.load_planner(config, workdir, abstract_model=abstract_model)
    store = perception_lib.perceived(store_lib.open_store(store_dir), perception, score_threshold)
    _check_decided_on(store, decisions_dir)
    if len(store) == 0:
        raise EvaluationError(f"{store_dir}: the store has no samples")
    source = {
        "checkpoint_step": step,
        "workdir": str(workdir),
        "split": split,
        "store": str(store_dir),
        "decisions": str(decisions_dir),
        "data_manifest": store.manifest,
    }
    report = evaluate_planner(
        config,
        model,
        store,
        load_decisions(store.tokens, decisions_dir),
        read_traces(decisions_dir),
        source=source,
        disable_axiom=disable_axiom,
    )
    doc = write_report(report, out)
    if verbose:
        print("\n".join(summary_lines(report, out)))
    return doc


def evaluate(
    config,
    workdir,
    *,
    split: str | None = None,
    disable_axiom: str | None = None,
    model=None,
    step: int | None = None,
    prepared: inputs_lib.Inputs | None = None,
    abstract_model=None,
) -> dict:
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
    return evaluate_store(
        config,
        workdir,
        store_dir=store_dir,
        decisions_dir=decisions_dir,
        split=split,
        disable_axiom=disable_axiom or config.eval.disable_axiom or None,
        model=model,
        step=step,
        abstract_model=abstract_model,
    )


__all__ = [
    "EvalReport",
    "EvaluationError",
    "decisions_from_codes",
    "evaluate",
    "evaluate_planner",
    "evaluate_store",
    "frame_l2",
    "horizons",
    "load_decisions",
    "metrics_document",
    "output_paths",
    "plan_all",
    "planner_throughput",
    "read_traces",
    "report_from_plans",
    "score",
    "summary_lines",
    "table1",
    "take",
    "write_report",
]
