"""Closed-loop table of RESULTS.md (between its closed-loop markers): the reference policies on the 10
real nuScenes-mini scenes and on 10 held-out synthetic scenes (seed 7; training uses seed 0; their own
maps) (docs/closed_loop.md). Run: python experiments/closed_loop.py [--store DIR] [--synthetic DIR]."""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from nsjax.data import convert, store as store_lib  # noqa: E402
from nsjax.sim import loop, metrics, policies, world  # noqa: E402

BEGIN, END = "<!-- closed-loop:begin (written by experiments/closed_loop.py) -->", "<!-- closed-loop:end -->"
POLICIES = ("log-replay", "constant-velocity", "stand-still")
SYNTH_SCENES, SYNTH_SEED = 10, 7
# The trained planners: the ablation configs (configs.cpu_budget, i.e. `make train`'s, with the variant's flags)
# at a stated smaller step budget, so that 3 variants x 3 seeds train one after another within ~45 min on
# the shared 2 cores; the seed also picks the synthetic training scenes (inputs: data seed = config.seed).
VARIANTS = {"direct regression": "experiments/baseline.py", "KBM": "experiments/kbm_only.py", "KBM + ASP": "experiments/kbm_asp.py"}
SEEDS = (0, 1, 2)
TRAIN_STEPS = 400
RUNS = REPO / "runs" / "closed-loop"
COLUMNS = ("score", "no_at_fault_collision", "drivable_area_compliance", "ego_progress", "time_to_collision", "comfort")


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def run_dir(variant: str, seed: int) -> pathlib.Path:
    return RUNS / f"{pathlib.Path(VARIANTS[variant]).stem}-s{seed}"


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
            subprocess.run([sys.executable, "-m", "nsjax.cli", "train", "--no-eval", "--config", str(REPO / config),
                            "--workdir", str(workdir), *train_overrides(seed)], cwd=REPO, check=True)
            print(f"  {variant} seed {seed}: {time.perf_counter() - t0:.0f} s", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--store", default=str(REPO / "stores" / "sn-mini"))
    p.add_argument("--synthetic", default=str(REPO / "stores" / "synth-heldout-7"), help="held-out synthetic scenes (made if absent)")
    p.add_argument("--train", action="store_true", help="train the missing planner runs (runs/closed-loop/) first")
    args = p.parse_args(argv)
    if args.train:
        train_all()
    path = pathlib.Path(args.store)
    source = REPO.parent / "shared" / "data" / "nuscenes-mini-scenarionet"
    if not (path / "manifest.json").is_file():
        convert.convert_source("scenarionet", path, input_path=source, progress=False)
    sets = {"nuScenes-mini (real)": world.load_scenes(store_lib.open_store(path), lane_polygons=world.scenarionet_lane_polygons(source))}
    synth = convert.synthetic_store(args.synthetic, num_scenes=SYNTH_SCENES, seed=SYNTH_SEED, progress=False)
    sets[f"synthetic held-out (seed {SYNTH_SEED})"] = world.load_scenes(store_lib.open_store(synth))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    lines = [BEGIN, "", f"Closed loop, agents replayed from the log or reactive (IDM, `--reactive`) (commit {commit}; deterministic policies, one run each; drivable "
             "area: lane polygons + centre lines buffered by 2 m on the real scenes, the map's lane centre lines buffered by "
             "2 m on the synthetic ones; docs/closed_loop.md). The trained planners' rows wait for the real-data planner.", "",
             "| scenes | policy | " + " | ".join(COLUMNS) + " | at-fault collisions / km | sim s per wall s |",
             "| --- | --- |" + " --- |" * (len(COLUMNS) + 2)]
    for label, scenes in sets.items():
        for name, is_reactive in [(p, False) for p in POLICIES] + [(p, True) for p in POLICIES]:
            t0 = time.perf_counter()
            rollouts = loop.simulate(scenes, policies.make_policy(name), reactive=is_reactive)
            wall = time.perf_counter() - t0
            agg = metrics.aggregate([metrics.score_scene(s, r) for s, r in zip(scenes, rollouts)])
            simulated = sum(e["simulated_seconds"] for e in agg["per_scene"])
            lines.append(f"| {label} ({len(scenes)}) | {name}{' (reactive agents)' if is_reactive else ''} | " + " | ".join(_fmt(agg[c]) for c in COLUMNS)
                         + f" | {_fmt(agg['at_fault_collisions_per_km'])} | {simulated / wall:.0f} |")
            print(lines[-1], flush=True)
    lines += ["", END]
    results = REPO / "RESULTS.md"
    text = results.read_text()
    block = "\n".join(lines)
    if BEGIN in text and END in text:
        text = text[: text.index(BEGIN)] + block + text[text.index(END) + len(END):]
    else:
        text = text.rstrip("\n") + "\n\n## Closed loop (nsjax sim)\n\n" + block + "\n"
    tmp = results.with_name(f".{results.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, results)
    print(f"wrote {results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
