"""The `make train` planner at a 3 s and a 6 s horizon, open loop (RESULTS.md section "horizon").

    python experiments/horizon.py --closed-loop      # trains what is missing first (~15 min on 2 cores)
    python experiments/horizon.py --runs runs/horizon --earlier runs/default

The 3 s model is `make train`'s config (experiments/default.py, RUNS/default-3s);
the 6 s model is the same config at 12 future keyframes
(experiments/default_6s.py: data.num_future = 12, so the decoder and the KBM
rollout plan 12 points; RUNS/default-6s), trained as many steps, both by the
same code here. `--earlier` (default runs/default, where `make train`
trains) adds that run as a second 3 s row where it has a checkpoint: the
gap between two 3 s runs of one seed is the noise the 3 s / 6 s gap is read
against. All are evaluated here (`nsjax.evaluate.run.evaluate_store`, into RUNS/eval-3s and
RUNS/eval-6s) on their own validation stores: the same 6 synthetic scenes
(the same seed), converted with 6 and with 12 future keyframes, so the
frames are the same and only the future's length differs. Beside them the
trivial references of experiments/ego_references.py, from the timed past
poses (`nsjax.model.history_kinematics`): constant velocity (straight) and
CTRA (constant turn rate and halved acceleration), rolled out 12 points.

Closed loop (`--closed-loop`): `nsjax sim --policy planner` (with pdm's
check, whose proposals are 4 s long: a 6 s plan is checked on its first 4 s)
and `planner-unchecked` of both models on the 10 nuScenes-mini scenes
(ScenarioNet, converted at 6 and at 12 future keyframes into RUNS/stores),
agents replayed from the log; the tracker follows each plan's first 0.5 s
either way.

stp3 skips a frame whose future is not valid to the end, so a 6 s future
keeps fewer frames than a 3 s one: every planner is scored on both sets
(the 6 s model's first 6 points on the 3 s frames; the 3 s model on the
frames with a full 6 s future). uniad keeps every frame (a step past the
log's end adds zero to its numerator).
Writes RUNS/horizon.json (every number) and the section between the markers
of RESULTS.md, and prints it.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import ego_references  # noqa: E402

from nsjax import config as config_lib, io  # noqa: E402
from nsjax.data import store as store_lib  # noqa: E402
from nsjax.evaluate import run as evaluate_run  # noqa: E402
from nsjax.evaluate.scoring import take  # noqa: E402
from nsjax.model import _kinematics as kinematics  # noqa: E402

BEGIN, END = "<!-- horizon:begin (written by experiments/horizon.py) -->", "<!-- horizon:end -->"
CONFIGS = {"3s": ROOT / "experiments" / "default.py", "6s": ROOT / "experiments" / "default_6s.py"}
SECONDS = (1, 2, 3, 4, 5, 6)
MINI = ROOT.parent / "shared" / "data" / "nuscenes-mini-scenarionet"
SIM_POLICIES = ("planner", "planner-unchecked")
SIM_KEYS = (
    "score",
    "no_at_fault_collision",
    "drivable_area_compliance",
    "ego_progress",
    "time_to_collision",
    "comfort",
    "at_fault_collisions",
)


TIMING = "horizon_train_minutes.json"  # written into a workdir this script trained


def train_missing(config_path: pathlib.Path, workdir: pathlib.Path) -> float | None:
    """Trains `workdir` with `nsjax train --no-eval` (`nice`) unless it has a checkpoint; the minutes it took
    (recorded in the workdir, so a later run reports them too), None where something else trained it."""
    if (workdir / "checkpoints").is_dir() and any((workdir / "checkpoints").iterdir()):
        timing = workdir / TIMING
        return json.loads(timing.read_text())["minutes"] if timing.is_file() else None
    cmd = [
        "nice",
        "-n",
        "10",
        sys.executable,
        "-m",
        "nsjax.cli",
        "train",
        "--config",
        str(config_path),
        "--workdir",
        str(workdir),
        "--no-eval",
    ]
    print("horizon: running", " ".join(cmd), flush=True)
    t0 = time.time()
    subprocess.run(cmd, check=True, cwd=ROOT)
    minutes = (time.time() - t0) / 60.0
    io.write_text(workdir / TIMING, json.dumps({"minutes": minutes}) + "\n")
    return minutes


def evaluated(config, workdir: pathlib.Path, out: pathlib.Path) -> tuple[dict, np.ndarray, np.ndarray]:
    """(metrics.json dict, chosen plans (N, T, 2), tokens (N,)) of `workdir`'s latest checkpoint on its val store."""
    data = workdir / "data" / "val"
    metrics = evaluate_run.evaluate_store(
        config, workdir, store_dir=data / "store", decisions_dir=data / "decisions", out_dir=out, verbose=False
    )
    with np.load(out / "predictions.npz") as z:
        return metrics, z["chosen"], z["token"]


