"""The ablation study of RESULTS.md: constant velocity, baseline, KBM only, KBM + ASP, over several seeds.

    python experiments/ablation.py --budget small --out runs/ablation        # the RESULTS.md run (~45 min on 2 shared cores)
    python experiments/ablation.py --budget tiny --out runs/ablation-tiny    # a minute-scale check

Three settings (each variant trained with seeds `--seeds`; mean and sample
std over seeds are reported):
  synthetic  train on synthetic scenes of data seed 0, test on a held-out
             set generated with data seed 20000 (other scenes, other seeds);
  ego        the real nuScenes ego trajectories: train on the 28,130 train
             keyframes, test on the 6,019 validation keyframes (no agents:
             L2 and TPC; collisions are 0 by construction);
  mini       the 10 real nuScenes-mini scenes (real agents and lanes, 404
             keyframes): zero-shot transfer of the models trained in the two
             settings above, evaluated on all 10 scenes (too few scenes to
             train on). No mini frame is trained on with its agents, but 6 of
             the 10 scenes are nuScenes train scenes whose ego trajectories the
             ego setting trains on: the table `mini_unseen` repeats the
             evaluation on the other 4 (nuScenes val) scenes only.
Stores are converted from `--shared` (default ../shared/data) into
`--stores` on first use and their decisions precomputed (template
extractor). Writes OUT/results.json (every seed's metrics, the summaries,
timings, the machine) and OUT/tables.md, and prints the tables.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

import numpy as np

from ablation_config import BUDGETS, VARIANTS, budget_config  # noqa: E402  (experiments/, beside this file)
from nsjax import io
from nsjax.runtime import host_memory

SYNTH_TEST_SEED = 20_000  # data seed of the held-out synthetic test set (training data uses seed 0)
TABLE_KEYS = (
    "l2_1s",
    "l2_2s",
    "l2_3s",
    "l2_avg",
    "col_1s",
    "col_2s",
    "col_3s",
    "col_avg",
    "tpc_1s",
    "tpc_2s",
    "tpc_3s",
    "tpc_avg",
    "tpc_scene_avg",
)


# --- data -------------------------------------------------------------------------------------


def _decisions(config, store_dir: pathlib.Path) -> pathlib.Path:
    from nsjax.data import decisions as dstore
    from nsjax.reasoning import precompute

    out = store_dir.with_name(store_dir.name + "-decisions")
    if not (out / dstore.DECISIONS_FILE).is_file():
        precompute.precompute(
            store_dir, out, config=config.reasoning, extractor=config.inputs.extractor, progress=False
        )
    return out


def _real_store(config, stores: pathlib.Path, name: str, source: str, input_path, split: str | None) -> pathlib.Path:
    from nsjax.data import convert, store as store_lib

    out = stores / name
    try:
        store_lib.open_store(out)
    except Exception:  # not there or incomplete: (re)convert, resumably
        data = config.data.copy_and_resolve_references()
        if split:
            data.split = split
        convert.convert_source(source, out, config=data, input_path=input_path, progress=False)
    return out


def prepare_data(
    config, budget: dict, *, stores: pathlib.Path, shared: pathlib.Path, parts, transfer=("synthetic", "ego")
) -> dict:
    """{setting: (train_store, train_decisions, test_store, test_decisions)}, converting what is missing."""
    from nsjax.data import convert

    stores.mkdir(parents=True, exist_ok=True)
    data: dict = {}
    if "synthetic" in parts or ("mini" in parts and "synthetic" in transfer):
        tag = f"synth-{budget['synth_train']}x{budget['seconds']:g}s"
        train = convert.synthetic_store(
            stores / f"{tag}-train-s0",
            num_scenes=budget["synth_train"],
            seed=0,
            seconds=budget["seconds"],
            config=config.data,
            progress=False,
        )
        test = convert.synthetic_store(
            stores / f"synth-{budget['synth_test']}x{budget['seconds']:g}s-test-s{SYNTH_TEST_SEED}",
            num_scenes=budget["synth_test"],
            seed=SYNTH_TEST_SEED,
            seconds=budget["seconds"],
            config=config.data,
            progress=False,
        )
        data["synthetic"] = (train, _decisions(config, train), test, _decisions(config, test))
    if "ego" in parts or ("mini" in parts and "ego" in transfer):
        ego = shared / "nuscenes-ego-trajectories"
        train = _real_store(config, stores, "ego-train", "ego-trajectories", ego, "train")
        test = _real_store(config, stores, "ego-val", "ego-trajectories", ego, "val")
        data["ego"] = (train, _decisions(config, train), test, _decisions(config, test))
    if "mini" in parts:
        mini = _real_store(config, stores, "sn-mini", "scenarionet", shared / "nuscenes-mini-scenarionet", None)
        data["mini"] = (None, None, mini, _decisions(config, mini))
    return data


# --- runs -------------------------------------------------------------------------------------


def constant_velocity(samples, *, dt: float, horizon: int) -> np.ndarray:
    """(N, T, 2) m: straight ahead at v0, the KBM's initial speed estimated from the ego history."""
    from nsjax.model import initial_speed

    v0 = np.asarray(initial_speed(samples, use_ego_status=False))  # real keyframe gaps (Trajectory.time)
    t = dt * np.arange(1, horizon + 1)
    return np.stack([v0[:, None] * t[None], np.zeros((len(v0), horizon))], axis=-1)


