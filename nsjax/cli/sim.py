"""`nsjax sim --store DIR --policy NAME [--config FILE --workdir DIR] [--scenes N] [--lane-polygons DIR] [--gif]
[--no-report] --out DIR`.

Simulates every scene of the store closed-loop (docs/closed_loop.md), prints
the sub-scores per scene and their means, and writes DIR/metrics.json: the
aggregate PDM sub-scores, `per_scene`, and the simulation speed; `--gif` adds DIR/gifs/SCENE.gif (nsjax.sim.animate);
DIR/index.html is the run's page (nsjax.report.sim; `--no-report` skips it);
`--reactive` lets the logged vehicles brake for the ego (nsjax.sim.reactive);
`--perception-preset P --perception-seed N` lets the policy see the agents
through the perception-noise model of `nsjax data perturb`, applied at every
replanning step in the simulated ego's frame, while every metric is scored
on the true agents (nsjax.sim.perception)."""

from __future__ import annotations

import argparse
import pathlib
import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from nsjax.sim.results import SimReport


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", required=True, help="sample store (nsjax data convert)")
    parser.add_argument(
        "--policy",
        required=True,
        help="log-replay | constant-velocity | stand-still | pdm-closed | planner | planner-unchecked",
    )
    parser.add_argument("--config", help="experiment config of the planner's run (policies planner, planner-unchecked)")
    parser.add_argument("--workdir", help="trained run directory (policy planner)")
    parser.add_argument(
        "--reactive", action="store_true", help="vehicles keep their logged paths but brake for the ego (IDM)"
    )
    parser.add_argument(
        "--perception-preset",
        metavar="PRESET",
        help="the policy sees perceived agents: none | light | medium | heavy (docs/perception.md); scored on the true ones",
    )
    parser.add_argument(
        "--perception-seed", type=int, default=0, help="seed of the perception errors (per scene and step)"
    )
    parser.add_argument(
        "--perception-score-threshold",
        type=float,
        default=0.3,
        metavar="S",
        help="perceived boxes scoring below S are dropped (default 0.3, as the robustness study)",
    )
    parser.add_argument(
        "--perception-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a parameter of the perception preset (repeatable)",
    )
    parser.add_argument("--scenes", type=int, help="simulate only the first N scenes")
    parser.add_argument(
        "--lane-polygons",
        metavar="DIR",
        help="the ScenarioNet pickles the store was converted from: their lane polygons join the drivable area",
    )
    parser.add_argument("--gif", action="store_true", help="also a bird's-eye GIF per scene in OUT/gifs/ (~10 s each)")
    parser.add_argument(
        "--no-report",
        dest="report",
        action="store_false",
        help="skip OUT/index.html, the run's page (settings, scores beside the other policies' in OUT's "
        "parent folder, per-scene pictures and decision timelines; ~0.5 s a scene)",
    )
    parser.add_argument("--out", required=True, help="output directory (metrics.json, index.html)")
    parser.add_argument("overrides", nargs="*", help="config overrides of --config")


SHORT = {
    "score": "score",
    "no_at_fault_collision": "NC",
    "drivable_area_compliance": "DAC",
    "ego_progress": "EP",
    "time_to_collision": "TTC",
    "comfort": "C",
}


def score_table(report: dict) -> list[str]:
    """The per-scene sub-scores and their means as a plain-text table (the lines `nsjax sim` prints)."""
    fmt = lambda v: "  n/a" if v is None else f"{v:5.3f}"  # noqa: E731
    keys = tuple(SHORT)
    lines = [f"{'scene':<34} " + " ".join(f"{SHORT[k]:>5}" for k in keys) + "  first at-fault contact"]
    for e in report["per_scene"]:
        hit = e.get("first_at_fault_collision_s")
        lines.append(
            f"{e['scene_token'][:34]:<34} "
            + " ".join(fmt(e[k]) for k in keys)
            + ("" if hit is None else f"  {hit:.1f} s")
        )
    lines.append(f"{'mean of ' + str(report['scenes']) + ' scenes':<34} " + " ".join(fmt(report[k]) for k in keys))
    return lines


