"""Long-tail section of RESULTS.md (between its long-tail markers): does the decision make the planner safer
where the paper says it should, on the pre-crash suite of `nsjax.data.longtail` (docs/long_tail.md)?

The suite's families were tuned on seed TUNE_SEED's scenes; the table is reported on seed SUITE_SEED's
(SUITE_SCENES scenes, SUITE_SCENES / 8 per family). Rows: log-free references (stand still, constant
velocity, pdm-closed; log replay for scale) and the trained planners of experiments/closed_loop.py (direct
regression, KBM, KBM + ASP at `make train`'s size, 3 seeds), with pdm's check and without. Beside the table:
which rule won the decisions before every collision KBM + ASP suffered and every one it avoided that KBM did
not, and the decision's own effect on the plan (the same logged frames planned under the decided action and
under keep_lane / current). Also writes docs/figures/long_tail_families.png (one scene per family).

    python experiments/long_tail.py          # trained runs from runs/closed-loop/ (closed_loop.py --train makes them)
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib
import re
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "experiments"))

import closed_loop  # noqa: E402  (the trained runs and their naming are closed_loop.py's)
from nsjax import io, types, vocab  # noqa: E402
from nsjax.runtime import host_memory  # noqa: E402
from nsjax.data import convert, longtail, synthetic  # noqa: E402
from nsjax.data import store as store_lib  # noqa: E402
from nsjax.reasoning import scene_from_sample  # noqa: E402
from nsjax.sim import loop, metrics, policies, world  # noqa: E402
from nsjax.sim import sample as sample_lib  # noqa: E402

BEGIN, END = "<!-- long-tail:begin (written by experiments/long_tail.py) -->", "<!-- long-tail:end -->"
TUNE_SEED, SUITE_SEED, SUITE_SCENES = 100, 200, 80
REFERENCES = ("log-replay", "stand-still", "constant-velocity", "pdm-closed")
TRAINED = ("planner", "planner-unchecked")
COLUMNS = ("score", "no_at_fault_collision", "time_to_collision", "ego_progress", "drivable_area_compliance", "comfort")
SHORT = {
    "score": "score",
    "no_at_fault_collision": "NC",
    "time_to_collision": "TTC",
    "ego_progress": "EP",
    "drivable_area_compliance": "DAC",
    "comfort": "C",
}
STEPS_BEFORE = 4  # replanning steps (2 s) before a contact whose decisions are attributed
FIGURE = REPO / "docs" / "figures" / "long_tail_families.png"
LABEL = re.compile(r"^(?P<action>\w+)/(?P<speed>\w+) \((?P<tier>\w+): (?P<source>[^)]+)\)")


def suite_store(root: pathlib.Path, seed: int) -> pathlib.Path:
    return convert.synthetic_store(
        root / f"longtail-s{seed}", num_scenes=SUITE_SCENES, seed=seed, suite="longtail", progress=False
    )


def scene_results(scenes, policy) -> tuple[list[dict], float]:
    """Per scene: the sub-scores, at-fault collisions, first contact and the decisions; and the wall seconds."""
    t0 = time.perf_counter()
    rollouts = loop.simulate(scenes, policy)
    wall = time.perf_counter() - t0
    out = []
    for s, r in zip(scenes, rollouts):
        m = metrics.score_scene(s, r)
        out.append(
            {
                "scene_token": s.scene_token,
                **{k: m[k] for k in COLUMNS},
                "at_fault_collisions": m["at_fault_collisions"],
                "first_at_fault_collision_s": m["first_at_fault_collision_s"],
                "comfort_failed": metrics.failed_comfort_bounds(m["comfort_extremes"]) if m["comfort_extremes"] else [],
                "decisions": r.decisions,
            }
        )
    return out, wall


def trained_results(runs: dict, scenes, shapes: dict, cache_key: str) -> dict:
    """(variant, policy) -> [{"seed", "per_scene", "wall_s"}] of every trained run, cached in RUN/long_tail.json."""
    out = {}
    for (variant, seed), (workdir, config) in runs.items():
        cache = workdir / "long_tail.json"
        cached = json.loads(cache.read_text()) if cache.is_file() else {}
        if cached.get("key") != cache_key:
            cached = {"key": cache_key, "policies": {}}
            for name in TRAINED:
                policy = policies.make_policy(name, config=config, workdir=workdir, store_shapes=shapes)
                per_scene, wall = scene_results(scenes, policy)
                cached["policies"][name] = {"per_scene": per_scene, "wall_s": wall}
                print(
                    f"  {variant} seed {seed} {name}: score {np.mean([e['score'] for e in per_scene]):.3f}, "
                    f"at-fault collisions {sum(e['at_fault_collisions'] for e in per_scene)} ({wall:.0f} s)",
                    flush=True,
                )
            io.write_json(cache, cached)
        for name, run in cached["policies"].items():
            out.setdefault((variant, name), []).append({"seed": seed, **run})
    return out


def summary(per_scene: list[dict], families: dict, family: str | None = None) -> dict:
    """Means of COLUMNS and the at-fault collision count over the scenes of `family` (None: all)."""
    rows = [e for e in per_scene if family is None or families[e["scene_token"]] == family]
    out = {k: float(np.mean([e[k] for e in rows if e[k] is not None])) for k in COLUMNS}
    out["at_fault_collisions"] = int(sum(e["at_fault_collisions"] for e in rows))
    return out


def _cell(values, digits: int = 3) -> str:
    v = np.asarray(values, np.float64)
    return f"{v.mean():.{digits}f}" if len(v) == 1 else f"{v.mean():.{digits}f} ± {v.std(ddof=1):.{digits}f}"


def table_rows(results: dict, families: dict) -> dict:
    """row label -> list over seeds of {"overall": summary, family: summary}."""
    out = {}
    for label, runs in results.items():
        out[label] = [
            {
                "overall": summary(r["per_scene"], families),
                **{f: summary(r["per_scene"], families, f) for f in longtail.FAMILIES},
            }
            for r in runs
        ]
    return out


def overall_table(rows: dict) -> list[str]:
    head = "| policy | seeds | " + " | ".join(SHORT[c] for c in COLUMNS) + " | at-fault collisions |"
    lines = [head, "|" + " --- |" * (len(COLUMNS) + 3)]
    for label, runs in rows.items():
        lines.append(
            f"| {label} | {len(runs)} | "
            + " | ".join(_cell([r["overall"][c] for r in runs]) for c in COLUMNS)
            + f" | {_cell([r['overall']['at_fault_collisions'] for r in runs], 1)} |"
        )
    return lines


def family_table(rows: dict, key: str, digits: int) -> list[str]:
    lines = ["| policy | " + " | ".join(longtail.FAMILIES) + " |", "|" + " --- |" * (len(longtail.FAMILIES) + 1)]
    for label, runs in rows.items():
        lines.append(
            f"| {label} | " + " | ".join(_cell([r[f][key] for r in runs], digits) for f in longtail.FAMILIES) + " |"
        )
    return lines


def winners_before(decisions: list, contact_s: float) -> list[str]:
    """The winning sources of the STEPS_BEFORE replanning decisions up to a contact at `contact_s`."""
    k = int(contact_s // vocab.KEYFRAME_DT)
    picked = decisions[max(0, k - STEPS_BEFORE + 1) : k + 1]
    return [m["source"] for m in (LABEL.match(d or "") for d in picked) if m]


def attribution(trained: dict, families: dict, policy: str) -> list[str]:
    """Which rule won the decisions before each at-fault contact KBM + ASP suffered, and before each one KBM
    suffered that KBM + ASP (same seed, same scene) avoided."""
    asp, kbm = trained.get(("KBM + ASP", policy), []), {r["seed"]: r for r in trained.get(("KBM", policy), [])}
    suffered, avoided = collections.Counter(), collections.Counter()
    n_suffered = n_avoided = 0
    for run in asp:
        other = kbm.get(run["seed"])
        for i, e in enumerate(run["per_scene"]):
            if e["first_at_fault_collision_s"] is not None:
                n_suffered += 1
                suffered.update(winners_before(e["decisions"], e["first_at_fault_collision_s"]))
            elif other is not None and other["per_scene"][i]["first_at_fault_collision_s"] is not None:
                n_avoided += 1
                avoided.update(winners_before(e["decisions"], other["per_scene"][i]["first_at_fault_collision_s"]))
    fmt = lambda c: ", ".join(f"{k} {v}" for k, v in c.most_common()) or "none"  # noqa: E731
    return [
        f"- KBM + ASP {policy}: {n_suffered} scene-runs with an at-fault contact; the rules that won the {STEPS_BEFORE} "
        f"decisions (2 s) up to each: {fmt(suffered)}.",
        f"- KBM + ASP {policy}: {n_avoided} scene-runs where KBM (same seed) had an at-fault contact and KBM + ASP had none; "
        f"the rules that won KBM + ASP's decisions up to KBM's contact time: {fmt(avoided)}.",
    ]


def decision_effect(runs: dict, scenes, shapes: dict, families: dict) -> list[str]:
    """The decided action's effect on KBM + ASP's plan on the suite's logged frames: metres travelled in 3 s
    under the decision against under keep_lane / current, per family, over the frames where the two differ."""
    keep = (vocab.code("action", "keep_lane"), vocab.code("speed", "current"), vocab.code("rule_type", "efficiency"))
    per_family = collections.defaultdict(list)
    stops = collections.defaultdict(lambda: [0, 0])
    for (variant, _seed), (workdir, config) in sorted(runs.items()):
        if variant != "KBM + ASP":
            continue
        planner = policies.make_policy("planner-unchecked", config=config, workdir=workdir, store_shapes=shapes)
        for scene in scenes:
            records = scene.records
            codes = np.array(
                [planner.reasoner.decide(scene_from_sample(r), trace_facts=False).codes for r in records], np.int32
            )
            batch = sample_lib.batch_sample(records, np.arange(len(records)))
            ones = np.ones(len(records), bool)
            decided = planner.forward(
                batch, types.Decision(action=codes[:, 0], speed=codes[:, 1], tier=codes[:, 2], valid=ones)
            )
            kept = planner.forward(
                batch, types.Decision(*(np.full(len(records), c, np.int32) for c in keep), valid=ones)
            )
            dist = lambda plan: np.linalg.norm(np.asarray(plan.chosen)[:, -1], axis=-1)  # noqa: E731
            differs = (codes != np.array(keep)).any(axis=1)
            delta = (dist(decided) - dist(kept))[differs]
            fam = families[scene.scene_token]
            per_family[fam] += list(delta)
            slow = codes[:, 1] == vocab.code("speed", "zero")
            stops[fam][0] += int(slow.sum())
            stops[fam][1] += int(len(records))
    lines = [
        "| family | frames decided otherwise than keep_lane / current | mean metres in 3 s, decided - keep_lane/current | "
        "share of those planned shorter | decisions at target speed zero |",
        "| --- | --- | --- | --- | --- |",
    ]
    for fam in longtail.FAMILIES:
        d = np.asarray(per_family[fam], np.float64)
        lines.append(
            f"| {fam} | {len(d)} | {d.mean():+.2f} | {(d < 0).mean():.2f} | {stops[fam][0]} of {stops[fam][1]} |"
            if len(d)
            else f"| {fam} | 0 | n/a | n/a | {stops[fam][0]} of {stops[fam][1]} |"
        )
    return lines


def verdict(rows: dict, policy: str, pdm_score: float) -> list[str]:
    """The targets (at most half of KBM's at-fault collisions beyond the seeds' spread, ego progress within 0.05 of
    KBM's, score >= 0.85 and >= pdm-closed's), read off the overall rows of KBM and KBM + ASP under `policy`."""
    kbm, asp = rows.get(f"KBM, {policy}"), rows.get(f"KBM + ASP, {policy}")
    if not kbm or not asp:
        return []
    col = lambda runs, k: np.array([r["overall"][k] for r in runs], np.float64)  # noqa: E731
    c_k, c_a = col(kbm, "at_fault_collisions"), col(asp, "at_fault_collisions")
    spread = max(c_k.std(ddof=1), c_a.std(ddof=1)) if min(len(c_k), len(c_a)) > 1 else 0.0
    half = c_a.mean() <= 0.5 * c_k.mean() and (c_k.mean() - c_a.mean()) > spread
    ep = abs(col(asp, "ego_progress").mean() - col(kbm, "ego_progress").mean())
    s_a = col(asp, "score").mean()
    yes = lambda ok: "met" if ok else "NOT met"  # noqa: E731
    return [
        f"- {policy}: at-fault collisions KBM {c_k.mean():.1f} -> KBM + ASP {c_a.mean():.1f} (mean over {len(c_a)} seeds; "
        f"largest seed std {spread:.1f}): at most half and beyond the spread: {yes(half)}.",
        f"- {policy}: ego progress KBM {col(kbm, 'ego_progress').mean():.3f} -> KBM + ASP {col(asp, 'ego_progress').mean():.3f} "
        f"(|difference| {ep:.3f}): within 0.05: {yes(ep <= 0.05)}.",
        f"- {policy}: KBM + ASP score {s_a:.3f} against >= 0.85 and >= pdm-closed's {pdm_score:.3f}: {yes(s_a >= 0.85 and s_a >= pdm_score)}.",
    ]


def rescored(e: dict, **perfect) -> float:
    """A scene's score (`nsjax.sim.metrics.combined_score`) with the sub-scores named in `perfect` set to 1."""
    get = lambda k: 1.0 if perfect.get(k) else e[k]  # noqa: E731
    subscores = ("no_at_fault_collision", "drivable_area_compliance", "time_to_collision", "ego_progress", "comfort")
    return metrics.combined_score(*(get(k) for k in subscores))


