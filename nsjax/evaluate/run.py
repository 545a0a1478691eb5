"""`evaluate(config, workdir)`: plan every sample of a split and score it.

Writes under `WORKDIR/eval/` (or `out_dir`):
  metrics.json      the "stp3" protocol with both TPC modes (`tpc_*` MomAD's,
                    `tpc_scene_*` scene-reset), the "uniad" L2 and collision
                    values (`uniad_*`), the per-step curves behind them
                    (`per_step`), kinematic feasibility, inference throughput
                    (planner alone over the split, and the online loop with the
                    reasoning engine deciding each frame first on `loop_frames`
                    frames), provenance (checkpoint step, data manifest, each
                    protocol's record), the rule report; with `disable_axiom`,
                    a `counterfactual` entry; `decisions`, how the decisions agree
                    with the driver's GT future (`nsjax.reasoning.score`).
  predictions.npz   per frame: token, scene token, chosen plan (N, T, 2) m,
                    chosen mode, GT (N, T, 2) m and its mask, per-step L2
                    (N, T) m, and the decision it was conditioned on
                    (action / speed / tier codes of `nsjax.vocab`, found).
  rule_report.json  how often each axiom fired, won, was overridden (from the
                    decisions' traces.jsonl, when present).
and prints the table in the layout of the paper's Table 1.
"""

from __future__ import annotations

import json
import os
import pathlib
import time

import jax
import numpy as np

from nsjax import io, metrics, types
from nsjax.data import store as store_lib
from nsjax.errors import UserError
from nsjax.evaluate import predict
from nsjax.train import checkpoint
from nsjax.train.config import check_config
from nsjax.reasoning import score as decision_score
from nsjax.data.decisions import read_traces

HORIZONS = (1, 2, 3)  # s, the columns of Table 1


class EvaluationError(UserError, ValueError):
    """Inputs of an evaluation are missing or disagree; the message names the file or field."""




def table1(result: dict, *, tpc_key: str = "tpc", scene_tpc: bool = True) -> str:
    """The paper's Table 1 layout: L2 (m) / Col. (%) / TPC (m) at 1, 2, 3 s and Avg.

    The TPC row is MomAD's mode (what the paper reports); with `scene_tpc`
    and a `tpc_scene_*` entry a second row gives the scene-reset,
    ego-motion-compensated mode.
    """
    head = f"{'':12}" + "".join(f"{f'{h}s':>8}" for h in HORIZONS) + f"{'Avg.':>8}"
    rows = [head]
    lines = [("L2 (m)", "l2"), ("Col. (%)", "col"), ("TPC (m)", tpc_key)]
    if scene_tpc and "tpc_scene_avg" in result:
        lines.append(("TPC-sc (m)", "tpc_scene"))
    for label, key in lines:
        vals = [result.get(f"{key}_{h}s", float("nan")) for h in HORIZONS] + [result.get(f"{key}_avg", float("nan"))]
        rows.append(f"{label:12}" + "".join(f"{v:8.3f}" for v in vals))
    return "\n".join(rows)


# --- decisions -------------------------------------------------------------------------------


def load_decisions(tokens, decisions_dir, *, allow_missing: bool = False) -> types.Decision:
    """The precomputed Decision (N,) of each token (numpy leaves); EvaluationError naming a missing token."""
    from nsjax.data.decisions import load_decisions as load_table

    action, speed, tier, found = load_table(decisions_dir).lookup(np.asarray(tokens, dtype=str))
    if not allow_missing and not found.all():
        missing = np.asarray(tokens)[~found]
        raise EvaluationError(f"{decisions_dir}: no decision for sample token {str(missing[0])!r} "
                              f"({len(missing)} of {len(found)}); run nsjax reason precompute for this store")
    return types.Decision(action=action, speed=speed, tier=tier, valid=found)


def decisions_from_codes(codes) -> types.Decision:
    """(3, N) action / speed / tier codes -> Decision (N,), all valid."""
    codes = np.asarray(codes, np.int32)
    return types.Decision(action=codes[0], speed=codes[1], tier=codes[2], valid=np.ones(codes.shape[1], bool))



# --- planning and scoring --------------------------------------------------------------------


def take(tree, idx):
    """Rows `idx` of every leaf (numpy) of a batched pytree."""
    return jax.tree.map(lambda x: np.asarray(x)[idx], tree)


