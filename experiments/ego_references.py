"""Reference rows and trained planners on the real nuScenes ego validation split (RESULTS.md section "ego").

    python experiments/ego_references.py --data runs/ego/data --runs runs/ego-ablation
    python experiments/ego_references.py --data runs/ego/data --runs runs/ego-ablation --train --seeds 0,1,2

Physics and closed-form references, computed here from the stores that
`experiments/ego.py` prepares (DATA/train/store, DATA/val/store; converted
on first use from `--ego-dir` if missing), on the same 5,119 validation
frames (stp3: a full 3 s future), each from the past poses and their real
timestamps only (`nsjax.model.history_kinematics`):
  cv_last      constant velocity, straight, speed of the last interval over its real gap;
  cv           constant velocity, straight, speed from the uneven-gap second-order difference;
  ctra         constant turn rate and acceleration, acceleration halved (`model.prior_acceleration_scale`);
  ridge        ridge regression (numpy closed form, one per command) of the future's offset from the
               CTRA rollout on the past positions, time offsets, valid flags, speed, acceleration, yaw rate
               and the CTRA rollout; fitted on the train split, lambda fixed beforehand.
Trained planners: every RUNS/<variant>-s<seed>/eval (metrics.json and predictions.npz written by
`nsjax train`), variants
  kbm_asp      experiments/ego.py as it is (bicycle model + ASP decision);
  kbm          the same without the decision (model.use_asp=False; no decision-derived loss: action_cls 0);
  regression   direct displacement regression with the same inputs (model.use_kbm=False, use_asp=False);
  kbm_asp_no_kinematics  the paper's "no ego status" setting (model.use_history_kinematics=False; opt-in).
`--train` trains (one at a time, `nice`) the variant x seed runs that are missing first.
Writes OUT (default RUNS/ego_results.json: every number below, per seed) and the table between the
markers of RESULTS.md (`--results`), and prints what it wrote.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nsjax import configs, io  # noqa: E402
from nsjax.runtime import host_memory  # noqa: E402
from nsjax.data import store as store_lib  # noqa: E402
from nsjax.evaluate import run as evaluate_run  # noqa: E402
from nsjax.model import _kinematics as kinematics  # noqa: E402
from nsjax.workdir import inputs as inputs_lib  # noqa: E402

BEGIN, END = "<!-- ego-results:begin -->", "<!-- ego-results:end -->"
DT = 0.5
HORIZON = 6
RIDGE_LAMBDA = 1.0  # on standardised features; fixed, not tuned on validation frames
VARIANTS = {  # name -> config overrides on experiments/ego.py
    "kbm_asp": [],
    "kbm": ["model.use_asp=False", "loss.weights.action_cls=0.0"],
    "regression": ["model.use_kbm=False", "model.use_asp=False", "loss.weights.action_cls=0.0"],
    # The paper's "no ego status" setting: no kinematics features on the ego token (opt-in: --variants).
    "kbm_asp_no_kinematics": ["model.use_history_kinematics=False"],
}
DEFAULT_VARIANTS = ("kbm_asp", "kbm", "regression")


def load(store_dir) -> dict:
    """The arrays the references need, for every sample of a store (store order)."""
    store = store_lib.open_store(store_dir)
    s = store.samples(np.arange(len(store)))
    kin = kinematics.history_kinematics(s.ego_history)
    return {
        "samples": s,
        "tokens": np.asarray(store.tokens, str),
        "hist_xy": np.asarray(s.ego_history.xy, np.float64),
        "hist_time": np.asarray(s.ego_history.time, np.float64),
        "hist_valid": np.asarray(s.ego_history.valid),
        "speed": np.asarray(kin.speed, np.float64),
        "acceleration": np.asarray(kin.acceleration, np.float64),
        "yaw_rate": np.asarray(kin.yaw_rate, np.float64),
        "has_past": np.asarray(kin.valid),
        "future": np.asarray(s.future.xy, np.float64),
        "full": np.asarray(s.future.valid).all(axis=-1),
        "command": np.asarray(s.command),
    }


def rollout_ctra(v0, accel, yaw_rate, *, horizon: int = HORIZON, dt: float = DT, substeps: int = 50) -> np.ndarray:
    """(N, T, 2) constant turn rate and acceleration from the origin heading +x, speed clamped at 0 (fine Euler-midpoint steps)."""
    n = len(v0)
    x, y, yaw, v = np.zeros(n), np.zeros(n), np.zeros(n), np.asarray(v0, np.float64).copy()
    h = dt / substeps
    out = np.zeros((n, horizon, 2))
    for k in range(horizon):
        for _ in range(substeps):
            v_new = np.maximum(v + accel * h, 0.0)
            v_mid, yaw_mid = 0.5 * (v + v_new), yaw + 0.5 * yaw_rate * h
            x, y = x + h * v_mid * np.cos(yaw_mid), y + h * v_mid * np.sin(yaw_mid)
            yaw, v = yaw + yaw_rate * h, v_new
        out[:, k] = np.stack([x, y], -1)
    return out


def straight(v0) -> np.ndarray:
    t = DT * np.arange(1, HORIZON + 1)
    return np.stack([np.asarray(v0)[:, None] * t, np.zeros((len(v0), HORIZON))], -1)


def cv_last_speed(d: dict) -> np.ndarray:
    h1 = np.maximum(-d["hist_time"][:, -1], 1e-3)
    return np.where(d["hist_valid"][:, -1], -d["hist_xy"][:, -1, 0] / h1, 0.0)


def ctra(d: dict, accel_scale: float = 0.5) -> np.ndarray:
    return rollout_ctra(d["speed"], accel_scale * d["acceleration"], d["yaw_rate"])


def ridge_features(d: dict, ctra_xy: np.ndarray) -> np.ndarray:
    n = len(d["speed"])
    return np.concatenate([
        d["hist_xy"].reshape(n, -1), d["hist_time"], d["hist_valid"].astype(float),
        np.stack([d["speed"], d["acceleration"], d["yaw_rate"], d["has_past"].astype(float)], -1),
        ctra_xy.reshape(n, -1),
    ], axis=1)  # fmt: skip


def fit_ridge(x, y, lam: float = RIDGE_LAMBDA):
    """(mean, std, W) of y - ctra ~ [standardised x, 1] W; closed form (X'X + lam I)^-1 X'y."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    z = np.concatenate([(x - mu) / sd, np.ones((len(x), 1))], axis=1)
    reg = lam * np.eye(z.shape[1])
    reg[-1, -1] = 0.0  # the intercept is not shrunk
    w = np.linalg.solve(z.T @ z + reg, z.T @ y)
    return mu, sd, w


def predict_ridge(model, x):
    mu, sd, w = model
    return np.concatenate([(x - mu) / sd, np.ones((len(x), 1))], axis=1) @ w


def ridge(train: dict, val: dict) -> np.ndarray:
    """Per command: fitted on the train frames with a full future, applied to every val frame."""
    c_tr, c_va = ctra(train), ctra(val)
    x_tr, x_va = ridge_features(train, c_tr), ridge_features(val, c_va)
    pred = c_va.copy()
    for cmd in np.unique(val["command"]):
        fit = train["full"] & (train["command"] == cmd)
        model = fit_ridge(x_tr[fit], (train["future"] - c_tr)[fit].reshape(int(fit.sum()), -1))
        at = val["command"] == cmd
        pred[at] += predict_ridge(model, x_va[at]).reshape(-1, HORIZON, 2)
    return pred


def l2_table(pred, d: dict, subset=None) -> dict:
    """stp3 L2 @1/2/3 s (mean over frames and the first 2H steps) and Avg. on frames with a full future (and `subset`)."""
    keep = d["full"] if subset is None else d["full"] & subset
    err = np.linalg.norm(np.asarray(pred)[keep] - d["future"][keep], axis=-1)
    out = {f"l2_{s}s": float(err[:, : 2 * s].mean()) for s in (1, 2, 3)}
    out["l2_avg"] = float(np.mean([out[f"l2_{s}s"] for s in (1, 2, 3)]))
    out["frames"] = int(keep.sum())
    return out


def scores(pred, d: dict, config) -> dict:
    """L2 (all, with a past pose), TPC from `nsjax.evaluate.run.score` (the metrics of metrics.json)."""
    full = evaluate_run.score(config, d["samples"], np.asarray(pred, np.float32))
    mine = l2_table(pred, d)
    if abs(mine["l2_avg"] - full["l2_avg"]) > 1e-4:  # the stp3 L2 here and nsjax.metrics must agree
        raise RuntimeError(f"L2 mismatch: {mine['l2_avg']} here vs {full['l2_avg']} from nsjax.metrics")
    return {
        **mine,
        "l2_avg_past": l2_table(pred, d, d["has_past"])["l2_avg"],
        "l2_avg_first": l2_table(pred, d, ~d["has_past"])["l2_avg"],
        "tpc_avg": full["tpc_avg"],
        "tpc_scene_avg": full["tpc_scene_avg"],
    }


def references(train: dict, val: dict, config) -> dict:
    preds = {
        "cv_last": straight(cv_last_speed(val)),
        "cv": straight(val["speed"]),
        "ctra_full_accel": ctra(val, 1.0),
        "ctra": ctra(val),
        "ridge": ridge(train, val),
    }
    return {name: scores(p, val, config) for name, p in preds.items()}


def run_dir(runs: pathlib.Path, variant: str, seed: int) -> pathlib.Path:
    return runs / f"{variant}-s{seed}"


def train_missing(runs: pathlib.Path, data: pathlib.Path, seeds, variants, extra, overrides=None) -> None:
    """Trains RUNS/<variant>-s<seed> where it has no eval/metrics.json, with `overrides` (default VARIANTS) of the variant."""
    overrides = VARIANTS if overrides is None else overrides
    for variant in variants:
        for seed in seeds:
            wd = run_dir(runs, variant, seed)
            if (wd / "eval" / "metrics.json").is_file():
                continue
            cmd = ["nice", "-n", "10", sys.executable, "-m", "nsjax.cli", "train", "--config", str(ROOT / "experiments" / "ego.py"),
                   "--workdir", str(wd), f"seed={seed}", f"inputs.data_dir={data}", *overrides[variant], *extra]  # fmt: skip
            print("ego_references: running", " ".join(cmd), flush=True)
            t0 = time.perf_counter()
            # One persistent compilation cache: the seeds of a variant compile the same programs (results unchanged).
            env = {"JAX_COMPILATION_CACHE_DIR": str(runs / "jax-cache"), **os.environ, "PYTHONPATH": str(ROOT)}
            subprocess.run(cmd, check=True, env=env)
            (wd / "wall_seconds.txt").write_text(f"{time.perf_counter() - t0:.1f}\n")


def trained(runs: pathlib.Path, val: dict, seeds, variants) -> dict:
    """{variant: {"seeds": {seed: metrics}, "mean": ..., "std": ...}} of the runs that exist."""
    pos = {t: i for i, t in enumerate(val["tokens"])}
    out = {}
    for variant in variants:
        per = {}
        for seed in seeds:
            ev = run_dir(runs, variant, seed) / "eval"
            if not (ev / "metrics.json").is_file():
                continue
            m = json.loads((ev / "metrics.json").read_text())
            with np.load(ev / "predictions.npz") as z:
                chosen = np.zeros_like(val["future"])
                chosen[[pos[str(t)] for t in z["token"]]] = z["chosen"]
            row = l2_table(chosen, val)
            if abs(row["l2_avg"] - m["l2_avg"]) > 1e-3:
                raise RuntimeError(
                    f"{ev}: predictions.npz gives L2 Avg. {row['l2_avg']:.4f}, metrics.json {m['l2_avg']:.4f}"
                )
            row.update(l2_avg_past=l2_table(chosen, val, val["has_past"])["l2_avg"],
                       l2_avg_first=l2_table(chosen, val, ~val["has_past"])["l2_avg"], tpc_avg=m["tpc_avg"],
                       tpc_scene_avg=m["tpc_scene_avg"], step=m.get("provenance", {}).get("checkpoint_step"))  # fmt: skip
            wall = run_dir(runs, variant, seed) / "wall_seconds.txt"
            if wall.is_file():
                row["wall_seconds"] = float(wall.read_text())
            per[seed] = row
        if per:
            keys = ("l2_1s", "l2_2s", "l2_3s", "l2_avg", "l2_avg_past", "l2_avg_first", "tpc_avg", "tpc_scene_avg")
            vals = {k: np.array([r[k] for r in per.values()]) for k in keys}
            out[variant] = {"seeds": per, "mean": {k: float(v.mean()) for k, v in vals.items()},
                            "std": {k: float(v.std(ddof=1)) if len(v) > 1 else None for k, v in vals.items()}}  # fmt: skip
    return out


def table(result: dict) -> str:
    cols = ("l2_1s", "l2_2s", "l2_3s", "l2_avg", "l2_avg_past", "l2_avg_first", "tpc_avg", "tpc_scene_avg")
    head = ("| predictor (seeds) | L2 1s (m) | L2 2s | L2 3s | L2 Avg. | L2 Avg., >= 1 past pose | L2 Avg., frame 0 | "
            "TPC Avg. (momad) | TPC Avg. (scene) |\n|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    rows = []
    names = {"cv_last": "constant velocity, last interval, real gap", "cv": "constant velocity, second order, real gaps",
             "ctra_full_accel": "CTRA, measured acceleration", "ctra": "CTRA, acceleration halved",
             "ridge": "ridge regression per command (train split)"}  # fmt: skip
    for k, r in result["references"].items():
        rows.append(f"| {names[k]} | " + " | ".join(f"{r[c]:.3f}" for c in cols) + " |")
    for k, r in result["trained"].items():
        n = len(r["seeds"])
        cell = lambda c: f"{r['mean'][c]:.3f}" + (f" ± {r['std'][c]:.3f}" if r["std"][c] is not None else "")
        rows.append(
            f"| {k} ({n}: seeds {', '.join(str(s) for s in r['seeds'])}) | " + " | ".join(cell(c) for c in cols) + " |"
        )
    f = result["frames"]
    note = (f"\n\n{f['evaluated']} of {f['val']} validation frames evaluated (a full 3 s future); {f['no_past']} of them are a "
            f"scene's first keyframe (no past pose: the column 'frame 0'; '>= 1 past pose' leaves them out: {f['with_past']} frames). "
            "Mean ± sample std (ddof 1) over the seeds listed; every number is computed by experiments/ego_references.py.")  # fmt: skip
    return head + "\n" + "\n".join(rows) + note


def write_results_md(path: pathlib.Path, text: str, *, begin: str = BEGIN, end: str = END) -> None:
    """The table between the markers of `path` (appended with them where it has none), atomically."""
    io.write_section(path, begin, end, text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--data",
        type=pathlib.Path,
        default=ROOT / "runs" / "ego" / "data",
        help="DATA/{train,val}/store (converted if missing)",
    )
    ap.add_argument(
        "--runs", type=pathlib.Path, default=ROOT / "runs" / "ego-ablation", help="RUNS/<variant>-s<seed> workdirs"
    )
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=f"of {', '.join(VARIANTS)}")
    ap.add_argument("--train", action="store_true", help="train the missing variant x seed runs first (one at a time)")
    ap.add_argument("--train-only", action="store_true", help="with --train: train the missing runs, score nothing")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="extra config overrides for --train")
    ap.add_argument("--ego-dir", default="../shared/data/nuscenes-ego-trajectories")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="results JSON (default RUNS/ego_results.json)")
    ap.add_argument(
        "--results", type=pathlib.Path, default=ROOT / "RESULTS.md", help="markdown file to write the table into"
    )
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    variants = [v for v in args.variants.split(",") if v]
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        ap.error(f"unknown variants {sorted(unknown)}; known: {sorted(VARIANTS)}")
    config = configs.default()
    config.inputs.ego_dir = args.ego_dir
    for split in ("train", "val"):
        if not (args.data / split / "store" / store_lib.MANIFEST_FILE).is_file():
            inputs_lib.ego_store(config, split, args.data / split / "store")
    if args.train:
        train_missing(args.runs, args.data, seeds, variants, args.set)
        if args.train_only:
            return 0
    t0 = time.perf_counter()
    train, val = load(args.data / "train" / "store"), load(args.data / "val" / "store")
    result = {
        "frames": {
            "val": len(val["full"]),
            "evaluated": int(val["full"].sum()),
            "no_past": int((val["full"] & ~val["has_past"]).sum()),
            "with_past": int((val["full"] & val["has_past"]).sum()),
            "train": len(train["full"]),
        },  # fmt: skip
        "references": references(train, val, config),
        "trained": trained(args.runs, val, seeds, variants),
        "ridge_lambda": RIDGE_LAMBDA,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    out = args.out or args.runs / "ego_results.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    io.write_text(out, json.dumps(result, indent=1) + "\n")
    text = table(result)
    write_results_md(args.results, text)
    print(text)
    print(f"ego_references: wrote {out} and the table in {args.results}")
    return 0


if __name__ == "__main__":
    host_memory.reexec_with_huge_pages()  # once, before anything starts (nsjax/runtime/host_memory.py)
    raise SystemExit(main())