def run_config(base, variant: str, seed: int, train_store, train_decisions, test_store, test_decisions):
    c = base.copy_and_resolve_references()
    c.model.use_kbm, c.model.use_asp = VARIANTS[variant]
    c.seed = seed
    c.inputs.source = "store"
    c.inputs.train_store, c.inputs.train_decisions = str(train_store), str(train_decisions)
    c.inputs.val_store, c.inputs.val_decisions = str(test_store), str(test_decisions)
    return c


def train_variant(config, workdir: pathlib.Path) -> dict:
    from nsjax.train import loop

    t0 = time.perf_counter()
    result = loop.train(config, workdir, progress=False)
    return {"step": result.step, "seconds": time.perf_counter() - t0, "final_loss": result.metrics.get("loss")}


def feasible_fraction(feasibility: dict) -> float:
    """Share of plans within every kinematic limit, from `metrics.kinematic_feasibility`'s result."""
    return 1.0 - feasibility["share_infeasible"]


def evaluate_on(config, workdir, store, decisions, out_dir) -> dict:
    from nsjax.evaluate import run as run_lib

    r = run_lib.evaluate_store(
        config,
        workdir,
        store_dir=store,
        decisions_dir=decisions,
        out_dir=out_dir,
        split=pathlib.Path(store).name,
        verbose=False,
    )
    keep = {k: r[k] for k in TABLE_KEYS if k in r}
    keep["feasible_fraction"] = feasible_fraction(r["feasibility"])
    keep["throughput"] = r["throughput"]
    keep["frames"] = r["provenance"]["stp3"]["samples_evaluated"]
    return keep


def evaluate_cv(config, store) -> dict:
    from nsjax.data import store as store_lib
    from nsjax.evaluate import run as run_lib

    s = store_lib.open_store(store)
    samples = s.samples(np.arange(len(s)))
    pred = constant_velocity(samples, dt=config.data.dt, horizon=int(config.model.horizon))
    r = run_lib.score(config, samples, pred)
    keep = {k: r[k] for k in TABLE_KEYS if k in r}
    keep["frames"] = r["_provenance"]["stp3"]["samples_evaluated"]
    return keep


def ego_train_scene_tokens(shared: pathlib.Path) -> set[str]:
    """Scene tokens of the 700 nuScenes train scenes (the ego setting's training data)."""
    from nsjax.data import ego_trajectories

    path = ego_trajectories.default_file(shared / "nuscenes-ego-trajectories", "train")
    return {e["scene_token"] for entries in ego_trajectories.load_json(path)["scenes"].values() for e in entries}


def score_subset(config, samples, pred, keep) -> dict:
    """TABLE_KEYS of plans `pred` (N, T, 2) on the frames `keep` (N,) bool of `samples` (scenes stay contiguous)."""
    import jax

    from nsjax.evaluate import run as run_lib

    idx = np.flatnonzero(keep)
    r = run_lib.score(config, jax.tree.map(lambda x: np.asarray(x)[idx], samples), np.asarray(pred)[idx])
    out = {k: r[k] for k in TABLE_KEYS if k in r}
    out["frames"] = r["_provenance"]["stp3"]["samples_evaluated"]
    return out


