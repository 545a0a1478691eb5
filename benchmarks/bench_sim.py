"""Closed-loop simulation speed: the planner in the loop on the 10 real nuScenes-mini scenes, batched.

    .venv/bin/python benchmarks/bench_sim.py

Every 0.5 s of every scene: a sample cut from the simulated pose, one
Clingo decision per scene (template extractor), one batched planner
forward, 5 jitted bicycle-model substeps for all scenes (nsjax.sim). The
planner is freshly initialised (its weights do not change the work); the
mode anchors are fitted on the same store. The figure is simulated
scene-seconds per wall second beside real time, and the wall time of
10 scenes x 20 s beside the 60 s target; the first (compiling)
run is reported separately. Beside it, the same scenes under the checked
planner (`--policy planner`, the default), the unchecked one and pdm-closed:
their wall times against the targets (10 s, 30 s) and the check's cost.
"""

from __future__ import annotations

import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402

MINI = C.REPO.parent / "shared" / "data" / "nuscenes-mini-scenarionet"
TARGET_S = 60.0  # the closed loop's target: 10 scenes x 20 s with the planner in the loop, decisions included
PLANNER_TARGET_S = 10.0  # the checked planner on the 10 mini scenes, after compiling
PDM_TARGET_S = 30.0  # pdm-closed on the 10 mini scenes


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
    walls = {}
    for name, policy in (
        ("planner-unchecked", policies.Planner(model, config, checked=False)),
        ("planner", policies.Planner(model, config)),
        ("pdm-closed", policies.make_policy("pdm-closed")),
    ):
        t0 = time.perf_counter()
        loop.simulate(scenes, policy)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        rollouts = loop.simulate(scenes, policy)
        walls[name] = (time.perf_counter() - t0, first)
        C.log(f"sim {name}: {walls[name][0]:.1f} s after a first (compiling) run of {first:.1f} s")
    wall, first = walls["planner"]
    simulated = sum((r.ego.shape[0] - 1) * 0.1 for r in rollouts)
    per_20s = wall * (20.0 * len(scenes)) / simulated
    C.log(f"sim: {simulated:.0f} scene-s in {wall:.1f} s ({simulated / wall:.1f} x real time; first run {first:.1f} s)")
    detail = {
        "scenes": len(scenes),
        "simulated_scene_s": round(simulated, 1),
        "wall_s": round(wall, 2),
        "first_run_wall_s": round(first, 2),
        "d_model": config.model.d_model,
    }
    wall_10x20 = per_20s * 10 / len(scenes)
    checks = [
        C.row(
            "sim_planner_10_mini_vs_10s_target",
            PLANNER_TARGET_S / walls["planner"][0],
            "x",
            a="target for the checked planner on the 10 mini scenes, s",
            b="nsjax sim --policy planner, wall s after compiling",
            a_value=PLANNER_TARGET_S,
            b_value=walls["planner"][0],
            **{**detail, "first_run_wall_s": round(walls["planner"][1], 2)},
        ),
        C.row(
            "sim_pdm_closed_10_mini_vs_30s_target",
            PDM_TARGET_S / walls["pdm-closed"][0],
            "x",
            a="target for pdm-closed on the 10 mini scenes, s",
            b="nsjax sim --policy pdm-closed, wall s after compiling",
            a_value=PDM_TARGET_S,
            b_value=walls["pdm-closed"][0],
            **{**detail, "first_run_wall_s": round(walls["pdm-closed"][1], 2)},
        ),
        C.row(
            "sim_check_cost",
            walls["planner"][0] / walls["planner-unchecked"][0],
            "x",
            a="nsjax sim --policy planner (checked), wall s",
            b="--policy planner-unchecked, wall s",
            a_value=walls["planner"][0],
            b_value=walls["planner-unchecked"][0],
            **detail,
        ),
    ]
    return checks + [
        C.row(
            "sim_planner_vs_realtime",
            simulated / wall,
            "x",
            a="nsjax sim, planner + decisions in the loop (scene-s / wall s)",
            b="real time (1 scene-s per s)",
            a_value=simulated / wall,
            b_value=1.0,
            **detail,
        ),
        C.row(
            "sim_10x20s_vs_60s_target",
            TARGET_S / wall_10x20,
            "x",
            a="the target for 10 scenes x 20 s, s",
            b="nsjax sim wall time for 10 scenes x 20 s (scaled from the run), s",
            a_value=TARGET_S,
            b_value=wall_10x20,
            **detail,
        ),
    ]


if __name__ == "__main__":
    sys.exit(C.section_main(run, __doc__))
