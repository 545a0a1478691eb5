"""How decisions degrade with perception errors, written into RESULTS.md.

    python experiments/robustness.py --shared ../shared/data --work runs/robustness            # 3 presets x 3 seeds
    python experiments/robustness.py --report                                                  # only rewrite RESULTS.md
    python experiments/robustness.py --closed-loop-only --planner NAME=CONFIG@RUN,... ...      # add the closed-loop column

Converts the 10 nuScenes-mini ScenarioNet scenes into a ground-truth store,
then for each preset (light, medium, heavy; docs/perception.md) and seed
writes a perturbed tracking results file from that store (`nsjax data
perturb`), converts the same scenes with it as perception (`nsjax data
convert --perception ... --score-threshold`), decides every frame with the
template extractor (`nsjax reason precompute`) and scores the decisions
against the driver's GT future (`nsjax.reasoning.score`, as
experiments/decisions.py does) on all 10 scenes and on the 4 held-out
nuScenes val scenes; the same on 10 synthetic scenes generated with a seed
(101) the training data never uses (`--parts`). It also counts, per axiom, the frames where it fires
under noisy perception but not under GT perception (false alarms) and the
reverse (misses), and how often the decision (action, speed) equals the one
made on GT perception. With `--planner NAME=CONFIG@RUN,RUN,...` (one per
planner, e.g. KBM and KBM + ASP, one trained run per seed) it also plans every
condition's frames with each run, from the perceived agents and the
decisions made on them, and scores open-loop L2 / collisions against the GT
future (`nsjax.evaluate.scoring`, as `nsjax eval` does), beside constant
velocity (which no perception changes). `--planner-only` reuses the stores
and decisions of an earlier run in --work. With `--closed-loop` it also
simulates every scene closed loop (`nsjax.sim`, docs/closed_loop.md) with
each run and with the reference policies, on GT perception and under every
preset, the perception errors applied at every replanning step in the
simulated ego's frame (`nsjax.sim.perception`, seeded per perception seed,
scene and step; same score threshold) and every metric scored on the true
agents: score, no-at-fault-collision and at-fault collisions per km.
`--closed-loop-only` adds just that column to an earlier robustness.json
(it needs only the GT stores, made in --work if absent). Results:
experiments/results/robustness.json and RESULTS.md between the robustness
markers.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "experiments"))

import decisions as D  # noqa: E402  (experiments/decisions.py: store conversion, scoring, table rows)

import ablation  # noqa: E402  (experiments/ablation.py: the constant-velocity reference)

from nsjax import config as config_lib, io  # noqa: E402
from nsjax.runtime import host_memory  # noqa: E402
from nsjax.data import convert, perturb  # noqa: E402
from nsjax.data import store as store_lib  # noqa: E402
from nsjax.reasoning import precompute  # noqa: E402
from nsjax.data.decisions import read_traces  # noqa: E402
from nsjax.data.decisions import load_decisions  # noqa: E402
from nsjax.evaluate import predict, scoring  # noqa: E402
from nsjax.sim import loop as sim_loop, metrics as sim_metrics, perception as sim_perception, policies as sim_policies  # noqa: E402
from nsjax.sim import world as sim_world  # noqa: E402
from nsjax.workdir import checkpoint  # noqa: E402

PRESETS = ("light", "medium", "heavy")
RESULTS_JSON = REPO / "experiments" / "results" / "robustness.json"
BEGIN, END = "<!-- robustness:begin (written by experiments/robustness.py) -->", "<!-- robustness:end -->"
SUBSETS = (
    ("mini_all", "10 nuScenes-mini scenes"),
    ("mini_heldout4", "4 mini val scenes (held out)"),
    ("synth_all", "10 held-out synthetic scenes (seed 101; training data uses seed 0)"),
)
SYNTH_SCENES, SYNTH_SEED = 10, 101


def decide(store_dir: pathlib.Path, out: pathlib.Path) -> None:
    if out.exists():
        shutil.rmtree(out)  # fresh decisions every run
    precompute.precompute(store_dir, out, progress=False)


def condition(part: str, store_dir: pathlib.Path, dec_dir: pathlib.Path, names: dict) -> dict:
    if part == "synth":
        return {"synth_all": D.score(store_dir, dec_dir)}
    return {
        "mini_all": D.score(store_dir, dec_dir),
        "mini_heldout4": D.score(store_dir, dec_dir, D.HELD_OUT_SCENES, names),
    }


def fired(dec_dir: pathlib.Path) -> dict[str, set]:
    """axiom name -> tokens of the frames where it fired."""
    out: dict[str, set] = {}
    for token, trace in (read_traces(dec_dir) or {}).items():
        for name in trace.get("fired_axioms", []):
            out.setdefault(name, set()).add(token)
    return out


def same_decisions(a_dir: pathlib.Path, b_dir: pathlib.Path) -> float:
    a, b = load_decisions(a_dir), load_decisions(b_dir)
    assert (a.tokens == b.tokens).all()
    return float(np.mean((a.action == b.action) & (a.speed == b.speed)))


def run_part(
    part: str,
    gt: pathlib.Path,
    source: str,
    input_path: pathlib.Path,
    work: pathlib.Path,
    seeds: list[int],
    threshold: float,
    names: dict,
) -> dict:
    """GT and every preset x seed on one ground-truth store `gt` converted from (source, input_path)."""
    decide(gt, work / f"{part}-dec-gt")
    gt_fired = fired(work / f"{part}-dec-gt")
    out = {"gt": condition(part, gt, work / f"{part}-dec-gt", names), "gt_fired": {k: len(v) for k, v in gt_fired.items()},
           "presets": {}}  # fmt: skip
    for preset in PRESETS:
        runs = []
        for seed in seeds:
            t0 = time.perf_counter()
            res = work / f"{part}-{preset}-{seed}.json"
            summary = perturb.perturb_store(gt, res, preset=preset, seed=seed)
            st = work / f"{part}-store-{preset}-{seed}"
            convert.convert_source(source, st, input_path=input_path, progress=False, perception=res, score_threshold=threshold,
                                   overwrite=True)  # fmt: skip
            agents = sum(
                int(store_lib.open_store(st).record(i)["agents.valid"].sum()) for i in range(summary["samples"])
            )
            dec = work / f"{part}-dec-{preset}-{seed}"
            decide(st, dec)
            f = fired(dec)
            axioms = {k: {"false_alarms": len(f.get(k, set()) - gt_fired.get(k, set())),
                          "misses": len(gt_fired.get(k, set()) - f.get(k, set())), "fired": len(f.get(k, set()))}
                      for k in sorted(set(f) | set(gt_fired))}  # fmt: skip
            runs.append(dict(condition(part, st, dec, names), seed=seed, perturb=summary, agents_after_threshold=agents,
                             same_decision_as_gt=same_decisions(work / f"{part}-dec-gt", dec), axioms=axioms))  # fmt: skip
            first = next(iter(runs[-1]))
            print(f"{part} {preset} seed {seed}: {time.perf_counter() - t0:.1f} s, lon acc {runs[-1][first]['engine']['lon']['accuracy']:.3f}, "
                  f"same decision as GT perception {runs[-1]['same_decision_as_gt']:.3f}", flush=True)  # fmt: skip
        out["presets"][preset] = runs
    return out


PLANNER_METRICS = ("l2_avg", "col_avg")


def gt_store_dir(part: str, work: pathlib.Path) -> pathlib.Path:
    return work / "mini-gt" if part == "mini" else work / "synth" / "store"


def conditions(part: str, work: pathlib.Path, seeds: list[int]) -> dict[str, list[tuple[pathlib.Path, pathlib.Path]]]:
    """perception -> the (store, decisions) directories run_part wrote for it (one per perception seed)."""
    out = {"gt": [(gt_store_dir(part, work), work / f"{part}-dec-gt")]}
    for preset in PRESETS:
        out[preset] = [(work / f"{part}-store-{preset}-{s}", work / f"{part}-dec-{preset}-{s}") for s in seeds]
    return out


def planner_part(part: str, work: pathlib.Path, seeds: list[int], planners: dict) -> dict:
    """Open-loop L2 / collisions of every trained run under every perception condition, and constant velocity.

    Each run is restored once and plans every condition with one compiled
    forward; a condition's value per run is the mean over its perception seeds.
    """
    conds = conditions(part, work, seeds)
    frames = {}
    for pairs in conds.values():
        for store_dir, dec_dir in pairs:
            st = store_lib.open_store(store_dir)
            frames[store_dir] = (st.samples(np.arange(len(st))), scoring.load_decisions(st.tokens, dec_dir))
    gt_samples = frames[conds["gt"][0][0]][0]
    out = {"planners": {}}
    base = config_lib.load_config(REPO / "experiments" / "default.py")
    cv = ablation.constant_velocity(gt_samples, dt=float(base.data.dt), horizon=int(base.data.num_future))
    out["constant_velocity"] = {k: scoring.score(base, gt_samples, cv)[k] for k in PLANNER_METRICS}
    for name, (config_file, workdirs) in planners.items():
        config = config_lib.load_config(config_file)
        rows = {cond: [] for cond in conds}
        for wd in workdirs:
            model, step = checkpoint.load_planner(config, wd)
            forward = predict.make_forward(model)
            for cond, pairs in conds.items():
                vals = []
                for store_dir, _ in pairs:
                    samples, decisions = frames[store_dir]
                    plans, _ = scoring.plan_all(
                        model, samples, decisions, batch_size=int(config.eval.batch_size), forward=forward
                    )
                    r = scoring.score(config, samples, plans["chosen"])
                    vals.append({k: r[k] for k in PLANNER_METRICS})
                rows[cond].append(
                    {k: float(np.mean([v[k] for v in vals])) for k in PLANNER_METRICS}
                    | {"run": pathlib.Path(wd).name, "step": step}
                )
            print(f"{part} planner {name} {wd}: " + ", ".join(f"{c} L2 {rows[c][-1]['l2_avg']:.3f} col {rows[c][-1]['col_avg']:.3f}"
                                                             for c in conds), flush=True)  # fmt: skip
        out["planners"][name] = {
            "config": str(config_file),
            "runs": [pathlib.Path(w).name for w in workdirs],
            "conditions": rows,
        }
    return out


CLOSED_LOOP_METRICS = ("score", "no_at_fault_collision", "at_fault_collisions_per_km")  # the table's cells
CLOSED_LOOP_KEPT = (*CLOSED_LOOP_METRICS, "ego_progress", "drivable_area_compliance")  # kept in robustness.json
# The reference policies of the closed-loop table (experiments/closed_loop.py): none of their plans reads an agent.
REFERENCE_POLICIES = ("log-replay", "constant-velocity", "stand-still")


def closed_loop_scenes(part: str, work: pathlib.Path, shared: pathlib.Path):
    """The part's GT store (made if absent) as simulator scenes, and the store; the mini scenes with the
    pickles' lane polygons in their drivable area, as experiments/closed_loop.py."""
    if part == "mini":
        sn = shared / "nuscenes-mini-scenarionet"
        st = store_lib.open_store(D.ensure_store(work / "mini-gt", "scenarionet", sn, None))
        return sim_world.load_scenes(st, lane_polygons=sim_world.scenarionet_lane_polygons(sn)), st
    st = store_lib.open_store(
        convert.synthetic_store(work / "synth", num_scenes=SYNTH_SCENES, seed=SYNTH_SEED, progress=False)
    )
    return sim_world.load_scenes(st), st