def mini_unseen_table(base, results: dict, data: dict, out: pathlib.Path, shared: pathlib.Path, seeds) -> dict | None:
    """The mini scenes whose ego trajectories are not in the ego setting's training split (nuScenes val scenes)."""
    from nsjax.data import store as store_lib

    if "mini" not in data:
        return None
    mini_dir = data["mini"][2]
    s = store_lib.open_store(mini_dir)
    keep = ~np.isin(np.asarray(s.scene_tokens, str), sorted(ego_train_scene_tokens(shared)))
    if not keep.any():
        return None
    samples = s.samples(np.arange(len(s)))
    table = {
        "cv": [
            score_subset(
                base, samples, constant_velocity(samples, dt=base.data.dt, horizon=int(base.model.horizon)), keep
            )
        ]
    }
    for setting in ("synthetic", "ego"):
        runs = results.get("runs", {}).get(setting, {})
        for variant in VARIANTS:
            rows = []
            for seed in seeds:
                path = out / setting / variant / f"seed{seed}" / "eval-mini" / "predictions.npz"
                if f"{variant}/seed{seed}" in runs and path.is_file():
                    rows.append(score_subset(base, samples, np.load(path)["chosen"], keep))
            if rows:
                table[f"{variant} (from {setting})"] = rows
    n_scenes = len(np.unique(np.asarray(s.scene_tokens, str)[keep]))
    results["mini_unseen_scenes"] = n_scenes
    return table


# --- tables -----------------------------------------------------------------------------------


def _fmt(vals) -> str:
    v = np.asarray([np.nan if x is None else x for x in vals], float)
    if not np.isfinite(v).all():
        return "n/a"
    return f"{v.mean():.3f}" if len(v) == 1 else f"{v.mean():.3f} ± {v.std(ddof=1):.3f}"


