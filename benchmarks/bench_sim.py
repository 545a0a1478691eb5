"""Closed-loop simulation speed: the planner in the loop on the 10 real nuScenes-mini scenes, batched.

    .venv/bin/python benchmarks/bench_sim.py

Every 0.5 s of every scene: a sample cut from the simulated pose, one
Clingo decision per scene (template extractor), one batched planner
forward, 5 jitted bicycle-model substeps for all scenes (nsjax.sim). The
planner is freshly initialised (its weights do not change the work); the
mode anchors are fitted on the same store. The figure is simulated
scene-seconds per wall second beside real time, and the wall time of
10 scenes x 20 s beside issue 14's 60 s target; the first (compiling)
run is reported separately.
"""

from __future__ import annotations

import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402

MINI = C.REPO.parent / "shared" / "data" / "nuscenes-mini-scenarionet"
TARGET_S = 60.0  # issue 14: 10 scenes x 20 s with the planner in the loop, decisions included


def run(*, quick: bool = False, tiny: bool = False) -> list[dict]:
    from nsjax.data import convert, store as store_lib
    from nsjax.sim import loop, policies, world
    from nsjax import model as model_lib

    if not MINI.is_dir():
        raise FileNotFoundError(f"{MINI} is absent: the closed-loop benchmark needs ../shared/data")
    config = C.bench_config(tiny=tiny)
    root = pathlib.Path(C.WORK) / f"sim-mini-a{config.data.max_agents}-p{config.data.max_polylines}"
    store_dir = root / "store"
    convert.convert_source("scenarionet", store_dir, config=config.data, input_path=MINI, progress=False)
    scenes = world.load_scenes(store_lib.open_store(store_dir), scenes=3 if tiny else None)
    model = model_lib.build_model(config, model_lib.fit_anchors(config, store_dir))
    policy = policies.Planner(model, config)
    t0 = time.perf_counter()
    rollouts = loop.simulate(scenes, policy)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    rollouts = loop.simulate(scenes, policy)
    wall = time.perf_counter() - t0
    simulated = sum((r.ego.shape[0] - 1) * 0.1 for r in rollouts)
    per_20s = wall * (20.0 * len(scenes)) / simulated
    C.log(f"sim: {simulated:.0f} scene-s in {wall:.1f} s ({simulated / wall:.1f} x real time; first run {first:.1f} s)")
    detail = {"scenes": len(scenes), "simulated_scene_s": round(simulated, 1), "wall_s": round(wall, 2),
              "first_run_wall_s": round(first, 2), "d_model": config.model.d_model}
    wall_10x20 = per_20s * 10 / len(scenes)
    return [
        C.row("sim_planner_vs_realtime", simulated / wall, "x", a="nsjax sim, planner + decisions in the loop (scene-s / wall s)",
              b="real time (1 scene-s per s)", a_value=simulated / wall, b_value=1.0, **detail),
        C.row("sim_10x20s_vs_60s_target", TARGET_S / wall_10x20, "x", a="issue 14's target for 10 scenes x 20 s, s",
              b="nsjax sim wall time for 10 scenes x 20 s (scaled from the run), s", a_value=TARGET_S, b_value=wall_10x20, **detail),
    ]

if __name__ == "__main__":
    sys.exit(C.section_main(run, __doc__))
