"""The planners of experiments/ego.py on the 10 real nuScenes-mini scenes, zero-shot (RESULTS.md section "ego-mini").

    python experiments/ego_mini.py --runs runs/ego-ablation --data runs/ego-data

Evaluates every RUNS/<variant>-s<seed> checkpoint (trained by
experiments/ego_references.py --train on the ego train split) on the
ScenarioNet conversion of nuScenes-mini (404 keyframes, real agents and
lanes; converted into STORES and its decisions precomputed on first use),
beside constant velocity, CTRA and the ridge regression of
experiments/ego_references.py (fitted on DATA/train/store). The planners were
trained on ego-only stores (no agent or map tokens), so they are run two ways:
  ego inputs     the network sees what it was trained on (ego history and
                 command; the mini agents and lanes are withheld from it), the
                 ASP decision is the engine's on the full mini scene;
  all inputs     agents and lanes enter through encoders that never saw
                 training data (the protocol of RESULTS.md section 3).
Collisions are against the real future GT boxes either way. Two tables: all
10 scenes, and the 4 that are nuScenes val scenes (no part of them is in
the ego train split). Writes OUT (default RUNS/ego_mini.json) and the
tables between the ego-mini markers of RESULTS.md (`--results`).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import jax
import ml_collections
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT))

import ablation  # noqa: E402
import ego_references as refs  # noqa: E402

from nsjax import configs, io  # noqa: E402
from nsjax.runtime import host_memory  # noqa: E402
from nsjax.data import store as store_lib  # noqa: E402
from nsjax.evaluate import scoring  # noqa: E402
from nsjax.workdir import checkpoint  # noqa: E402

BEGIN, END = "<!-- ego-mini:begin -->", "<!-- ego-mini:end -->"
KEYS = ablation.COMPACT_KEYS


def ego_inputs_only(samples):
    """`samples` with zero agents and zero map polylines (axis 1 of those leaves cut to size 0), as in the ego stores."""
    cut = lambda tree: jax.tree.map(lambda x: np.asarray(x)[:, :0], tree)
    return samples.replace(agents=cut(samples.agents), map=cut(samples.map))


def run_config(workdir: pathlib.Path) -> ml_collections.ConfigDict:
    """The config a run trained with (WORKDIR/config.json, written by `nsjax train`)."""
    path = workdir / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no config.json (not an nsjax train workdir)")
    return ml_collections.ConfigDict(json.loads(path.read_text()))


def plans(workdir: pathlib.Path, samples, decisions) -> tuple[dict, int]:
    """({view: (N, T, 2) chosen plans}, checkpoint step) of the run's latest checkpoint, ego-input and all-input views."""
    config = run_config(workdir)
    model, step = checkpoint.load_planner(config, workdir)
    bs = int(config.eval.batch_size)
    out = {"ego inputs": scoring.plan_all(model, ego_inputs_only(samples), decisions, batch_size=bs)[0]["chosen"],
           "all inputs": scoring.plan_all(model, samples, decisions, batch_size=bs)[0]["chosen"]}  # fmt: skip
    return out, step


def rows_for(config, samples, preds: dict, keep) -> dict:
    """{name: [metrics per seed]} on the frames `keep`."""
    return {name: [ablation.score_subset(config, samples, p, keep) for p in per] for name, per in preds.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--runs", type=pathlib.Path, default=ROOT / "runs" / "ego-ablation", help="RUNS/<variant>-s<seed> workdirs"
    )
    ap.add_argument(
        "--data", type=pathlib.Path, default=ROOT / "runs" / "ego-data", help="DATA/train/store for the ridge fit"
    )
    ap.add_argument("--variants", default="kbm_asp,kbm,regression,kbm_asp_no_kinematics")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument(
        "--stores", type=pathlib.Path, default=ROOT / "runs" / "ego-mini-stores", help="mini store + decisions"
    )
    ap.add_argument("--shared", type=pathlib.Path, default=pathlib.Path("../shared/data"))
    ap.add_argument("--out", type=pathlib.Path, default=None, help="results JSON (default RUNS/ego_mini.json)")
    ap.add_argument("--results", type=pathlib.Path, default=ROOT / "RESULTS.md")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    variants = [v for v in args.variants.split(",") if v]
    base = configs.default()
    _, _, mini_store, mini_dec = ablation.prepare_data(base, {}, stores=args.stores, shared=args.shared, parts=["mini"],
                                                       transfer=())["mini"]  # fmt: skip
    s = store_lib.open_store(mini_store)
    samples = s.samples(np.arange(len(s)))
    decisions = scoring.load_decisions(s.tokens, mini_dec)
    mini, train = refs.load(mini_store), refs.load(args.data / "train" / "store")
    preds = {"constant velocity, second order, real gaps": [refs.straight(mini["speed"])],
             "CTRA, acceleration halved": [refs.ctra(mini)],
             "ridge regression per command (ego train split)": [refs.ridge(train, mini)]}  # fmt: skip
    steps = {}
    for variant in variants:
        per = {}
        for seed in seeds:
            wd = refs.run_dir(args.runs, variant, seed)
            if not (wd / "eval" / "metrics.json").is_file():
                continue
            out, steps[f"{variant}-s{seed}"] = plans(wd, samples, decisions)
            for view, p in out.items():
                per.setdefault(view, []).append(p)
            print(f"ego_mini: planned {wd} (step {steps[f'{variant}-s{seed}']})", flush=True)
        for view, p in per.items():
            preds[f"{variant}, {view}"] = p
    unseen = ~np.isin(np.asarray(s.scene_tokens, str), sorted(ablation.ego_train_scene_tokens(args.shared)))
    tables = {
        "all": rows_for(base, samples, preds, np.ones(len(s), bool)),
        "unseen": rows_for(base, samples, preds, unseen),
    }
    result = {"tables": tables, "checkpoint_steps": steps, "store": str(mini_store), "decisions": str(mini_dec),
              "frames": len(s), "unseen_scenes": int(len(np.unique(np.asarray(s.scene_tokens, str)[unseen])))}  # fmt: skip
    out_path = args.out or args.runs / "ego_mini.json"
    io.write_text(out_path, json.dumps(result, indent=1, default=str) + "\n")
    text = (f"All 10 scenes:\n\n{ablation.compact_table(tables['all'])}\n\n"
            f"The {result['unseen_scenes']} scenes that are nuScenes val scenes (none of their frames in the ego train split):\n\n"
            f"{ablation.compact_table(tables['unseen'])}\n\n"
            f"Trained planners: the seeds of {args.seeds} that have a run (their count in brackets), mean ± sample std (ddof 1); checkpoint steps "
            f"{sorted(set(steps.values()))}; written by experiments/ego_mini.py.")  # fmt: skip
    refs.write_results_md(args.results, text, begin=BEGIN, end=END)
    print(text)
    print(f"ego_mini: wrote {out_path} and the tables in {args.results}")
    return 0


if __name__ == "__main__":
    host_memory.reexec_with_huge_pages()  # once, before anything starts (nsjax/runtime/host_memory.py)
    raise SystemExit(main())