def markdown_table(rows: dict, keys=TABLE_KEYS) -> str:
    """rows: {variant: [metrics per seed]} -> a markdown table of mean ± sample std over seeds."""
    head = "| variant (seeds) | " + " | ".join(keys) + " |"
    lines = [head, "|" + "---|" * (len(keys) + 1)]
    for name, runs in rows.items():
        lines.append(f"| {name} ({len(runs)}) | " + " | ".join(_fmt([r.get(k) for r in runs]) for k in keys) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--budget", choices=sorted(BUDGETS), default="small")
    p.add_argument("--out", default="runs/ablation")
    p.add_argument("--stores", default="runs/stores", help="where converted stores live (created on first use)")
    p.add_argument("--shared", default="../shared/data", help="the real data folder")
    p.add_argument("--parts", default="synthetic,ego,mini")
    p.add_argument("--seeds", help="comma-separated training seeds (default: the budget's)")
    p.add_argument("--steps", type=int, help="override the budget's training steps")
    p.add_argument(
        "--transfer-from",
        default="synthetic,ego",
        help="settings whose models the mini part evaluates (each is trained when mini is in --parts)",
    )
    p.add_argument(
        "--report",
        action="store_true",
        help="only rewrite RESULTS.md's section of --budget from experiments/results/ablation-BUDGET.json",
    )
    p.add_argument("--no-results-md", action="store_true", help="leave RESULTS.md and experiments/results/ alone")
    p.add_argument(
        "--jax-cache",
        default="runs/jax-cache",
        help="persistent compilation cache: every seed of a variant compiles the same programs ('' = off)",
    )
    args = p.parse_args(argv)
    if args.report:
        write_results_md(args.budget, json.loads(results_json(args.budget).read_text()))
        return 0
    if args.jax_cache:
        import jax

        jax.config.update("jax_compilation_cache_dir", args.jax_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

    budget = dict(BUDGETS[args.budget])
    if args.seeds:
        budget["seeds"] = tuple(int(s) for s in args.seeds.split(","))
    if args.steps:
        budget["steps"] = args.steps
    parts = [x for x in args.parts.split(",") if x]
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = budget_config(budget)
    t_start = time.perf_counter()
    transfer = [x for x in args.transfer_from.split(",") if x]
    data = prepare_data(
        base, budget, stores=pathlib.Path(args.stores), shared=pathlib.Path(args.shared), parts=parts, transfer=transfer
    )
    print(
        f"ablation: data ready in {time.perf_counter() - t_start:.0f} s: "
        + ", ".join(f"{k}: test {v[2]}" for k, v in data.items()),
        flush=True,
    )
    results_path = out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    results.update(
        {
            "budget": {k: list(v) if isinstance(v, tuple) else v for k, v in budget.items()},
            "budget_name": args.budget,
            "machine": {
                "platform": platform.platform(),
                "processor": platform.processor() or platform.machine(),
                "cpus": os.cpu_count(),
                "python": sys.version.split()[0],
            },
        }
    )
    tables = results.setdefault("tables", {})

    def save():
        results["elapsed_s"] = time.perf_counter() - t_start
        io.write_text(results_path, json.dumps(results, indent=1, default=str) + "\n")

    trained = [s for s in ("synthetic", "ego") if s in parts or ("mini" in parts and s in transfer)]
    for setting in trained:
        train_store, train_dec, test_store, test_dec = data[setting]
        table = tables.setdefault(setting, {})
        if setting in parts:
            table["cv"] = [evaluate_cv(base, test_store)]
        # Seeds outermost: an interrupted run still has every variant for the seeds it finished.
        for seed in budget["seeds"]:
            for variant in VARIANTS:
                key = f"{variant}/seed{seed}"
                wd = out / setting / variant / f"seed{seed}"
                if key in results.setdefault("runs", {}).get(setting, {}):
                    continue  # resumed: already trained and evaluated
                c = run_config(base, variant, seed, train_store, train_dec, test_store, test_dec)
                info = train_variant(c, wd)
                if setting in parts:
                    info["test"] = evaluate_on(c, wd, test_store, test_dec, wd / "eval-test")
                if "mini" in parts:
                    info["mini"] = evaluate_on(c, wd, data["mini"][2], data["mini"][3], wd / "eval-mini")
                results["runs"].setdefault(setting, {})[key] = info
                print(f"ablation: {setting} {key}: trained {info['seconds']:.0f} s, loss {info['final_loss']:.3f}"
                      + (f", test L2 avg {info['test']['l2_avg']:.3f} m" if "test" in info else "")
                      + (f", mini L2 avg {info['mini']['l2_avg']:.3f} m col avg {info['mini']['col_avg']:.3f} %" if "mini" in info else ""),
                      flush=True)  # fmt: skip
                save()
        runs = results["runs"][setting]
        if setting in parts:
            for variant in VARIANTS:
                table[variant] = [runs[f"{variant}/seed{s}"]["test"] for s in budget["seeds"]]
        if "mini" in parts:
            mini = tables.setdefault("mini", {})
            mini.setdefault("cv", [evaluate_cv(base, data["mini"][2])])
            for variant in VARIANTS:
                mini[f"{variant} (from {setting})"] = [runs[f"{variant}/seed{s}"]["mini"] for s in budget["seeds"]]
        save()
        _write_tables(out, args.budget, results, t_start)  # partial tables after every setting

    unseen = mini_unseen_table(base, results, data, out, pathlib.Path(args.shared), budget["seeds"])
    if unseen is not None:
        tables["mini_unseen"] = unseen
    md = _write_tables(out, args.budget, results, t_start)
    save()
    print(md)
    print(f"ablation: wrote {results_path} and {out / 'tables.md'}")
    if not args.no_results_md:
        committed = {k: results[k] for k in ("budget", "budget_name", "machine", "elapsed_s", "tables") if k in results}
        committed.update(commit=_git_commit(), date=time.strftime("%Y-%m-%d"), parts=parts, transfer_from=transfer)
        io.write_text(results_json(args.budget), json.dumps(committed, indent=1, default=str) + "\n")
        print(f"ablation: wrote {results_json(args.budget)}")
        write_results_md(args.budget, committed)
    return 0


RESULTS_MD = pathlib.Path(__file__).resolve().parents[1] / "RESULTS.md"
SETTING_TITLES = {
    "synthetic": "Held-out synthetic test set (trained on synthetic scenes)",
    "ego": "Real nuScenes ego-trajectory validation split (trained on the ego train split)",
    "mini": "The 10 real nuScenes-mini scenes, zero-shot (models of the settings named in each row)",
    "mini_unseen": "The 4 nuScenes-mini scenes outside the ego train split (nuScenes val: 0103, 0553, 0796, 0916)",
}


def results_json(budget: str) -> pathlib.Path:
    return pathlib.Path(__file__).resolve().parent / "results" / f"ablation-{budget}.json"


def _git_commit() -> str:
    import subprocess

    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=RESULTS_MD.parent)
    return out.stdout.strip() or "unknown"


def results_markdown(budget: str, results: dict) -> str:
    """The tables of one budget's run, as RESULTS.md carries them (every number from `results`)."""
    b = results["budget"]
    lines = [
        f"Budget `{budget}` (`experiments/ablation_config.py`): {b['steps']} steps of batch {b['batch']}, d_model "
        f"{b['d_model']}, {b['heads']} heads; synthetic setting {b['synth_train']} train / {b['synth_test']} test scenes of "
        f"{b['seconds']:g} s; seeds {', '.join(map(str, b['seeds']))} (mean ± sample std, ddof 1). Commit "
        f"{results.get('commit', '?')}, {results.get('date', '?')}, {results.get('elapsed_s', 0):.0f} s on "
        f"{results['machine']['cpus']} CPUs. Written by `experiments/ablation.py` from "
        f"`experiments/results/ablation-{budget}.json`.",
        "",
    ]
    tables = results.get("tables", {})
    for setting in [*[k for k in SETTING_TITLES if k in tables], *[k for k in tables if k not in SETTING_TITLES]]:
        lines += [f"**{SETTING_TITLES.get(setting, setting)}**", "", compact_table(tables[setting]), ""]
    return "\n".join(lines).rstrip("\n")


def write_results_md(budget: str, results: dict) -> None:
    begin, end = (
        f"<!-- ablation-{budget}:begin (written by experiments/ablation.py) -->",
        f"<!-- ablation-{budget}:end -->",
    )
    io.write_section(RESULTS_MD, begin, end, results_markdown(budget, results))
    print(f"ablation: wrote {RESULTS_MD} (between {begin!r} and {end!r})")


COMPACT_KEYS = (
    "l2_1s",
    "l2_2s",
    "l2_3s",
    "l2_avg",
    "col_1s",
    "col_2s",
    "col_3s",
    "col_avg",
    "tpc_avg",
    "tpc_scene_avg",
)
COMPACT_HEAD = (
    "L2 1s (m)",
    "L2 2s",
    "L2 3s",
    "L2 Avg.",
    "Col. 1s (%)",
    "Col. 2s",
    "Col. 3s",
    "Col. Avg.",
    "TPC Avg. (m, momad)",
    "TPC Avg. (m, scene)",
)


def compact_table(rows: dict) -> str:
    """The paper's Table 1 columns, mean ± sample std over seeds, with the evaluated frame count."""
    lines = ["| variant (seeds) | " + " | ".join(COMPACT_HEAD) + " | frames |", "|" + "---|" * (len(COMPACT_HEAD) + 2)]
    for name, runs in rows.items():
        frames = sorted({r.get("frames") for r in runs})
        lines.append(
            f"| {name} ({len(runs)}) | "
            + " | ".join(_fmt([r.get(k) for r in runs]) for k in COMPACT_KEYS)
            + f" | {', '.join(map(str, frames))} |"
        )
    return "\n".join(lines)


def _write_tables(out: pathlib.Path, budget_name: str, results: dict, t_start: float) -> str:
    md = [
        f"Budget `{budget_name}`: {json.dumps(results['budget'])}; elapsed {time.perf_counter() - t_start:.0f} s "
        "(this invocation).\n"
    ]
    for setting, table in results.get("tables", {}).items():
        md += [
            f"### {setting}\n",
            compact_table(table),
            "",
            "<details><summary>every column</summary>\n",
            markdown_table(table),
            "\n</details>\n",
        ]
    io.write_text(out / "tables.md", "\n".join(md) + "\n")
    return "\n".join(md)


if __name__ == "__main__":
    host_memory.reexec_with_huge_pages()  # once, before anything starts (nsjax/runtime/host_memory.py)
    sys.exit(main())