def plan_all(model, samples: types.Sample, decisions: types.Decision, *, batch_size: int, forward=None) -> tuple[dict, float]:
    """Plans every frame in order: ({chosen (N, T, 2), chosen_mode (N,), velocity_bias (N,)}, warm seconds).

    The first batch is planned once before the clock starts, so the time is
    inference, not compilation.
    """
    n = int(np.shape(samples.command)[0])
    starts = range(0, n, batch_size)
    batches = [(take(samples, slice(s, s + batch_size)), take(decisions, slice(s, s + batch_size))) for s in starts]
    forward = forward if forward is not None else predict.make_forward(model)
    for _ in predict.plan_batches(model, batches[:1], batch_size=batch_size, forward=forward):  # compile
        pass
    out = {"chosen": [], "chosen_mode": [], "velocity_bias": []}
    t0 = time.perf_counter()
    for plan, _ in predict.plan_batches(model, batches, batch_size=batch_size, forward=forward):
        out["chosen"].append(plan.chosen)
        out["chosen_mode"].append(plan.chosen_mode)
        out["velocity_bias"].append(plan.velocity_bias)
    seconds = time.perf_counter() - t0
    return {k: np.concatenate(v) for k, v in out.items()}, seconds


def score(config, samples: types.Sample, pred) -> dict:
    """Every metric of metrics.json for plans `pred` (N, T, 2) of `samples` (N,), in store order."""
    boxes = samples.future_boxes
    common = dict(
        pred=np.asarray(pred), gt=np.asarray(samples.future.xy), gt_valid=np.asarray(samples.future.valid),
        agent_boxes=np.asarray(boxes.as_array()), agent_valid=np.asarray(boxes.valid),
        scene_index=np.asarray(samples.scene_index), ego_pose=np.asarray(samples.ego_pose),
    )  # fmt: skip
    # Future GT boxes carry no class: every box counts, as the protocol asks ("all classes").
    kwargs = config.metrics.planning.to_dict()
    stp3_momad = metrics.evaluate_planning(**common, **kwargs, protocol="stp3", tpc_mode="momad")
    stp3_scene = metrics.evaluate_planning(**common, **kwargs, protocol="stp3", tpc_mode="scene")
    uniad = metrics.evaluate_planning(**common, **kwargs, protocol="uniad", tpc_mode="momad")
    result = {k: v for k, v in stp3_momad.items() if isinstance(v, float)}
    result.update({f"tpc_scene_{k[4:]}": v for k, v in stp3_scene.items() if k.startswith("tpc_")})
    result.update({f"uniad_{k}": v for k, v in uniad.items() if k.startswith(("l2_", "col_"))})
    # The per-step curves behind the horizon values (stp3 L2 / collision % / TPC, and the scene-mode TPC).
    result["per_step"] = {**stp3_momad["per_step"], "tpc_scene": stp3_scene["per_step"]["tpc"],
                          "uniad_l2": uniad["per_step"]["l2"], "uniad_col": uniad["per_step"]["col"]}
    result["feasibility"] = metrics.kinematic_feasibility(np.asarray(pred), config.data.dt, **config.metrics.feasibility.to_dict())
    result["_provenance"] = {"stp3": stp3_momad["provenance"], "stp3_scene_tpc": stp3_scene["provenance"],
                             "uniad": uniad["provenance"]}
    return result


def reasoning_throughput(config, model, store, *, frames: int, batch_size: int, forward=None) -> dict:
    """Frames/s of the whole online loop on the first `frames` frames: decide each frame, then plan the batch.

    The reasoner (config.reasoning, extractor config.inputs.extractor) is
    built and warmed up on one frame before the clock starts; the planner's
    compile is outside the clock too.
    """
    from nsjax.reasoning import Reasoner, scene_from_sample

    n = min(int(frames), len(store))
    if n == 0:
        raise EvaluationError("reasoning_throughput: the store is empty")
    reasoner = Reasoner(config.reasoning, config.inputs.extractor)
    samples = store.samples(np.arange(n))
    reasoner.decide(scene_from_sample(store.sample(0)), trace_facts=False)
    forward = forward if forward is not None else predict.make_forward(model)
    dummy = types.Decision(*(np.zeros(n, np.int32),) * 3, valid=np.ones(n, bool))
    plan_all(model, take(samples, slice(0, min(n, batch_size))), take(dummy, slice(0, min(n, batch_size))),
             batch_size=batch_size, forward=forward)  # compile outside the clock
    reason_s = plan_s = 0.0
    for s in range(0, n, batch_size):
        idx = np.arange(s, min(s + batch_size, n))
        t0 = time.perf_counter()
        codes = np.array([reasoner.decide(scene_from_sample(store.sample(int(i))), trace_facts=False).codes for i in idx],
                         np.int32).T
        t1 = time.perf_counter()
        for _ in predict.plan_batches(model, [(take(samples, idx), decisions_from_codes(codes))], batch_size=batch_size,
                                      forward=forward):
            pass
        plan_s += time.perf_counter() - t1
        reason_s += t1 - t0
    return {"loop_frames": n, "reasoning_frames_per_s": n / reason_s, "planner_in_loop_frames_per_s": n / plan_s,
            "with_reasoning_frames_per_s": n / (reason_s + plan_s), "reasoning_ms_per_frame": 1e3 * reason_s / n,
            "extractor": config.inputs.extractor}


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