def straight(speed: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """(N, steps, 2) constant velocity along +x at `speed` (N,) m/s."""
    t = dt * np.arange(1, steps + 1)
    return np.stack([speed[:, None] * t, np.zeros((len(speed), steps))], -1)


def references(samples, steps: int, dt: float) -> dict[str, np.ndarray]:
    """{"constant velocity", "CTRA"}: (N, steps, 2) plans from the timed past poses alone."""
    kin = kinematics.history_kinematics(samples.ego_history)
    v, a, w = (np.asarray(x, np.float64) for x in (kin.speed, kin.acceleration, kin.yaw_rate))
    return {
        "constant velocity": straight(v, steps, dt),
        "CTRA": ego_references.rollout_ctra(v, 0.5 * a, w, horizon=steps, dt=dt),
    }


def scored(config, samples, pred: np.ndarray, keep: np.ndarray | None = None) -> dict:
    """L2 (m) / collision (%) at every whole second of `pred` (N, T, 2), stp3 and uniad, on the frames `keep`."""
    if keep is not None:
        samples, pred = take(samples, keep), pred[keep]
    r = evaluate_run.score(config, samples, np.asarray(pred, np.float32))
    out = {
        k: v for k, v in r.items() if isinstance(v, float) and k.startswith(("l2_", "col_", "uniad_l2_", "uniad_col_"))
    }
    out["stp3_frames"] = r["_provenance"]["stp3"]["samples_evaluated"]
    out["uniad_frames"] = r["_provenance"]["uniad"]["samples_evaluated"]
    return out


def open_val(workdir: pathlib.Path):
    store = store_lib.open_store(workdir / "data" / "val" / "store")
    return store.samples(np.arange(len(store))), np.asarray(store.tokens, str)


def compare(configs: dict, runs: dict, plans: dict, tokens: dict) -> dict:
    """Every row of the section: {frame set: {planner: scored(...)}}; `runs`/`plans`/`tokens` keyed "3s", "6s"."""
    s3, tok3 = open_val(runs["3s"])
    s6, tok6 = open_val(runs["6s"])
    if not (np.array_equal(tok3, tok6) and np.array_equal(tokens["3s"], tok3) and np.array_equal(tokens["6s"], tok6)):
        raise RuntimeError("the 3 s and 6 s validation stores (or their predictions) hold different frames")
    if not np.array_equal(np.asarray(s3.command), np.asarray(s6.command)):
        raise RuntimeError("the 3 s and 6 s validation stores give different commands (converted before the 3 s rule?)")
    dt = float(configs["6s"].data.dt)
    full6 = np.asarray(s6.future.valid).all(axis=1)
    refs6 = references(s6, int(configs["6s"].data.num_future), dt)
    refs3 = {k: v[:, : int(configs["3s"].data.num_future)] for k, v in refs6.items()}
    c3, c6 = configs["3s"], configs["6s"]
    return {
        "3 s frames": {
            **{k: scored(c3, s3, v) for k, v in refs3.items()},
            "3 s model": scored(c3, s3, plans["3s"]),
            "6 s model (first 3 s)": scored(c3, s3, plans["6s"][:, : plans["3s"].shape[1]]),
        },
        "6 s frames": {
            **{k: scored(c6, s6, v) for k, v in refs6.items()},
            "3 s model": scored(c3, s3, plans["3s"], full6),
            "6 s model": scored(c6, s6, plans["6s"]),
        },
    }


def mini_store(out: pathlib.Path, num_future: int) -> pathlib.Path:
    """The 10 mini scenes as a store of `num_future` future keyframes at `out` (converted on first use)."""
    if not (out / "manifest.json").is_file():
        subprocess.run(
            [
                sys.executable,
                "-m",
                "nsjax.cli",
                "data",
                "convert",
                "--source",
                "scenarionet",
                "--input",
                str(MINI),
                "--out",
                str(out),
                "--num-future",
                str(num_future),
                "--no-progress",
            ],
            check=True,
            cwd=ROOT,
        )
    return out


def closed_loop(runs: dict, out: pathlib.Path) -> dict:
    """{model: {policy: the SIM_KEYS of `nsjax sim`'s metrics.json}} of both models on the mini scenes."""
    result = {}
    for k, steps in (("3s", 6), ("6s", 12)):
        store = mini_store(out / "stores" / f"sn-mini-{steps}", steps)
        for policy in SIM_POLICIES:
            where = out / f"sim-{k}" / policy
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "nsjax.cli",
                    "sim",
                    "--store",
                    str(store),
                    "--policy",
                    policy,
                    "--config",
                    str(CONFIGS[k]),
                    "--workdir",
                    str(runs[k]),
                    "--lane-polygons",
                    str(MINI),
                    "--no-report",
                    "--out",
                    str(where),
                ],
                check=True,
                cwd=ROOT,
                stdout=subprocess.DEVNULL,
            )
            m = json.loads((where / "metrics.json").read_text())
            result.setdefault(k, {})[policy] = {key: m[key] for key in SIM_KEYS}
    return result


