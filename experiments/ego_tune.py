"""Choosing experiments/ego.py's training settings on held-out TRAIN scenes (RESULTS.md section "ego", tuning).

    python experiments/ego_tune.py --data runs/ego-tune --candidates as_committed,no_dropout

The validation split is never read here. The train split's scenes are split
by scene token (a fixed permutation, seed 0): HOLDOUT scenes (default 100)
are held out, the rest train. Each candidate (name -> config overrides on
experiments/ego.py, the `kbm_asp` variant, seed 0) is trained on the rest
and scored on the held-out scenes with the L2 columns of
experiments/ego_references.py (all frames with a full future, >= 1 past
pose, frame 0), beside the physics and ridge references computed on the same
split. Writes experiments/ego_tune_results.json (every candidate scored so far
on this split: invocations add to it) and the table between the ego-tune
markers of RESULTS.md (`--results`), and prints what it wrote.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT))

import ego_references as refs  # noqa: E402

from nsjax import configs, io  # noqa: E402
from nsjax.runtime import host_memory  # noqa: E402
from nsjax.data import ego_trajectories, store as store_lib  # noqa: E402
from nsjax.workdir import inputs as inputs_lib  # noqa: E402

BEGIN, END = "<!-- ego-tune:begin -->", "<!-- ego-tune:end -->"
HOLDOUT_SEED = 0
# name -> overrides on experiments/ego.py (kbm_asp), each at the same compute (a run takes ~10 min on the loaded
# 2 cores, so only a few fit). The ones tried, in order: RESULTS.md section (2) says what each gave.
# Six modes per command and the per-coordinate L1 trajectory loss: experiments/ego.py before this table's choice.
_BEFORE = ["model.modes_per_command=6", "loss.trajectory_norm=l1"]
_ONE_MODE = ["model.modes_per_command=1", "loss.trajectory_norm=l1"]
CANDIDATES = {
    "as_committed": _BEFORE,  # the name it was scored under: experiments/ego.py as committed then
    "no_dropout": _BEFORE + ["model.dropout=0.0"],
    "dropout_0.2": _BEFORE + ["model.dropout=0.2"],
    # One mode per command: the scorer's pick is then the command's conditional mean, what L2 rewards on
    # frames that have no agents or map to tell modes apart.
    "one_mode": _ONE_MODE,
    # Half of each batch mirrored left-right (nsjax.data.augment): a left turn teaches the right one.
    "mirror": _BEFORE + ["train.mirror_probability=0.5"],
    # On top of one_mode (the first candidate that beat as_committed): the trajectory loss in the metric's own
    # norm (per-step Euclidean distance), 1.5x the steps, twice the width. The first is experiments/ego.py now.
    "one_mode_l2_norm": ["model.modes_per_command=1", "loss.trajectory_norm=l2"],
    "one_mode_9000_steps": _ONE_MODE + ["train.num_steps=9000"],
    "one_mode_d128": _ONE_MODE + ["model.d_model=128"],
}
# Every candidate scored so far, accumulated across invocations (a run takes ~10 min, so they are run a few at a time).
RESULTS_JSON = ROOT / "experiments" / "ego_tune_results.json"


def split_train_json(ego_dir: pathlib.Path, out: pathlib.Path, holdout: int) -> pathlib.Path:
    """out/ego_trajectories_{train,val}.json: the train split's scenes minus / only `holdout` of them (by scene token)."""
    out.mkdir(parents=True, exist_ok=True)
    if all((out / f"ego_trajectories_{s}.json").is_file() for s in ("train", "val")):
        return out
    data = ego_trajectories.load_json(ego_trajectories.default_file(ego_dir, "train"))
    tokens = sorted(str(e["scene_token"]) for lst in data["scenes"].values() for e in lst)
    if not 0 < holdout < len(tokens):
        raise ValueError(
            f"--holdout {holdout}: must be between 1 and {len(tokens) - 1} (the train split has {len(tokens)} scenes)"
        )
    held = set(np.asarray(tokens)[np.random.default_rng(HOLDOUT_SEED).permutation(len(tokens))[:holdout]])
    for split, keep in (("train", lambda t: t not in held), ("val", lambda t: t in held)):
        scenes = {m: [e for e in lst if keep(str(e["scene_token"]))] for m, lst in data["scenes"].items()}
        n = sum(len(v) for v in scenes.values())
        body = {"split": f"train-{split}-holdout{holdout}", "num_scenes": n, "scenes": scenes}
        io.write_text(out / f"ego_trajectories_{split}.json", json.dumps(body))
        print(f"ego_tune: wrote {out / f'ego_trajectories_{split}.json'} ({n} train-split scenes)")
    return out


def merge_earlier(result: dict, holdout: int) -> dict:
    """result with the candidates of RESULTS_JSON that this invocation did not score (same held-out split only)."""
    if not RESULTS_JSON.is_file():
        return result
    earlier = json.loads(RESULTS_JSON.read_text())
    if earlier.get("holdout") != holdout or earlier.get("frames") != result["frames"]:
        print(
            f"ego_tune: {RESULTS_JSON} holds another split (holdout {earlier.get('holdout')}); its candidates are dropped"
        )
        return result
    merged = {k: v for k, v in earlier["candidates"].items() if k in CANDIDATES and k not in result["candidates"]}
    merged.update(result["candidates"])
    return {**result, "candidates": merged, "overrides": {k: CANDIDATES[k] for k in merged}}