def evaluate_store(config, workdir, *, store_dir, decisions_dir, out_dir=None, split: str = "val",
                   disable_axiom: str | None = None, model=None, step: int | None = None,
                   measure_reasoning: bool = True, verbose: bool = True) -> dict:
    """Plans and scores every sample of the store at `store_dir` with the decisions in `decisions_dir`.

    `model`/`step` default to the latest checkpoint of `workdir`. Writes the
    files of the module docstring under `out_dir` (default WORKDIR/eval) and
    returns the metrics.json dict.
    """
    from nsjax.evaluate import explain

    workdir = pathlib.Path(workdir)
    if disable_axiom:
        from nsjax.evaluate import counterfactual as cf

        cf.check_axiom(config.reasoning, disable_axiom)  # before any planning: a typo fails at once
    _check_writable(pathlib.Path(out_dir) if out_dir is not None else workdir / "eval")  # now, not after planning
    if model is None:
        model, step = checkpoint.load_planner(config, workdir)
    store = store_lib.open_store(store_dir)
    if len(store) == 0:
        raise EvaluationError(f"{store_dir}: the store has no samples")
    samples = store.samples(np.arange(len(store)))
    decisions = load_decisions(store.tokens, decisions_dir)
    bs = int(config.eval.batch_size)
    forward = predict.make_forward(model)
    plans, plan_seconds = plan_all(model, samples, decisions, batch_size=bs, forward=forward)
    result = score(config, samples, plans["chosen"])
    prov = result.pop("_provenance")
    result["throughput"] = {"planner_frames_per_s": len(store) / plan_seconds, "frames": len(store), "batch_size": bs,
                            "devices": [str(d) for d in jax.devices()]}
    if measure_reasoning and int(config.eval.throughput_frames) > 0:
        result["throughput"].update(reasoning_throughput(config, model, store, frames=config.eval.throughput_frames,
                                                         batch_size=bs, forward=forward))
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
        from nsjax.evaluate import counterfactual as cf

        result["counterfactual"] = cf.evaluate_disabled(config, model, store, samples, decisions, plans, traces,
                                                        axiom=disable_axiom, out_dir=out, batch_size=bs, base=result,
                                                        forward=forward)
    gt_valid = np.asarray(samples.future.valid)
    l2 = np.where(gt_valid, np.linalg.norm(plans["chosen"] - np.asarray(samples.future.xy), axis=-1), np.nan)
    io.write_text(out / "metrics.json", json.dumps(result, indent=2, default=str) + "\n")
    io.savez(out / "predictions.npz", token=np.asarray(store.tokens, str), scene_token=np.asarray(store.scene_tokens, str),
                  chosen=plans["chosen"], chosen_mode=plans["chosen_mode"], velocity_bias=plans["velocity_bias"],
                  gt=np.asarray(samples.future.xy), gt_valid=gt_valid, l2=l2, command=np.asarray(samples.command),
                  action=decisions.action, speed=decisions.speed, tier=decisions.tier, decision_found=decisions.valid)
    if verbose:
        print(f"nsjax eval: {len(store)} {split} frames, checkpoint step {step} (stp3 protocol; TPC mode momad, "
              "TPC-sc mode scene)")
        print(table1(result))
        t = result["throughput"]
        line = f"nsjax eval: planner {t['planner_frames_per_s']:.0f} frames/s"
        if "with_reasoning_frames_per_s" in t:
            line += (f", with the reasoning engine {t['with_reasoning_frames_per_s']:.0f} frames/s "
                     f"({t['reasoning_ms_per_frame']:.2f} ms/frame reasoning, {t['loop_frames']} frames)")
        print(line)
        print(f"nsjax eval: wrote {out / 'metrics.json'}, {out / 'predictions.npz'}"
              + (f", {out / 'rule_report.json'}" if traces is not None else ""))
    return result


def evaluate(config, workdir, *, split: str | None = None, disable_axiom: str | None = None, model=None,
             step: int | None = None) -> dict:
    """Evaluates the latest checkpoint of `workdir` (or `model` at `step`) on the prepared `split` ("val" | "train")."""
    from nsjax.train import inputs as inputs_lib

    split = split or config.eval.split
    if split not in ("val", "train"):
        raise EvaluationError(f"eval.split must be 'val' or 'train', got {split!r}")
    check_config(config)
    checkpoint.require_trained(workdir)  # before preparing (maybe generating) any data
    prepared = inputs_lib.prepare(config, workdir)
    store_dir, decisions_dir = {
        "val": (prepared.val_store, prepared.val_decisions),
        "train": (prepared.train_store, prepared.train_decisions),
    }[split]
    return evaluate_store(config, workdir, store_dir=store_dir, decisions_dir=decisions_dir, split=split,
                          disable_axiom=disable_axiom or config.eval.disable_axiom or None, model=model, step=step)


__all__ = ["EvaluationError", "decisions_from_codes", "evaluate", "evaluate_store", "load_decisions", "plan_all",
           "read_traces", "reasoning_throughput", "score", "table1", "take"]