def closed_loop_table(cl: dict) -> str:
    head = ["planner", "policy", "score", "NC", "DAC", "EP", "TTC", "C", "at-fault collisions"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for k, per in cl.items():
        for policy, m in per.items():
            cells = [f"{m[key]:.3f}" for key in SIM_KEYS[:-1]] + [str(m["at_fault_collisions"])]
            lines.append(f"| {k[0]} s model | {policy} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary(rows: dict) -> str:
    """One sentence of the 6 s model against the references at 6 s and against the 3 s model at 3 s."""
    six, three = rows["6 s frames"], rows["3 s frames"]
    long, ctra, cv = (six[k]["l2_6s"] for k in ("6 s model", "CTRA", "constant velocity"))
    near, short = three["6 s model (first 3 s)"]["l2_3s"], three["3 s model"]["l2_3s"]
    others = [f"{v['l2_3s']:.3f} m" for k, v in three.items() if k.startswith("3 s model, earlier run")]
    return (
        f"At 6 s (stp3, full 6 s futures) the 6 s model's L2 is {long:.3f} m, {'above' if long > ctra else 'below'} "
        f"CTRA's {ctra:.3f} m and {'above' if long > cv else 'below'} constant velocity's {cv:.3f} m; at 3 s (full "
        f"3 s futures) its first 6 points are {near:.3f} m, {'above' if near > short else 'below'} the 3 s model's "
        f"{short:.3f} m (the same config and steps, one seed each"
        + (f"; the earlier 3 s run: {', '.join(others)})." if others else ").")
    )


def _cell(row: dict, key: str, digits: int) -> str:
    v = row.get(key)
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def table(rows: dict[str, dict], prefix: str, frames_key: str) -> str:
    """Markdown: one row per planner, L2 and collisions at 1-6 s ("-" past a plan's end), and the frames."""
    head = [
        "planner",
        *(f"L2 {s}s (m)" if s == 1 else f"L2 {s}s" for s in SECONDS),
        *(f"Col. {s}s (%)" if s == 1 else f"Col. {s}s" for s in SECONDS),
        "frames",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        cells = [_cell(r, f"{prefix}l2_{s}s", 3) for s in SECONDS] + [_cell(r, f"{prefix}col_{s}s", 2) for s in SECONDS]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {r[frames_key]} |")
    return "\n".join(lines)


def section(result: dict) -> str:
    s = result["settings"]
    uniad_rows = {
        **{k: v for k, v in result["rows"]["6 s frames"].items() if k != "3 s model"},
        "3 s model": result["rows"]["3 s frames"]["3 s model"],
    }
    uniad_rows = {k: uniad_rows[k] for k in ("constant velocity", "CTRA", "3 s model", "6 s model")}
    timed = [f"{k[0]} s model {v:.1f} min" for k, v in s["train_minutes"].items() if v is not None]
    return "\n".join(
        [
            "## Horizon: the `make train` planner at 3 s and 6 s, open loop (`experiments/horizon.py`)",
            "",
            f"`make train`'s config (experiments/default.py: kbm_asp, D = {s['d_model']}, {s['num_steps']} steps, "
            f"{s['train_scenes']} synthetic training scenes) planning 3 s (6 points, `{s['runs']['3s']}`) and the same "
            f"config planning 6 s (experiments/default_6s.py: data.num_future = 12, the decoder and the KBM rollout "
            f"follow it; `{s['runs']['6s']}`), same steps, same seed (0: model and data), one run each, trained by the "
            f"same code; evaluated on the same {s['val_frames']} validation frames (6 synthetic scenes, stored with 6 "
            "and with 12 future keyframes: the same inputs, the command read at 3 s in both, so the same decisions). "
            "References from the timed past poses: constant velocity (straight) and CTRA (constant turn rate, halved "
            "acceleration; experiments/ego_references.py), rolled out 12 points."
            + (
                f' "earlier run" is `{s["earlier"]}`, `make train`\'s own run of the 3 s config (same seed and data, '
                "trained earlier by this checkout's code then): how far apart two 3 s runs land."
                if s.get("earlier")
                else ""
            ),
            "",
            "stp3 protocol (a frame counts only where its future is valid to the end of the plan), on the frames with a "
            "full 3 s future; the 6 s model's first 6 points:",
            "",
            table(result["rows"]["3 s frames"], "", "stp3_frames"),
            "",
            "stp3 on the frames with a full 6 s future (fewer: a frame less than 6 s before its scene's end has none):",
            "",
            table(result["rows"]["6 s frames"], "", "stp3_frames"),
            "",
            "uniad protocol (every frame; a step past the log's end adds zero to the numerator and stays in the "
            "denominator, so the 4-6 s values of short logs are lowered):",
            "",
            table(uniad_rows, "uniad_", "uniad_frames"),
            "",
            summary(result["rows"]),
            "",
            *(
                [
                    "Closed loop on the 10 nuScenes-mini scenes (agents replayed from the log; `nsjax sim`, scored like "
                    "NAVSIM; pdm's check rolls proposals out 4 s, so it sees a 6 s plan's first 4 s):",
                    "",
                    closed_loop_table(result["closed_loop"]),
                    "",
                ]
                if result.get("closed_loop")
                else []
            ),
            *(
                [f"Training wall time here (2 shared cores, other work beside it: noisy): {', '.join(timed)}."]
                if timed
                else []
            ),
            "Written by `python experiments/horizon.py`.",
        ]
    )


def _name(path: pathlib.Path) -> str:
    return str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=pathlib.Path, default=ROOT / "runs" / "horizon", help="the runs and the evaluations")
    p.add_argument(
        "--earlier",
        type=pathlib.Path,
        default=ROOT / "runs" / "default",
        help="an earlier `make train` run, a second 3 s row where it has a checkpoint",
    )
    p.add_argument("--results", type=pathlib.Path, default=ROOT / "RESULTS.md")
    p.add_argument("--no-results", action="store_true", help="do not write RESULTS.md")
    p.add_argument("--closed-loop", action="store_true", help="also simulate both models on the mini scenes (~2 min)")
    args = p.parse_args(argv)
    runs = {"3s": args.runs / "default-3s", "6s": args.runs / "default-6s"}
    minutes = {k: train_missing(CONFIGS[k], runs[k]) for k in ("3s", "6s")}
    configs = {k: config_lib.load_config(CONFIGS[k]) for k in CONFIGS}
    evals = {k: evaluated(configs[k], runs[k], args.runs / f"eval-{k}") for k in ("3s", "6s")}
    rows = compare(configs, runs, {k: e[1] for k, e in evals.items()}, {k: e[2] for k, e in evals.items()})
    earlier = args.earlier if (args.earlier / "checkpoints").is_dir() else None
    if earlier is not None:
        _, plans, tokens = evaluated(configs["3s"], earlier, args.runs / "eval-earlier")
        samples, want = open_val(runs["3s"])
        if not np.array_equal(tokens, want):
            raise RuntimeError(f"{earlier}: its validation frames are not the 3 s run's")
        rows["3 s frames"][f"3 s model, earlier run ({_name(earlier)})"] = scored(configs["3s"], samples, plans)
    c = configs["6s"]
    result = {
        "settings": {
            "d_model": int(c.model.d_model),
            "num_steps": int(c.train.num_steps),
            "train_scenes": int(c.inputs.train_scenes),
            "val_frames": int(len(evals["6s"][2])),
            "runs": {k: _name(v) for k, v in runs.items()},
            "earlier": None if earlier is None else _name(earlier),
            "train_minutes": minutes,
            "checkpoint_step": {k: e[0]["provenance"]["checkpoint_step"] for k, e in evals.items()},
        },
        "rows": rows,
        "closed_loop": closed_loop(runs, args.runs) if args.closed_loop else None,
    }
    out = io.write_text(args.runs / "horizon.json", json.dumps(result, indent=1) + "\n")
    text = section(result)
    print(text)
    if not args.no_results:
        io.write_section(args.results, BEGIN, END, text)
        print(f"horizon: wrote {out} and the section in {args.results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
