"""Closed-loop table of RESULTS.md (between its closed-loop markers): the reference policies (pdm-closed among
them) and the trained planners (direct regression, KBM, KBM + ASP at `make train`'s size; 3 seeds each), with
pdm's check (`planner`) and without it (`planner-unchecked`), on the 10 real nuScenes-mini scenes and on 20
held-out synthetic scenes (data seed 7; the planners train on seeds 0-2; their own maps) (docs/closed_loop.md).

    python experiments/closed_loop.py --train    # trains the 9 missing runs one at a time (runs/closed-loop/), then the table
    python experiments/closed_loop.py            # the table from the runs there (each run's closed-loop metrics cached in it)
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from nsjax import config as config_lib, io  # noqa: E402
from nsjax.runtime import host_memory  # noqa: E402
from nsjax.data import convert, store as store_lib  # noqa: E402
from nsjax.sim import loop, metrics, policies, world  # noqa: E402

BEGIN, END = "<!-- closed-loop:begin (written by experiments/closed_loop.py) -->", "<!-- closed-loop:end -->"
POLICIES = ("log-replay", "constant-velocity", "stand-still", "pdm-closed")
# the trained planners' closed-loop runs: (policy, reactive agents)
TRAINED = (("planner", False), ("planner", True), ("planner-unchecked", False))
SYNTH_SCENES, SYNTH_SEED = 20, 7
# The trained planners: the ablation configs (configs.cpu_budget, i.e. `make train`'s, with the variant's flags)
# at `make train`'s 800 steps, 3 variants x 3 seeds trained one after another on the shared 2 cores; the seed
# also picks the synthetic training scenes (inputs: data seed = config.seed).
VARIANTS = {
    "direct regression": "experiments/baseline.py",
    "KBM": "experiments/kbm_only.py",
    "KBM + ASP": "experiments/kbm_asp.py",
}
SEEDS = (0, 1, 2)
TRAIN_STEPS = 800
RUNS = REPO / "runs" / "closed-loop"
COLUMNS = ("score", "no_at_fault_collision", "drivable_area_compliance", "ego_progress", "time_to_collision", "comfort")


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def run_dir(variant: str, seed: int) -> pathlib.Path:
    return RUNS / f"{pathlib.Path(VARIANTS[variant]).stem}-n{TRAIN_STEPS}-s{seed}"


def train_overrides(seed: int) -> list[str]:
    """Config overrides of every trained run: the seed, the step budget, inputs shared by the variants of a seed."""
    return [f"seed={seed}", f"train.num_steps={TRAIN_STEPS}", f"inputs.data_dir={RUNS / f'data-s{seed}'}"]


def train_all() -> None:
    """Trains every variant x seed that is not yet complete (`nsjax train` resumes a workdir), one at a time."""
    for seed in SEEDS:
        for variant, config in VARIANTS.items():
            workdir = run_dir(variant, seed)
            if (workdir / "checkpoints" / str(TRAIN_STEPS)).is_dir():
                continue
            t0 = time.perf_counter()
            print(f"training {variant} seed {seed} -> {workdir}", flush=True)
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "nsjax.cli",
                    "train",
                    "--no-eval",
                    "--config",
                    str(REPO / config),
                    "--workdir",
                    str(workdir),
                    *train_overrides(seed),
                ],
                cwd=REPO,
                check=True,
            )
            print(f"  {variant} seed {seed}: {time.perf_counter() - t0:.0f} s", flush=True)


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout.strip()


def run_policy(scenes, policy, *, reactive: bool = False) -> tuple[dict, float]:
    """The aggregate metrics (`nsjax.sim.metrics.aggregate`) of one closed-loop run, and its sim s per wall s."""
    t0 = time.perf_counter()
    rollouts = loop.simulate(scenes, policy, reactive=reactive)
    wall = time.perf_counter() - t0
    agg = metrics.aggregate([metrics.score_scene(s, r) for s, r in zip(scenes, rollouts)])
    return agg, sum(e["simulated_seconds"] for e in agg["per_scene"]) / wall


ABLATION_VARIANTS = {
    "direct regression": "baseline",
    "KBM": "kbm",
    "KBM + ASP": "kbm_asp",
}  # experiments/ablation_config.py


def planner_runs(ablation_out: pathlib.Path | None = None) -> dict:
    """(variant, seed) -> (workdir, config) of every complete trained run: this script's own (runs/closed-loop/),
    or with `ablation_out` the synthetic-setting runs of `experiments/ablation.py --budget small --out DIR`."""
    out = {}
    for variant, config_file in VARIANTS.items():
        for seed in SEEDS:
            if ablation_out is None:
                workdir, spec, overrides, steps = (
                    run_dir(variant, seed),
                    REPO / config_file,
                    train_overrides(seed),
                    TRAIN_STEPS,
                )
            else:
                name = ABLATION_VARIANTS[variant]
                workdir = ablation_out / "synthetic" / name / f"seed{seed}"
                spec, overrides = (
                    f"{REPO / 'experiments' / 'ablation_config.py'}:variant={name},budget=small",
                    [f"seed={seed}"],
                )
                steps = int(config_lib.load_config(spec).train.num_steps)
            if not (workdir / "checkpoints" / str(steps)).is_dir():
                print(
                    f"  {variant} seed {seed}: not trained ({workdir})"
                    + ("; run with --train" if ablation_out is None else ""),
                    flush=True,
                )
                continue
            out[(variant, seed)] = (workdir, config_lib.load_config(spec, overrides))
    return out


def policy_tree_key() -> str:
    """The trees a trained planner's closed loop depends on besides its checkpoint: the simulator and the
    reasoning engine (its decisions condition the plan and aim the check)."""
    return " ".join(git("rev-parse", f"HEAD:nsjax/{tree}") for tree in ("sim", "reasoning"))


def trained_runs(sets: dict, shapes: dict, cache_key: str, runs: dict) -> dict:
    """(variant, set label) -> per-seed aggregates of every run of `runs` (`planner_runs`), cached per run in
    RUN/closed_loop.json under `cache_key` (the simulator's tree and the sets' stores)."""
    out = {}
    for (variant, seed), (workdir, config) in runs.items():
        cache = workdir / "closed_loop.json"
        cached = json.loads(cache.read_text()) if cache.is_file() else {}
        if cached.get("key") != cache_key:
            cached = {"key": cache_key, "sets": {}}
            for label, scenes in sets.items():
                for name, reactive in TRAINED:
                    policy = policies.make_policy(name, config=config, workdir=workdir, store_shapes=shapes[label])
                    agg, speed = run_policy(scenes, policy, reactive=reactive)
                    keep = (*COLUMNS, "at_fault_collisions_per_km", "at_fault_collisions", "driven_km")
                    cached["sets"][f"{label} | {trained_label(name, reactive)}"] = {
                        **{k: agg[k] for k in keep},
                        "sim_speed": speed,
                        "per_scene": [
                            {k: e[k] for k in ("scene_token", *COLUMNS, "first_at_fault_collision_s")}
                            for e in agg["per_scene"]
                        ],
                    }
                    print(
                        f"  {variant} seed {seed} {label} {trained_label(name, reactive)}: score {agg['score']:.3f}, "
                        f"NC {agg['no_at_fault_collision']:.3f}, EP {agg['ego_progress']:.3f}",
                        flush=True,
                    )
            io.write_json(cache, cached)
        for key, agg in cached["sets"].items():
            label, how = key.split(" | ")
            out.setdefault((variant, label, how), []).append({**agg, "seed": seed})
    return out


def trained_label(policy: str, reactive: bool) -> str:
    return ("with pdm's check" if policy == "planner" else "unchecked") + (", reactive agents" if reactive else "")


def _mean_std(values) -> str:
    v = np.asarray([np.nan if x is None else x for x in values], np.float64)
    if np.isnan(v).all():
        return "n/a"
    return f"{np.nanmean(v):.3f}" if len(v) == 1 else f"{np.nanmean(v):.3f} ± {np.nanstd(v, ddof=1):.3f}"


def answer(trained: dict, labels) -> list[str]:
    """The paper's question in closed loop, from the KBM and KBM + ASP rows: at-fault collisions and progress."""
    out = []
    for label in labels:
        kbm, asp = (
            trained.get(("KBM", label, trained_label("planner", False))),
            trained.get(("KBM + ASP", label, trained_label("planner", False))),
        )
        if not kbm or not asp:
            continue
        mean = lambda runs, k: float(np.mean([r[k] for r in runs]))  # noqa: E731
        nc_k, nc_a = mean(kbm, "no_at_fault_collision"), mean(asp, "no_at_fault_collision")
        km_k, km_a = mean(kbm, "at_fault_collisions_per_km"), mean(asp, "at_fault_collisions_per_km")
        ep_k, ep_a = mean(kbm, "ego_progress"), mean(asp, "ego_progress")
        # compared at the table's precision: NC to 0.001 (higher is better), collisions per km to 0.01 (lower is)
        d_nc, d_km = round(nc_a - nc_k, 3), round(km_a - km_k, 2)
        if d_nc >= 0 and d_km <= 0 and (d_nc > 0 or d_km < 0):
            verdict = "lowers"
        elif d_nc <= 0 and d_km >= 0 and (d_nc < 0 or d_km > 0):
            verdict = "does not lower"
        elif d_nc == 0 and d_km == 0:
            verdict = "does not change"
        else:
            verdict = "gives mixed evidence on"
        spread = ""
        if min(len(kbm), len(asp)) > 1:
            sd = max(float(np.std([r["no_at_fault_collision"] for r in runs], ddof=1)) for runs in (kbm, asp))
            spread = f"; the no-at-fault-collision difference is {'beyond' if abs(d_nc) > sd else 'within'} the seeds' spread ({sd:.3f})"
        out.append(
            f"- {label}, with pdm's check: the ASP path {verdict} at-fault collisions (no-at-fault-collision {nc_k:.3f} -> {nc_a:.3f}, "
            f"at-fault collisions per km {km_k:.2f} -> {km_a:.2f}, KBM -> KBM + ASP, {len(kbm)} / {len(asp)} seeds{spread}); "
            f"ego progress {ep_k:.3f} -> {ep_a:.3f} ({ep_a - ep_k:+.3f})."
        )
    return out


