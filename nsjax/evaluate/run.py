"""`evaluate(config, workdir)`: plan every sample of a split and score it.

Writes `WORKDIR/eval/metrics.json` (the "stp3" protocol with both TPC modes,
the "uniad" L2 and collision values, kinematic feasibility, provenance) and
`WORKDIR/eval/predictions.npz` (every sample's token, chosen plan, chosen
mode and decision), and prints the table in the layout of the paper's
Table 1.
"""

from __future__ import annotations

import json
import os
import pathlib
import time

import numpy as np

from nsjax import metrics, vocab
from nsjax.data import pipeline, store as store_lib
from nsjax.evaluate import predict
from nsjax.train import inputs as inputs_lib

HORIZONS = (1, 2, 3)


def _atomic_write_text(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _ordered_batches(store_dir, decisions_dir, batch_size: int):
    dataset = pipeline.make_dataset(
        store_dir, decisions_dir=decisions_dir, batch_size=batch_size, seed=0, shuffle=False, repeat=False,
        drop_remainder=False,
    )
    for batch in dataset:
        yield batch.sample, batch.decision


def table1(result: dict, *, tpc_key: str = "tpc") -> str:
    """The paper's Table 1 layout: L2 (m) / Col. (%) / TPC (m) at 1, 2, 3 s and Avg."""
    head = f"{'':8}" + "".join(f"{f'{h}s':>8}" for h in HORIZONS) + f"{'Avg.':>8}"
    rows = [head]
    for label, key in (("L2 (m)", "l2"), ("Col. (%)", "col"), ("TPC (m)", tpc_key)):
        vals = [result.get(f"{key}_{h}s", float("nan")) for h in HORIZONS] + [result.get(f"{key}_avg", float("nan"))]
        rows.append(f"{label:8}" + "".join(f"{v:8.3f}" for v in vals))
    return "\n".join(rows)


def evaluate(config, workdir, *, split: str | None = None) -> dict:
    workdir = pathlib.Path(workdir)
    split = split or config.eval.split
    prepared = inputs_lib.prepare(config, workdir)
    store_dir, decisions_dir = {
        "val": (prepared.val_store, prepared.val_decisions),
        "train": (prepared.train_store, prepared.train_decisions),
    }[split]
    model, step = predict.load_planner(config, workdir)
    store = store_lib.open_store(store_dir)

    t0 = time.perf_counter()
    chosen, modes, actions, speeds = [], [], [], []
    for plan, _ in predict.plan_batches(model, _ordered_batches(store_dir, decisions_dir, config.eval.batch_size),
                                        batch_size=config.eval.batch_size):  # fmt: skip
        chosen.append(plan.chosen)
        modes.append(plan.chosen_mode)
    plan_seconds = time.perf_counter() - t0
    pred = np.concatenate(chosen)
    everything = store.samples(np.arange(len(store)))
    gt = np.asarray(everything.future.xy)
    boxes = everything.future_boxes
    common = dict(
        pred=pred, gt=gt, gt_valid=np.asarray(everything.future.valid),
        agent_boxes=np.asarray(boxes.as_array()), agent_valid=np.asarray(boxes.valid),
        scene_index=np.asarray(everything.scene_index), ego_pose=np.asarray(everything.ego_pose),
    )  # fmt: skip
    # Future GT boxes carry no class: every box counts, as the protocol asks ("all classes").
    protocol_kwargs = {k: v for k, v in config.metrics.planning.to_dict().items() if k not in ("protocol", "tpc_mode", "classes")}
    common.update(protocol_kwargs)
    stp3_momad = metrics.evaluate_planning(**common, protocol="stp3", tpc_mode="momad")
    stp3_scene = metrics.evaluate_planning(**common, protocol="stp3", tpc_mode="scene")
    uniad = metrics.evaluate_planning(**common, protocol="uniad", tpc_mode="momad")
    feasibility = metrics.kinematic_feasibility(pred, config.data.dt, **config.metrics.feasibility.to_dict())
    result = {k: v for k, v in stp3_momad.items() if isinstance(v, float)}
    result.update({f"tpc_scene_{k[4:]}": v for k, v in stp3_scene.items() if k.startswith("tpc_")})
    result.update({f"uniad_{k}": v for k, v in uniad.items() if k.startswith(("l2_", "col_"))})
    result["feasibility"] = feasibility
    result["throughput"] = {"planner_frames_per_s": len(pred) / plan_seconds, "frames": len(pred)}
    result["provenance"] = {
        "checkpoint_step": step,
        "workdir": str(workdir),
        "split": split,
        "store": str(store_dir),
        "data_manifest": store.manifest,
        "stp3": stp3_momad["provenance"],
        "stp3_scene_tpc": stp3_scene["provenance"],
        "uniad": uniad["provenance"],
        "model": {"use_kbm": config.model.use_kbm, "use_asp": config.model.use_asp},
    }
    out = workdir / "eval"
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write_text(out / "metrics.json", json.dumps(result, indent=2, default=str))
    tmp = out / f".predictions.tmp-{os.getpid()}.npz"
    np.savez(tmp, token=store.tokens, chosen=pred, chosen_mode=np.concatenate(modes))
    os.replace(tmp, out / "predictions.npz")
    print(f"nsjax eval: {len(pred)} {split} frames, checkpoint step {step} (stp3 protocol, TPC mode momad)")
    print(table1(result))
    print(f"nsjax eval: wrote {out / 'metrics.json'} and {out / 'predictions.npz'}")
    return result