def run(args: argparse.Namespace) -> int:
    from nsjax import cli, config as config_lib, vocab
    from nsjax.data import store as store_lib
    from nsjax.sim import loop, perception as perception_lib, policies, results, world

    if args.policy not in policies.POLICIES:
        raise policies.PolicyError(f"unknown policy {args.policy!r}; known: {', '.join(policies.POLICIES)}")
    if args.scenes is not None and args.scenes < 1:
        raise world.SimInputError(f"--scenes {args.scenes}: simulate at least 1 scene")
    if args.perception_set and args.perception_preset is None:
        raise perception_lib.PerceptionError("--perception-set needs --perception-preset (the preset it overrides)")
    model = perception_lib.noise_model(args.perception_preset, args.perception_set) if args.perception_preset else None
    if model is not None:
        perception_lib.check_options(args.perception_seed, args.perception_score_threshold)
    store = store_lib.open_store(args.store)
    perception = None
    if model is not None:
        perception = perception_lib.SimPerception(
            model,
            seed=args.perception_seed,
            score_threshold=args.perception_score_threshold,
            agent_range=store.shapes.agent_range,
            preset=args.perception_preset,
        )
    config = config_lib.load_config(args.config, args.overrides) if args.config else None
    if config is not None:
        cli.check_huge_pages(config, args)
    policy = policies.make_policy(
        args.policy, config=config, workdir=args.workdir, store_shapes=store.manifest.get("shapes", {})
    )
    polygons = world.scenarionet_lane_polygons(args.lane_polygons) if args.lane_polygons else None
    scenes = world.load_scenes(store, scenes=args.scenes, lane_polygons=polygons)
    outlined = sum(s.lane_polygons > 0 for s in scenes)
    if polygons is not None and outlined < len(scenes):
        print(
            f"nsjax sim: warning: --lane-polygons {args.lane_polygons} outlines {outlined} of {len(scenes)} scenes; "
            "the others' drivable area is their centre lines buffered by 2 m",
            file=sys.stderr,
        )
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seen = (
        f", perceived through preset {args.perception_preset} (seed {args.perception_seed}, score >= "
        f"{args.perception_score_threshold:g})"
        if perception
        else ""
    )
    print(
        f"nsjax sim: {len(scenes)} scenes of {args.store}, policy {args.policy}, {'reactive' if args.reactive else 'logged'} agents{seen}"
    )

    def progress(step, total):
        if step == total or step % 10 == 0:
            print(f"  step {step}/{total} ({step * vocab.KEYFRAME_DT:.1f} s simulated per scene)", flush=True)

    t0 = time.perf_counter()
    rollouts = loop.simulate(scenes, policy, reactive=args.reactive, perception=perception, progress=progress)
    wall = time.perf_counter() - t0
    report = results.sim_report(scenes, rollouts, policy=args.policy, store=str(args.store), reactive=args.reactive,
                                polygons_given=bool(polygons), perception=perception.describe() if perception else None,
                                wall_seconds=wall)  # fmt: skip
    for line in score_table(report.scores):
        print("  " + line)
    print(
        f"  {report.simulated_scene_seconds:.1f} scene-seconds in {wall:.1f} s wall ({report.realtime_factor} x real time)"
    )
    write_outputs(out, report, scenes, rollouts, gif=args.gif, page=args.report)
    return 0


def write_outputs(out: pathlib.Path, report: SimReport, scenes, rollouts, *, gif: bool, page: bool) -> None:
    """Every file of a run, each through nsjax.io: OUT/metrics.json, OUT/gifs/ (`gif`), OUT/index.html (`page`)."""
    from nsjax import io

    summary = report.to_json()
    print(f"wrote {io.write_json(out / 'metrics.json', summary)}")
    if gif:
        from nsjax.sim import animate

        for i, (s, r) in enumerate(zip(scenes, rollouts)):
            path = animate.save_gif(s, r, out / "gifs" / f"{s.scene_token}.gif")
            print(f"  [{i + 1}/{len(scenes)}] wrote {path}", flush=True)
    if page:
        from nsjax.report import sim as report_sim

        t0 = time.perf_counter()
        path = report_sim.write_sim_report(out, summary, scenes=scenes, rollouts=rollouts, gifs=gif)
        print(f"wrote {path} ({time.perf_counter() - t0:.1f} s)")