def _seed0(candidate: dict) -> dict:
    """A candidate's seed-0 row (its key is a str once read back from the JSON)."""
    return next(iter(candidate["seeds"].values()))


def table(result: dict) -> str:
    cols = ("l2_1s", "l2_2s", "l2_3s", "l2_avg", "l2_avg_past", "l2_avg_first")
    head = ("| predictor (held-out train scenes) | L2 1s (m) | L2 2s | L2 3s | L2 Avg. | L2 Avg., >= 1 past pose | "
            "L2 Avg., frame 0 | overrides on experiments/ego.py | train + eval (s) |\n|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    names = {"cv": "constant velocity, second order, real gaps", "ctra": "CTRA, acceleration halved",
             "ridge": "ridge regression per command (fit on the other train scenes)"}  # fmt: skip
    rows = [f"| {names[k]} | " + " | ".join(f"{r[c]:.3f}" for c in cols) + " | - | - |"
            for k, r in result["references"].items() if k in names]  # fmt: skip
    for k, r in result["candidates"].items():
        row = _seed0(r)
        wall = f"{row['wall_seconds']:.0f}" if "wall_seconds" in row else "-"
        earlier = " (earlier session)" if "transcribed_from" in row else ""
        rows.append(f"| kbm_asp `{k}` (seed 0){earlier} | " + " | ".join(f"{row[c]:.3f}" for c in cols)
                    + f" | {' '.join(CANDIDATES[k]) or '(none)'} | {wall} |")  # fmt: skip
    f = result["frames"]
    note = (f"\n\nHeld out: {result['holdout']} of the {f['train_scenes'] + result['holdout']} train-split scenes "
            f"(scene tokens, permutation seed {HOLDOUT_SEED}); trained on the other {f['train_scenes']} scenes ({f['train']} frames), "
            f"scored on {f['evaluated']} held-out frames with a full 3 s future ({f['no_past']} of them frame 0). "
            "Written by experiments/ego_tune.py; the validation split is not read."
            + (" Rows marked 'earlier session' were scored by this script at d083152 and are carried over from its table "
               "(3 decimals; their runs are not on this machine)." if any("transcribed_from" in _seed0(r) for r in result["candidates"].values())
               else ""))  # fmt: skip
    return head + "\n" + "\n".join(rows) + note


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--data", type=pathlib.Path, default=ROOT / "runs" / "ego-tune", help="holdout JSON, stores and runs go here"
    )
    ap.add_argument("--holdout", type=int, default=100, help="train-split scenes held out for scoring")
    ap.add_argument("--candidates", default=",".join(CANDIDATES), help=f"of {', '.join(CANDIDATES)}")
    ap.add_argument("--no-train", action="store_true", help="only score the candidate runs that exist")
    ap.add_argument("--ego-dir", default="../shared/data/nuscenes-ego-trajectories")
    ap.add_argument(
        "--results", type=pathlib.Path, default=ROOT / "RESULTS.md", help="markdown file to write the table into"
    )
    args = ap.parse_args(argv)
    names = [c for c in args.candidates.split(",") if c]
    unknown = set(names) - set(CANDIDATES)
    if unknown:
        ap.error(f"unknown candidates {sorted(unknown)}; known: {sorted(CANDIDATES)}")
    json_dir = split_train_json(pathlib.Path(args.ego_dir), args.data / "json", args.holdout)
    config = configs.default()
    config.inputs.ego_dir = str(json_dir)
    data = args.data / "data"
    for split in ("train", "val"):
        if not (data / split / "store" / store_lib.MANIFEST_FILE).is_file():
            inputs_lib.ego_store(config, split, data / split / "store")
    runs = args.data / "runs"
    if not args.no_train:
        refs.train_missing(
            runs,
            data,
            [0],
            names,
            [f"inputs.ego_dir={json_dir}"],
            overrides={k: refs.VARIANTS["kbm_asp"] + CANDIDATES[k] for k in names},
        )
    t0 = time.perf_counter()
    train, held = refs.load(data / "train" / "store"), refs.load(data / "val" / "store")
    result = {
        "holdout": args.holdout,
        "frames": {
            "train": len(train["full"]),
            "train_scenes": len(set(t.rsplit("-", 1)[0] for t in train["tokens"])),
            "evaluated": int(held["full"].sum()),
            "no_past": int((held["full"] & ~held["has_past"]).sum()),
        },  # fmt: skip
        "references": refs.references(train, held, config),
        "candidates": refs.trained(runs, held, [0], names),
        "overrides": {k: CANDIDATES[k] for k in names},
        "seconds": round(time.perf_counter() - t0, 1),
    }
    result = merge_earlier(result, args.holdout)
    out = RESULTS_JSON
    io.write_text(out, json.dumps(result, indent=1) + "\n")
    text = table(result)
    refs.write_results_md(args.results, text, begin=BEGIN, end=END)
    print(text)
    print(f"ego_tune: wrote {out} and the table in {args.results}")
    return 0


if __name__ == "__main__":
    host_memory.reexec_with_huge_pages()  # once, before anything starts (nsjax/runtime/host_memory.py)
    raise SystemExit(main())