def failures(trained: dict, label: str) -> list[str]:
    """Per real scene, where KBM + ASP with pdm's check (logged agents) loses score: its mean score over seeds
    and the sub-scores below 1 in any seed."""
    runs = trained.get(("KBM + ASP", label, trained_label("planner", False)), [])
    if not runs or "per_scene" not in runs[0]:
        return []
    out = [
        f"Per scene, KBM + ASP with pdm's check ({label}, {len(runs)} seeds): mean score, and the sub-scores "
        "below 1 (the seeds where they are).",
        "",
    ]
    for i, first in enumerate(runs[0]["per_scene"]):
        scenes = [r["per_scene"][i] for r in runs]
        lost = {c: [r["seed"] for r, e in zip(runs, scenes) if e[c] is not None and e[c] < 1.0] for c in COLUMNS[1:]}
        lost = ", ".join(f"{c} (seed {', '.join(map(str, v))})" for c, v in lost.items() if v)
        out.append(
            f"- {first['scene_token'][:8]}: {np.mean([e['score'] for e in scenes]):.3f}" + (f"; {lost}" if lost else "")
        )
    return out + [""]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--store", default=str(REPO / "stores" / "sn-mini"))
    p.add_argument(
        "--synthetic",
        default=str(REPO / "stores" / "synth-heldout-7"),
        help="held-out synthetic scenes (made if absent)",
    )
    p.add_argument("--train", action="store_true", help="train the missing planner runs (runs/closed-loop/) first")
    p.add_argument(
        "--runs-only", action="store_true", help="only simulate the trained runs not yet cached; write no table"
    )
    p.add_argument(
        "--ablation-out",
        metavar="DIR",
        help="the trained rows from `experiments/ablation.py --budget small --out DIR` (its synthetic setting) instead",
    )
    args = p.parse_args(argv)
    if args.train:
        train_all()
    runs = planner_runs(pathlib.Path(args.ablation_out) if args.ablation_out else None)  # after training: its runs too
    path = pathlib.Path(args.store)
    source = REPO.parent / "shared" / "data" / "nuscenes-mini-scenarionet"
    if not (path / "manifest.json").is_file():
        convert.convert_source("scenarionet", path, input_path=source, progress=False)
    real, synth_label = "nuScenes-mini (real)", f"synthetic held-out (seed {SYNTH_SEED})"
    sets = {real: world.load_scenes(store_lib.open_store(path), lane_polygons=world.scenarionet_lane_polygons(source))}
    synth = convert.synthetic_store(args.synthetic, num_scenes=SYNTH_SCENES, seed=SYNTH_SEED, progress=False)
    sets[synth_label] = world.load_scenes(store_lib.open_store(synth))
    shapes = {
        real: store_lib.open_store(path).manifest.get("shapes", {}),
        synth_label: store_lib.open_store(synth).manifest.get("shapes", {}),
    }
    cache_key = f"{policy_tree_key()} {SYNTH_SCENES}x{SYNTH_SEED}"
    if args.runs_only:
        trained_runs(sets, shapes, cache_key, runs)
        return 0
    commit = git("rev-parse", "--short", "HEAD")
    trained_at = git(
        "log",
        "-1",
        "--format=%h",
        "--",
        "nsjax/data",
        "nsjax/workdir",
        "nsjax/train",
        "nsjax/model",
        "nsjax/losses",
        "nsjax/optim.py",
        "nsjax/configs.py",
        *VARIANTS.values(),
    )
    lines = [
        BEGIN,
        "",
        f"Closed loop (commit {commit}; docs/closed_loop.md). Reference policies: deterministic, one run each, agents "
        "replayed from the log or reactive (IDM, `--reactive`). Trained planners: "
        + (
            "the ablation configs (`make train`'s "
            f"`configs.cpu_budget` with the variant's flags) at its {TRAIN_STEPS} steps "
            f"(one run at a time on the shared 2 cores) on today's synthetic generator (training code and generator as of "
            f"commit {trained_at})"
            if not args.ablation_out
            else "the synthetic-setting runs of `experiments/ablation.py --budget small` (`experiments/ablation_config.py`, budget "
            "small: d_model 32, 150 steps of batch 16 on 16 synthetic scenes; the runs of RESULTS.md's ablation section)"
        )
        + ", seeds {seeds} (model and synthetic training scenes), mean ± sample std over "
        "seeds, agents replayed from the log, deciding every simulated frame (template extractor). Drivable area: lane polygons + "
        "lane connectors at their lanes' width + centre lines buffered by 2 m on the real scenes, the map's lane centre lines "
        "buffered by 2 m on the synthetic ones. Sim s per wall s: the first run of each set includes JIT compilation, "
        "the trained rows include loading and compiling the checkpoint; all measured at the load of the shared machine.",
        "",
        "| scenes | policy | " + " | ".join(COLUMNS) + " | at-fault collisions / km | sim s per wall s |",
        "| --- | --- |" + " --- |" * (len(COLUMNS) + 2),
    ]
    trained = trained_runs(sets, shapes, cache_key, runs)
    for label, scenes in sets.items():
        for name, is_reactive in [(p, False) for p in POLICIES] + [(p, True) for p in POLICIES]:
            agg, speed = run_policy(scenes, policies.make_policy(name), reactive=is_reactive)
            lines.append(
                f"| {label} ({len(scenes)}) | {name}{' (reactive agents)' if is_reactive else ''} | "
                + " | ".join(_fmt(agg[c]) for c in COLUMNS)
                + f" | {_fmt(agg['at_fault_collisions_per_km'])} | {speed:.0f} |"
            )
            print(lines[-1], flush=True)
        for name, reactive in TRAINED:
            for variant in VARIANTS:
                runs = trained.get((variant, label, trained_label(name, reactive)), [])
                if not runs:
                    continue
                lines.append(
                    f"| {label} ({len(scenes)}) | {variant}, {trained_label(name, reactive)} ({len(runs)} seed{'s' if len(runs) > 1 else ''}) | "
                    + " | ".join(_mean_std([r[c] for r in runs]) for c in COLUMNS)
                    + f" | {_mean_std([r['at_fault_collisions_per_km'] for r in runs])} | {np.mean([r['sim_speed'] for r in runs]):.0f} |"
                )
                print(lines[-1], flush=True)
    seeds = sorted({r["seed"] for runs in trained.values() for r in runs})
    missing = [s for s in SEEDS if s not in seeds]
    lines[2] = lines[2].replace(
        "{seeds}",
        ", ".join(map(str, seeds))
        + (
            f" (seed {', '.join(map(str, missing))} of the planned "
            f"{', '.join(map(str, SEEDS))} not trained: it did not fit the session)"
            if missing
            else ""
        ),
    )
    lines += [
        "",
        "pdm-closed is the rule-based reference of `nsjax/sim/pdm.py` (route centre line, 15 IDM proposals at "
        "13.9 m/s x (1.0 ... 0.2) and offsets 0 / +-1 m plus 3 that brake to a stop, each rolled out 4 s by the "
        "simulator's tracker against constant-velocity forecasts and scored with these sub-scores). \"with pdm's "
        'check" is `nsjax sim --policy planner`: the learned plan (laid on the route, and as it is) beside the same '
        "IDM proposals, for KBM + ASP aimed at the decision's target speed and side, for the variants trained without "
        "the decision at pdm-closed's own speeds and offsets (they do not consult the engine), the best by that check "
        'driven; "unchecked" is the learned plan alone (`--policy planner-unchecked`).',
        "",
    ]
    lines += failures(trained, real)
    found = answer(trained, sets)
    if found:
        lines += [
            "",
            "Does the ASP path lower at-fault collisions in closed loop, and at what cost in progress?",
            "",
            *found,
        ]
    lines += ["", END]
    results = REPO / "RESULTS.md"
    assert lines[0] == BEGIN and lines[-1] == END
    io.write_section(results, BEGIN, END, "\n".join(lines[1:-1]))
    print(f"wrote {results} (between {BEGIN!r} and {END!r})")
    return 0


if __name__ == "__main__":
    host_memory.reexec_with_huge_pages()  # once, before anything starts (nsjax/runtime/host_memory.py)
    sys.exit(main())