def closed_loop_run(scenes, store, policy, perception: str, seed: int, threshold: float) -> dict:
    """CLOSED_LOOP_METRICS of one closed-loop run, the policy seeing the agents through `perception` ("gt": the true ones)."""
    seen = None
    if perception != "gt":
        seen = sim_perception.SimPerception(sim_perception.noise_model(perception), seed=seed, score_threshold=threshold,
                                            agent_range=store.shapes.agent_range, preset=perception)  # fmt: skip
    agg = sim_metrics.aggregate(
        [sim_metrics.score_scene(s, r) for s, r in zip(scenes, sim_loop.simulate(scenes, policy, perception=seen))]
    )
    out = {k: agg[k] for k in CLOSED_LOOP_KEPT}
    if seen is not None:
        out["perception"] = {k: v for k, v in seen.describe().items() if k != "model"}
    return out


def closed_loop_part(
    part: str, work: pathlib.Path, shared: pathlib.Path, seeds: list[int], threshold: float, planners: dict
) -> dict:
    """Closed-loop score / no-at-fault-collision / at-fault collisions per km of every trained run and of the
    reference policies, on GT perception and under every preset (a run's value per preset: the mean over the
    perception seeds). The reference policies plan without reading any agent: run on GT perception and, as the
    check that perception cannot change them, under heavy perception with the first seed."""
    scenes, st = closed_loop_scenes(part, work, shared)
    conds = ["gt", *PRESETS]
    out = {"commit": D._git_commit(), "date": time.strftime("%Y-%m-%d"), "scenes": len(scenes), "seeds": seeds, "references": {},
           "planners": {}}  # fmt: skip
    for name in REFERENCE_POLICIES:
        t0 = time.perf_counter()
        gt = closed_loop_run(scenes, st, sim_policies.make_policy(name), "gt", 0, threshold)
        heavy = closed_loop_run(scenes, st, sim_policies.make_policy(name), "heavy", seeds[0], threshold)
        unaffected = all(gt[k] == heavy[k] for k in CLOSED_LOOP_KEPT)
        out["references"][name] = {**gt, "unaffected_under_heavy": unaffected}
        print(f"{part} closed loop {name}: score {gt['score']:.3f}, same under heavy perception: {unaffected} "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)  # fmt: skip
    for name, (config_file, workdirs) in planners.items():
        config = config_lib.load_config(config_file)
        rows = {c: [] for c in conds}
        for wd in workdirs:
            t0 = time.perf_counter()
            policy = sim_policies.make_policy(
                "planner", config=config, workdir=wd, store_shapes=st.manifest.get("shapes", {})
            )
            for c in conds:
                vals = [
                    closed_loop_run(scenes, st, policy, c, seed, threshold) for seed in ([0] if c == "gt" else seeds)
                ]
                row = {
                    k: None if any(v[k] is None for v in vals) else float(np.mean([v[k] for v in vals]))
                    for k in CLOSED_LOOP_KEPT
                }
                rows[c].append(row | {"run": pathlib.Path(wd).name, "per_seed": vals})
            print(f"{part} closed loop {name} {wd}: " + ", ".join(f"{c} score {rows[c][-1]['score']:.3f} NC "
                  f"{rows[c][-1]['no_at_fault_collision']:.3f}" for c in conds) + f" ({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
        out["planners"][name] = {
            "config": str(config_file),
            "runs": [pathlib.Path(w).name for w in workdirs],
            "conditions": rows,
        }
    return out


def run(shared: pathlib.Path, work: pathlib.Path, seeds: list[int], threshold: float, parts: list[str]) -> dict:
    names = D.scene_names(shared)
    out = {
        "commit": D._git_commit(),
        "date": time.strftime("%Y-%m-%d"),
        "score_threshold": threshold,
        "seeds": seeds,
        "parts": {},
    }
    if "mini" in parts:
        sn = shared / "nuscenes-mini-scenarionet"
        gt = D.ensure_store(work / "mini-gt", "scenarionet", sn, None)
        out["parts"]["mini"] = run_part("mini", gt, "scenarionet", sn, work, seeds, threshold, names)
    if "synth" in parts:
        gt = convert.synthetic_store(work / "synth", num_scenes=SYNTH_SCENES, seed=SYNTH_SEED, progress=False)
        out["parts"]["synth"] = run_part(
            "synth", gt, "synthetic", work / "synth" / "nuscenes", work, seeds, threshold, names
        )
    return out


def _ms(values, fmt="{:.3f}") -> str:
    v = np.asarray(values, float)
    return fmt.format(v.mean()) + (" ± " + fmt.format(v.std(ddof=1)) if len(v) > 1 else "")


def _subset_table(part: dict, key: str, title: str) -> list[str]:
    g = part["gt"][key]
    e = g["engine"]
    lines = [f"**{title}**: {g['labelled_frames']} labelled frames.", "",
             "| perception | lon acc | lon mR | lat acc | lat mR | false stops | misses | e-stops | same as GT |",
             "|---|---|---|---|---|---|---|---|---|",
             f"| ground truth | {e['lon']['accuracy']:.3f} | {e['lon']['macro_recall']:.3f} | {e['lat']['accuracy']:.3f} | "
             f"{e['lat']['macro_recall']:.3f} | {e['false_stops']} | {e['misses']} | {e['emergency_stops']} | 1 |"]  # fmt: skip
    for preset in PRESETS:
        runs = part["presets"].get(preset, [])
        if not runs:
            continue
        get = lambda f: [f(x[key]["engine"]) for x in runs]
        same = (
            _ms([x["same_decision_as_gt"] for x in runs]) if key != "mini_heldout4" else "-"
        )  # over all frames of the part
        lines.append(f"| {preset} | {_ms(get(lambda e: e['lon']['accuracy']))} | {_ms(get(lambda e: e['lon']['macro_recall']))} | "
                     f"{_ms(get(lambda e: e['lat']['accuracy']))} | {_ms(get(lambda e: e['lat']['macro_recall']))} | "
                     f"{_ms(get(lambda e: e['false_stops']), '{:.1f}')} | {_ms(get(lambda e: e['misses']), '{:.1f}')} | "
                     f"{_ms(get(lambda e: e['emergency_stops']), '{:.1f}')} | {same} |")  # fmt: skip
    ref = g["references"]
    lines.append(
        f"| keep the current speed | {ref['keep_speed']['lon']['accuracy']:.3f} | {ref['keep_speed']['lon']['macro_recall']:.3f} "
        f"| - | - | {ref['keep_speed']['false_stops']} | {ref['keep_speed']['misses']} | - | - |"
    )
    lines.append(
        f"| follow the navigation command | - | - | {ref['follow_command']['lat']['accuracy']:.3f} | "
        f"{ref['follow_command']['lat']['macro_recall']:.3f} | - | - | - | - |"
    )
    return lines + [""]


def _axiom_table(part: dict, title: str, n_seeds: int) -> list[str]:
    names = sorted({k for p in part["presets"].values() for x in p for k in x["axioms"]} | set(part["gt_fired"]))
    frames = next(iter(part["gt"].values()))["frames"]
    lines = [
        f"**Axioms, {title}** ({frames} frames): frames where each fires on GT perception, and under each preset the "
        f"frames where it fires but not on GT (false alarms, +) and fires on GT but not here (misses, -), mean over "
        f"{n_seeds} seeds.",
        "",
        "| axiom | fires on GT | " + " | ".join(PRESETS) + " |",
        "|---|---|" + "---|" * len(PRESETS),
    ]
    for name in names:
        cells = []
        for preset in PRESETS:
            runs = part["presets"].get(preset, [])
            fa = np.mean([x["axioms"].get(name, {}).get("false_alarms", 0) for x in runs]) if runs else 0
            mi = np.mean([x["axioms"].get(name, {}).get("misses", 0) for x in runs]) if runs else 0
            cells.append(f"+{fa:.1f} / -{mi:.1f}")
        lines.append(f"| {name} | {part['gt_fired'].get(name, 0)} | " + " | ".join(cells) + " |")
    kept = {
        p: np.mean([1 - x["perturb"]["missed"] / max(x["perturb"]["gt_agents"], 1) for x in v])
        for p, v in part["presets"].items()
    }
    fps = {p: np.mean([x["perturb"]["false_positives"] for x in v]) for p, v in part["presets"].items()}
    lines += [
        "",
        "GT agents detected before the threshold: "
        + ", ".join(f"{p} {kept[p]:.0%}" for p in kept)
        + "; false positives before the threshold: "
        + ", ".join(f"{p} {fps[p]:.0f}" for p in fps)
        + ".",
        "",
    ]
    return lines


PART_TITLES = {"mini": "10 nuScenes-mini scenes", "synth": "10 held-out synthetic scenes"}


def _planner_table(part: dict, title: str) -> list[str]:
    p = part.get("planner")
    if not p or not p["planners"]:
        return []
    conds = ["gt", *PRESETS]
    head = ["ground truth" if c == "gt" else c for c in conds]
    lines = [
        f"**Planners, {title}**: open-loop L2 Avg. (m) / collisions Avg. (%) against the GT future, planned from each "
        "perception's agents with the decisions made on them; mean ± std over the trained runs (seeds), each run's value "
        "the mean over the perception seeds.",
        "",
        "| planner (runs) | " + " | ".join(head) + " |",
        "|---|" + "---|" * len(conds),
    ]
    for name, v in p["planners"].items():
        cells = []
        for c in conds:
            rows = v["conditions"][c]
            cells.append(f"{_ms([r['l2_avg'] for r in rows])} / {_ms([r['col_avg'] for r in rows])}")
        lines.append(f"| {name} ({len(v['runs'])}) | " + " | ".join(cells) + " |")
    cv = p["constant_velocity"]
    lines.append(
        "| constant velocity | " + " | ".join([f"{cv['l2_avg']:.3f} / {cv['col_avg']:.3f}"] * len(conds)) + " |"
    )
    configs = sorted({v["config"] for v in p["planners"].values()})
    lines += [
        "",
        "Runs: "
        + "; ".join(
            f"{n}: `{v['config']}`, steps {sorted({r['step'] for r in v['conditions']['gt']})}"
            for n, v in p["planners"].items()
        )
        + f" ({len(configs)} config files).",
        "",
    ]
    return lines


def _closed_loop_table(part: dict, title: str) -> list[str]:
    p = part.get("closed_loop")
    if not p:
        return []
    conds = ["gt", *PRESETS]
    cell = lambda rows: " / ".join(
        _ms([r[k] for r in rows], "{:.2f}" if k.endswith("per_km") else "{:.3f}") for k in CLOSED_LOOP_METRICS
    )  # noqa: E731
    lines = [
        f"**Closed loop, {title}** ({p['scenes']} scenes, `nsjax sim` with `--perception-preset`): score / "
        "no-at-fault-collision / at-fault collisions per km, the policy seeing every simulated step's agents through the "
        "preset's error models in the simulated ego's frame (seeded per perception seed, scene and step; same score "
        "threshold), every metric scored on the true agents; agents replayed from the log. Planners: mean ± std over the "
        f"trained runs, each run's value under a preset the mean over perception seed{'s' if len(p['seeds']) > 1 else ''} "
        f"{', '.join(map(str, p['seeds']))}. Commit {p['commit']}, {p['date']}.",
        "",
        "| policy (runs) | " + " | ".join("ground truth" if c == "gt" else c for c in conds) + " |",
        "|---|" + "---|" * len(conds),
    ]
    for name, v in p["planners"].items():
        lines.append(f"| {name} ({len(v['runs'])}) | " + " | ".join(cell(v["conditions"][c]) for c in conds) + " |")
    for name, ref in p["references"].items():
        note = "the same under heavy perception" if ref["unaffected_under_heavy"] else "CHANGED under heavy perception"
        lines.append(f"| {name} (plans read no agent; {note}) | " + " | ".join([cell([ref])] * len(conds)) + " |")
    progress = [
        f"{name} " + " / ".join(_ms([r["ego_progress"] for r in v["conditions"][c]]) for c in conds)
        for name, v in p["planners"].items()
        if all("ego_progress" in r for c in conds for r in v["conditions"][c])
    ]
    if progress:
        lines += [
            "",
            "Ego progress of the planners (ground truth / " + " / ".join(PRESETS) + "): " + "; ".join(progress) + ".",
        ]
    return lines + [""]


def markdown(r: dict) -> str:
    n_seeds = len(r["seeds"])
    lines = [
        "Decisions (template extractor, default config) on GT perception and on perturbed perception (`nsjax data perturb`,",
        f"presets of docs/perception.md, tracking files, `--score-threshold {r['score_threshold']}`), scored against the driver",
        "as in the decision-quality section (`nsjax reason score`). Presets: mean ± std over seeds "
        f'{", ".join(map(str, r["seeds"]))}. "same as GT": share of all frames whose (action, speed) equals the decision',
        f"on GT perception. Commit {r['commit']}, {r['date']}. Written by `experiments/robustness.py` from",
        "`experiments/results/robustness.json`.",
        "",
    ]
    for part_name, part in r["parts"].items():
        for key, title in SUBSETS:
            if key in part["gt"]:
                lines += _subset_table(part, key, title)
        lines += _planner_table(part, PART_TITLES[part_name])
        lines += _closed_loop_table(part, PART_TITLES[part_name])
        lines += _axiom_table(part, PART_TITLES[part_name], n_seeds)
    return "\n".join(lines).rstrip("\n")


def write_results_md(r: dict) -> None:
    io.write_section(D.RESULTS_MD, BEGIN, END, markdown(r))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--shared", default=str(REPO.parent / "shared" / "data"), help="folder with the real data")
    p.add_argument(
        "--work", default=str(REPO / "runs" / "robustness"), help="stores, results files and decisions go here"
    )
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--score-threshold", type=float, default=0.3)
    p.add_argument(
        "--parts", default="mini,synth", help="comma list of mini (nuScenes-mini), synth (held-out synthetic)"
    )
    p.add_argument("--report", action="store_true", help="only rewrite RESULTS.md from robustness.json")
    p.add_argument(
        "--planner",
        action="append",
        default=[],
        metavar="NAME=CONFIG@RUN,RUN,...",
        help="also score this trained planner's runs (one per seed) under every perception condition",
    )
    p.add_argument(
        "--planner-only",
        action="store_true",
        help="only the planner columns, on the stores and decisions an earlier run left in --work",
    )
    p.add_argument(
        "--closed-loop",
        action="store_true",
        help="also the closed-loop column: the --planner runs and the reference policies simulated under each preset",
    )
    p.add_argument(
        "--closed-loop-only",
        action="store_true",
        help="only the closed-loop column, added to the robustness.json of an earlier run",
    )
    p.add_argument(
        "--closed-loop-seeds",
        help="perception seeds of the closed-loop column (default: --seeds, or the earlier run's)",
    )
    args = p.parse_args(argv)
    planners = {}
    for item in args.planner:
        name, _, rest = item.partition("=")
        config_file, _, runs = rest.partition("@")
        if not (name and config_file and runs):
            p.error(f"--planner {item!r}: expected NAME=CONFIG@RUN,RUN,...")
        planners[name] = (config_file, [pathlib.Path(r) for r in runs.split(",")])
    seeds = [int(s) for s in args.seeds.split(",")]
    work = pathlib.Path(args.work)
    if args.report:
        r = json.loads(RESULTS_JSON.read_text())
    else:
        if args.planner_only or args.closed_loop_only:
            r = json.loads(RESULTS_JSON.read_text())
            seeds, threshold = r["seeds"], r["score_threshold"]  # the earlier run's, so the columns compare
        else:
            work.mkdir(parents=True, exist_ok=True)
            threshold = args.score_threshold
            r = run(pathlib.Path(args.shared), work, seeds, threshold, args.parts.split(","))
        if planners and not args.closed_loop_only:
            for part in r["parts"]:
                r["parts"][part]["planner"] = planner_part(part, work, seeds, planners)
        if args.closed_loop or args.closed_loop_only:
            for part in r["parts"]:
                cl_seeds = [int(x) for x in args.closed_loop_seeds.split(",")] if args.closed_loop_seeds else seeds
                r["parts"][part]["closed_loop"] = closed_loop_part(
                    part, work, pathlib.Path(args.shared), cl_seeds, threshold, planners
                )
        io.write_text(RESULTS_JSON, json.dumps(r, indent=1) + "\n")
        print(f"wrote {RESULTS_JSON}")
    write_results_md(r)
    print(markdown(r))
    print(f"wrote {D.RESULTS_MD} (between {BEGIN!r} and {END!r})")
    return 0


if __name__ == "__main__":
    host_memory.reexec_with_huge_pages()  # once, before anything starts (nsjax/runtime/host_memory.py)
    sys.exit(main())