LOSS_SUBSCORES = ("no_at_fault_collision", "time_to_collision", "ego_progress", "comfort")


def score_losses(results: dict, families: dict, labels: tuple) -> list[str]:
    """Where each policy's score is lost: the mean score with each sub-score of LOSS_SUBSCORES set to 1 in every
    scene (one at a time, then TTC and comfort together), and which of nuPlan's comfort bounds the scenes that
    fail comfort break, per family."""
    lines = [
        "| policy | score | NC = 1 | TTC = 1 | EP = 1 | C = 1 | TTC = C = 1 |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label in labels:
        runs = results.get(label, [])
        if not runs:
            continue
        cells = [[np.mean([e["score"] for e in r["per_scene"]]) for r in runs]]
        for k in LOSS_SUBSCORES:
            cells.append([np.mean([rescored(e, **{k: True}) for e in r["per_scene"]]) for r in runs])
        both = {"time_to_collision": True, "comfort": True}
        cells.append([np.mean([rescored(e, **both) for e in r["per_scene"]]) for r in runs])
        lines.append(f"| {label} | " + " | ".join(_cell(c) for c in cells) + " |")
    lines += [
        "",
        "Comfort bounds broken (scene-runs failing comfort, per family; each bound they break, summed over seeds):",
        "",
    ]
    for label in labels:
        per_family = collections.defaultdict(collections.Counter)
        fails = collections.Counter()
        for r in results.get(label, []):
            for e in r["per_scene"]:
                if e["comfort"] < 1:
                    fails[families[e["scene_token"]]] += 1
                    per_family[families[e["scene_token"]]].update(e.get("comfort_failed", []))
        parts = [
            f"{f} {fails[f]} ({', '.join(f'{k} {n}' for k, n in per_family[f].most_common())})"
            for f in longtail.FAMILIES
            if fails[f]
        ]
        lines.append(f"- {label}: {'; '.join(parts) or 'none'}.")
    return lines


def draw_families(path: pathlib.Path, seed: int) -> None:
    """One scene per family (the first of `seed`), bird's-eye at the moment the ego gets closest to the family's
    adversary: lanes, the expert ego's path, every object then, the adversary's track."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from nsjax.data.synthetic_sim import ARM, LANE_WIDTH, ROAD_HALF

    fig, axes = plt.subplots(2, 4, figsize=(18, 6.2))
    for ax, family in zip(axes.ravel(), longtail.FAMILIES):
        j = next(
            j for j in range(len(longtail.FAMILIES)) if longtail.FAMILIES[(j + seed) % len(longtail.FAMILIES)] == family
        )
        scene, _ = synthetic._simulate(family, seed, j, longtail.SECONDS)
        ego = np.array(scene.ego.history)
        blockers = {id(b) for b in scene.blockers}
        adversaries = [
            a
            for a in scene.actors
            if (a.ignores_ego or id(a) in blockers or (a.kind == "pedestrian" and not a.clutter))
            and any(h is not None for h in a.history)
        ]
        marked = {id(a) for a in adversaries}
        track = lambda a: np.array([h if h is not None else [np.nan] * 6 for h in a.history])  # noqa: E731
        dist = np.stack([np.hypot(*(track(a)[:, :2] - ego[:, :2]).T) for a in adversaries])
        k = int(np.nanargmin(np.where(np.isnan(dist), np.inf, dist).min(axis=0)))
        cx, cy = ego[k, 0], ego[k, 1]
        for y in (-ROAD_HALF, ROAD_HALF):
            ax.plot([-ARM, ARM], [y, y], color="0.3", lw=1.2)
            ax.plot([y, y], [-ARM, ARM], color="0.3", lw=1.2)
        for y in (-LANE_WIDTH, LANE_WIDTH):
            ax.plot([-ARM, ARM], [y, y], color="0.6", lw=0.6, ls="--")
        ax.plot([-ARM, ARM], [0, 0], color="goldenrod", lw=1.0)
        ax.plot(ego[:, 0], ego[:, 1], color="tab:blue", lw=1.0, label="expert ego (log)")
        for a in scene.actors:
            h = a.history[k]
            if h is None:
                continue
            l, w = a.size[0], a.size[1]
            c, s = np.cos(h[2]), np.sin(h[2])
            pts = (
                np.array([[l / 2, w / 2], [-l / 2, w / 2], [-l / 2, -w / 2], [l / 2, -w / 2]])
                @ np.array([[c, s], [-s, c]])
                + h[:2]
            )
            color = "tab:blue" if a is scene.ego else ("tab:red" if id(a) in marked else "0.55")
            ax.add_patch(Polygon(pts, closed=True, fc=color, ec="k", lw=0.4, alpha=0.9))
        for a in adversaries:
            t = track(a)
            ax.plot(t[:, 0], t[:, 1], color="tab:red", lw=0.8, ls=":")
        ax.set_xlim(cx - 25, cx + 45)
        ax.set_ylim(cy - 17, cy + 17)
        ax.set_aspect("equal")
        ax.set_title(f"{family} (t = {k / 10:.1f} s)", fontsize=10)
        ax.tick_params(labelsize=7)
    axes[0, 0].legend(loc="upper left", fontsize=7)
    fig.suptitle(
        f"The long-tail suite: the first scene of each family (seed {seed}); red: the family's adversary and its track, "
        "blue: the expert ego",
        fontsize=11,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--stores", default=str(REPO / "stores"), help="where the suite's store is made")
    p.add_argument("--seed", type=int, default=SUITE_SEED, help="the reported seed (families were tuned on seed 100)")
    args = p.parse_args(argv)
    draw_families(FIGURE, args.seed)
    path = suite_store(pathlib.Path(args.stores), args.seed)
    store = store_lib.open_store(path)
    families = synthetic.scene_families(store.manifest["source"]["generator"])
    shapes = store.manifest.get("shapes", {})
    scenes = world.load_scenes(store)
    results = {}
    for name in REFERENCES:
        per_scene, wall = scene_results(scenes, policies.make_policy(name))
        results[name] = [{"seed": None, "per_scene": per_scene, "wall_s": wall}]
        print(f"  {name}: score {np.mean([e['score'] for e in per_scene]):.3f} ({wall:.0f} s)", flush=True)
    runs = closed_loop.planner_runs()
    cache_key = f"{closed_loop.policy_tree_key()} {closed_loop.git('rev-parse', 'HEAD:nsjax/data/longtail.py')} {SUITE_SCENES}x{args.seed}"
    trained = trained_results(runs, scenes, shapes, cache_key)
    for name in TRAINED:
        for variant in closed_loop.VARIANTS:
            if (variant, name) in trained:
                results[f"{variant}, {name}"] = trained[(variant, name)]
    rows = table_rows(results, families)
    pdm = rows["pdm-closed"][0]["overall"]["score"]
    seeds = sorted({r["seed"] for (v, n), rs in trained.items() for r in rs})
    commit = closed_loop.git("rev-parse", "--short", "HEAD")
    lines = [
        BEGIN,
        "",
        f"Long-tail suite in closed loop (commit {commit}; docs/long_tail.md): {SUITE_SCENES} scenes of seed {args.seed} "
        f"({SUITE_SCENES // len(longtail.FAMILIES)} per family; the families were tuned on seed {TUNE_SEED}), {longtail.SECONDS:.0f} s "
        "each, agents replayed from the log (the adversaries are scripted and do not yield), drivable area from the map's lane "
        f"centre lines buffered by 2 m. Trained planners: experiments/closed_loop.py's runs (`make train`-size ablation configs, "
        f"{closed_loop.TRAIN_STEPS} steps, seeds {', '.join(map(str, seeds))}; mean ± sample std over seeds), deciding every frame "
        "(template extractor); `planner` is with pdm's check, `planner-unchecked` the learned plan alone. At-fault collisions: "
        "agents hit at fault, summed over the suite's scenes.",
        "",
        *overall_table(rows),
        "",
        "Score per family:",
        "",
        *family_table(rows, "score", 3),
        "",
        "At-fault collisions per family (of the family's scenes):",
        "",
        *family_table(rows, "at_fault_collisions", 1),
        "",
        "Ego progress per family:",
        "",
        *family_table(rows, "ego_progress", 3),
        "",
        "No-at-fault-collision (NC) per family:",
        "",
        *family_table(rows, "no_at_fault_collision", 3),
        "",
        "Time-to-collision (TTC) per family:",
        "",
        *family_table(rows, "time_to_collision", 3),
        "",
        "Targets (KBM + ASP against KBM):",
        "",
    ]
    for name in TRAINED:
        lines += verdict(rows, name, pdm)
    lines += [
        "",
        "Where the score is lost (mean score with one sub-score set to 1 in every scene; the score's weights: "
        "NC x DAC x (5 TTC + 5 EP + 2 C) / 12):",
        "",
        *score_losses(results, families, ("log-replay", "pdm-closed", "KBM, planner", "KBM + ASP, planner")),
    ]
    lines += ["", "Which rule decided the frames before a collision (from the decisions' winning sources):", ""]
    for name in TRAINED:
        lines += attribution(trained, families, name)
    lines += [
        "",
        "The decision's own effect on KBM + ASP's plan (open loop on the suite's logged frames, 3 seeds): the same frame "
        "planned under the decided action and under keep_lane / current, over the frames where the decision differs.",
        "",
        *decision_effect(runs, scenes, shapes, families),
        "",
        END,
    ]
    io.write_section(REPO / "RESULTS.md", BEGIN, END, "\n".join(lines[1:-1]))
    print("\n".join(lines))
    print(f"wrote {REPO / 'RESULTS.md'} (between {BEGIN!r} and {END!r})")
    return 0


if __name__ == "__main__":
    host_memory.reexec_with_huge_pages()  # once, before anything starts (nsjax/runtime/host_memory.py)
    sys.exit(main())
