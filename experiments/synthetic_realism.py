"""How nuScenes-like the default synthetic data is, and what that buys zero-shot (RESULTS.md "Synthetic realism").

    python experiments/synthetic_realism.py --train                  # `make realism`: trains what is missing first
    python experiments/synthetic_realism.py --runs runs/realism      # tables from finished runs only

1. Driving statistics (`nsjax.data.compare`: ego speed, standing-still share,
   3-s acceleration, |lateral offset at 3 s|, yaw rate, agents per frame per
   class) of the default `make train` training data (RUNS/seed0/data/train/store:
   48 scenes of data seed 0) before and after the calibration of issue 18,
   against the real ego validation split and the 10 nuScenes-mini scenes, with
   the 1-D Wasserstein distance of each and the issue's targets checked. "Before"
   is the per-frame statistics file BEFORE_STATS (written by `--save-before
   STORE` from the same 48 scenes generated at commit 05a1d96, the last
   uncalibrated generator). Overlaid histograms go to FIGURE.
2. Zero-shot on the 10 mini scenes: the default `make train` model
   (experiments/default.py, `nsjax train ... seed=S`) of each seed, evaluated on
   every mini frame with a complete 3 s future, beside constant velocity (the
   RESULTS.md section (1) reference, `experiments/ablation.py`) and CTRA
   (`experiments/ego_references.py`), on the same frames and metrics.
`--train` trains the missing seeds one at a time (`nice`), timing each run.
Writes RUNS/synthetic_realism.json (every number, per seed) and the section
between the markers of RESULTS.md, and prints what it wrote.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import ablation  # noqa: E402
import ego_references  # noqa: E402

from nsjax import config as config_lib  # noqa: E402
from nsjax import vocab  # noqa: E402
from nsjax.data import compare  # noqa: E402
from nsjax.data import store as store_lib  # noqa: E402
from nsjax.evaluate import run as evaluate_run  # noqa: E402

BEGIN, END = "<!-- synthetic-realism:begin -->", "<!-- synthetic-realism:end -->"
CONFIG = ROOT / "experiments" / "default.py"
BEFORE_STATS = ROOT / "experiments" / "results" / "synthetic_before_stats.npz"
FIGURE = ROOT / "docs" / "figures" / "synthetic_realism.png"
# The targets (issue 18), each against one real reference.
TARGETS = {"standing": 0.05, "median_speed": 1.0, "accel_q": 0.3, "turning": 0.03, "agents_rel": 0.25}


def real_stores(config, stores: pathlib.Path, shared: pathlib.Path) -> dict:
    """{"ego val": store, "mini": store}, converted into `stores` on first use."""
    return {
        "ego val": ablation._real_store(
            config, stores, "ego-val", "ego-trajectories", shared / "nuscenes-ego-trajectories", "val"
        ),
        "mini": ablation._real_store(
            config, stores, "sn-mini", "scenarionet", shared / "nuscenes-mini-scenarionet", None
        ),
    }


def run_config(seed: int):
    return config_lib.load_config(CONFIG, [f"seed={seed}"])


def train_missing(runs: pathlib.Path, seeds) -> None:
    """`nsjax train --config experiments/default.py --workdir RUNS/seedS seed=S` (what `make train` runs), timed."""
    runs.mkdir(parents=True, exist_ok=True)  # the seeds' logs sit beside their workdirs
    for seed in seeds:
        wd = runs / f"seed{seed}"
        if (wd / "eval" / "metrics.json").is_file():
            continue
        print(f"training seed {seed} into {wd} (log {wd}.log)", flush=True)
        t0 = time.perf_counter()
        with open(f"{wd}.log", "w") as log:
            subprocess.run(["nice", "-n", "10", sys.executable, "-m", "nsjax.cli", "train", "--config", str(CONFIG), "--workdir", str(wd),
                            f"seed={seed}"], check=True, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
        (wd / "train_seconds.json").write_text(json.dumps({"seconds": round(time.perf_counter() - t0, 1)}))


def train_seconds(runs: pathlib.Path, seed: int) -> float | None:
    """Wall time of a seed's training run: train_seconds.json (--train), else GNU time's line in RUNS/seedS.log."""
    f = runs / f"seed{seed}" / "train_seconds.json"
    if f.is_file():
        return float(json.loads(f.read_text())["seconds"])
    log = runs / f"seed{seed}.log"
    for line in log.read_text().splitlines() if log.is_file() else []:
        if "Elapsed (wall clock) time" in line:
            parts = [float(x) for x in line.rsplit(" ", 1)[1].split(":")]
            return sum(x * 60**i for i, x in enumerate(reversed(parts)))
    return None


def save_before(store, path: pathlib.Path = BEFORE_STATS) -> None:
    stats = compare.store_statistics(store)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **stats.values)
    print(f"wrote {path} ({len(stats.values['speed'])} frames of {store})")


def load_before(path: pathlib.Path = BEFORE_STATS) -> compare.StoreStats:
    with np.load(path) as z:
        return compare.StoreStats("synthetic before", {k: z[k] for k in z.files})


def check_targets(
    after: compare.StoreStats, ego_val: compare.StoreStats, mini: compare.StoreStats
) -> list[tuple[str, str, bool]]:
    """(target, measured, met) for each target of issue 18."""
    a, v, m = compare.summary(after), compare.summary(ego_val), compare.summary(mini)
    out = []
    d = abs(a["standing"]["mean"] - v["standing"]["mean"])
    out.append(("standing-still share within 5 points of ego val's", f"{100 * d:.1f} points", d <= TARGETS["standing"]))
    d = abs(a["speed"]["q50"] - v["speed"]["q50"])
    out.append(("median speed within 1.0 m/s of ego val's", f"{d:.2f} m/s", d <= TARGETS["median_speed"]))
    for q in ("q05", "q95"):
        d = abs(a["accel"][q] - v["accel"][q])
        out.append(
            (
                f"acceleration {q[1:]} % quantile within 0.3 m/s^2 of ego val's",
                f"{d:.2f} m/s^2",
                d <= TARGETS["accel_q"],
            )
        )
    d = abs(a["turning"]["mean"] - v["turning"]["mean"])
    out.append(
        (
            "\\|lateral at 3 s\\| > 2 m share within 3 points of ego val's",
            f"{100 * d:.1f} points",
            d <= TARGETS["turning"],
        )
    )
    for name in vocab.CATEGORIES:
        k = f"agents_{name}"
        if k in a and k in m and m[k]["mean"] > 0:
            rel = a[k]["mean"] / m[k]["mean"] - 1.0
            out.append(
                (
                    f"{name} agents per frame within 25 % of mini's",
                    f"{100 * rel:+.0f} %",
                    abs(rel) <= TARGETS["agents_rel"],
                )
            )
    return out


def zero_shot(runs: pathlib.Path, seeds, mini_store) -> dict:
    """{"cv": [..], "ctra": [..], "make train (kbm_asp)": [per seed]}: TABLE_KEYS on every mini frame."""
    base = run_config(seeds[0])
    decisions = ablation._decisions(base, mini_store)
    d = ego_references.load(mini_store)
    rows = {"cv": [ablation.evaluate_cv(base, mini_store)]}
    r = evaluate_run.score(base, d["samples"], np.asarray(ego_references.ctra(d), np.float32))
    rows["ctra"] = [
        {**{k: r[k] for k in ablation.TABLE_KEYS if k in r}, "frames": r["_provenance"]["stp3"]["samples_evaluated"]}
    ]
    rows["make train model"] = []
    for seed in seeds:
        wd = runs / f"seed{seed}"
        rows["make train model"].append({"seed": seed, **mini_metrics(run_config(seed), wd, mini_store, decisions)})
    return rows


def mini_metrics(config, wd: pathlib.Path, mini_store, decisions) -> dict:
    """The run's evaluation on mini: WD/eval-mini, reused when it is newer than the run's checkpoints."""
    done = wd / "eval-mini" / "metrics.json"
    ckpt = max((f.stat().st_mtime for f in (wd / "checkpoints").rglob("*") if f.is_file()), default=float("inf"))
    if done.is_file() and done.stat().st_mtime > ckpt:
        m = json.loads(done.read_text())
        return {**{k: m[k] for k in ablation.TABLE_KEYS if k in m}, "feasible_fraction": ablation.feasible_fraction(m["feasibility"]),
                "frames": m["provenance"]["stp3"]["samples_evaluated"]}  # fmt: skip
    return ablation.evaluate_on(config, wd, mini_store, decisions, wd / "eval-mini")


def unseen_subset(runs: pathlib.Path, seeds, mini_store, shared: pathlib.Path) -> dict:
    """The same rows on the 4 mini scenes that are nuScenes val scenes (no calibration nor training saw them)."""
    base = run_config(seeds[0])
    d = ego_references.load(mini_store)
    scenes = np.asarray(store_lib.open_store(mini_store).scene_tokens, str)
    keep = ~np.isin(scenes, sorted(ablation.ego_train_scene_tokens(shared)))
    samples, horizon = d["samples"], int(base.model.horizon)
    rows = {"cv": [ablation.score_subset(base, samples, ablation.constant_velocity(samples, dt=base.data.dt, horizon=horizon), keep)],
            "ctra": [ablation.score_subset(base, samples, ego_references.ctra(d), keep)], "make train model": []}  # fmt: skip
    for seed in seeds:
        pred = np.load(runs / f"seed{seed}" / "eval-mini" / "predictions.npz")["chosen"]
        rows["make train model"].append({"seed": seed, **ablation.score_subset(base, samples, pred, keep)})
    return rows


def _mean_std(values) -> str:
    v = np.asarray(values, np.float64)
    return f"{v.mean():.3f}" if len(v) == 1 else f"{v.mean():.3f} ± {v.std(ddof=1):.3f}"


def zero_shot_table(rows: dict) -> str:
    keys = ("l2_1s", "l2_2s", "l2_3s", "l2_avg", "col_1s", "col_2s", "col_3s", "col_avg")
    head = ("| planner (seeds) | L2 1s (m) | L2 2s | L2 3s | L2 Avg. | Col. 1s (%) | Col. 2s | Col. 3s | Col. Avg. | frames |\n"
            "|---|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    lines = [head]
    for name, runs in rows.items():
        seeds = ",".join(str(r["seed"]) for r in runs) if "seed" in runs[0] else "-"
        lines.append(
            f"| {name} ({seeds}) | "
            + " | ".join(_mean_std([r[k] for r in runs]) for k in keys)
            + f" | {runs[0]['frames']} |"
        )
    return "\n".join(lines)


def section(tables: dict, targets, zero: dict, timings: dict) -> str:
    met = sum(ok for *_, ok in targets)
    model = np.array([r["l2_avg"] for r in zero["make train model"]])
    col = np.array([r["col_avg"] for r in zero["make train model"]])
    cv = zero["cv"][0]
    verdict = (f"mean L2 Avg. {model.mean():.3f} m vs constant velocity's {cv['l2_avg']:.3f} m "
               f"({'beats' if model.mean() < cv['l2_avg'] else 'does not beat'} it; every seed below it: {bool((model < cv['l2_avg']).all())}), "
               f"collisions Avg. {col.mean():.3f} % vs {cv['col_avg']:.3f} % "
               f"({'no higher' if col.mean() <= cv['col_avg'] else 'higher'})")  # fmt: skip
    lines = [
        "## Synthetic realism: the default data against real nuScenes driving (issue 18)",
        "",
        "Computed by `experiments/synthetic_realism.py` (`make realism`). Statistics per frame with a complete 3 s",
        "future (`nsjax data compare`, defined in `nsjax/data/compare.py`): the default `make train` training data",
        "(48 scenes, data seed 0) after the calibration (docs/synthetic_calibration.md: each parameter and the",
        "statistic it was fitted to, on the ego train split and the 6 mini train scenes) and before it (the",
        "generator at 05a1d96), against the held-out real references: the ego validation split and all 10 mini",
        "scenes. W1: the 1-D Wasserstein distance between two stores' distributions of a statistic (in its",
        "unit; for a share, the difference of the shares), before and after against each real reference.",
        "",
        tables["comparison"],
        "",
        f"![histograms](docs/figures/{FIGURE.name})",
        "",
        f"Targets of issue 18 ({met} of {len(targets)} met):",
        "",
        "| target | calibrated data | met |",
        "|---|---|---|",
        *[f"| {t} | {m} | {'yes' if ok else 'no'} |" for t, m, ok in targets],
        "",
        "Zero-shot on the 10 mini scenes (real agents and lanes; no mini frame is trained on): the default",
        "`make train` model (experiments/default.py: kbm_asp, D = 128, 800 steps) trained on the calibrated data,",
        "one run per seed (the seed sets the data too), beside constant velocity (as in section (1)) and CTRA",
        "(constant turn rate and halved acceleration from the timed history, `experiments/ego_references.py`).",
        'Mean ± sample std over seeds. There is no "before" row: the uncalibrated data\'s `make train` model was',
        "not evaluated on mini (section (1)'s synthetic-trained rows are smaller models: D = 32, 150 steps).",
        "",
        zero["table"],
        "",
        f"The model: {verdict}.",
        "",
        "`make train` wall time per seed (2 shared cores): "
        + ", ".join(f"seed {s}: {t / 60:.1f} min" for s, t in timings.items())
        + "."
        if timings
        else "",
    ]
    return "\n".join(lines).rstrip() + "\n"


def write_results_md(path: pathlib.Path, text: str) -> None:
    md = path.read_text() if path.is_file() else ""
    block = f"{BEGIN}\n{text}{END}"
    if BEGIN in md and END in md:
        md = md[: md.index(BEGIN)] + block + md[md.index(END) + len(END) :]
    else:
        md = md.rstrip() + "\n\n" + block + "\n"
    path.write_text(md)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--runs",
        type=pathlib.Path,
        default=ROOT / "runs" / "realism",
        help="RUNS/seed<S> workdirs of the default config",
    )
    ap.add_argument(
        "--stores", type=pathlib.Path, default=ROOT / "runs" / "stores", help="where the real stores are converted"
    )
    ap.add_argument("--shared", type=pathlib.Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--train", action="store_true", help="train the missing seeds first (one at a time)")
    ap.add_argument(
        "--save-before", metavar="STORE", help="write BEFORE_STATS from a store of the uncalibrated generator and stop"
    )
    ap.add_argument("--results", type=pathlib.Path, default=ROOT / "RESULTS.md")
    args = ap.parse_args(argv)
    if args.save_before:
        save_before(args.save_before)
        return 0
    seeds = [int(s) for s in args.seeds.split(",") if s]
    if args.train:
        train_missing(args.runs, seeds)
    config = run_config(seeds[0])
    real = real_stores(config, args.stores, args.shared)
    after = compare.store_statistics(args.runs / f"seed{seeds[0]}" / "data" / "train" / "store")
    after = compare.StoreStats("synthetic (calibrated)", after.values)
    before = load_before()
    ego_val = compare.StoreStats("ego val", compare.store_statistics(real["ego val"]).values)
    mini = compare.StoreStats("mini (10 scenes)", compare.store_statistics(real["mini"]).values)
    stats = [before, after, ego_val, mini]
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    compare.plot_histograms(stats, FIGURE)
    targets = check_targets(after, ego_val, mini)
    zero = zero_shot(args.runs, seeds, real["mini"])
    zero_rows = dict(zero)
    unseen = unseen_subset(args.runs, seeds, real["mini"], args.shared)
    zero["table"] = (
        zero_shot_table(zero_rows)
        + "\n\nThe 4 mini scenes that are nuScenes val scenes (0103, 0553, 0796, 0916):\n\n"
        + zero_shot_table(unseen)
    )
    timings = {s: t for s in seeds if (t := train_seconds(args.runs, s)) is not None}
    text = section(
        {"comparison": compare.format_table(stats, pairs=[(0, 2), (1, 2), (0, 3), (1, 3)])}, targets, zero, timings
    )
    out = args.runs / "synthetic_realism.json"
    out.write_text(json.dumps({"statistics": {s.name: compare.summary(s) for s in stats},
                               "wasserstein": {f"{a.name} vs {b.name}": compare.compare(a, b) for a in (before, after) for b in (ego_val, mini)},
                               "targets": [{"target": t, "measured": m, "met": bool(ok)} for t, m, ok in targets],
                               "zero_shot_mini": zero_rows, "zero_shot_mini_val4": unseen, "train_seconds": timings}, indent=1))  # fmt: skip
    write_results_md(args.results, text)
    print(text)
    print(f"wrote {out}, {FIGURE} and the section of {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
