"""How decisions degrade with perception errors, written into RESULTS.md (issue 12).

    python experiments/robustness.py --shared ../shared/data --work runs/robustness            # 3 presets x 3 seeds
    python experiments/robustness.py --report                                                  # only rewrite RESULTS.md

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
made on GT perception. Results: experiments/results/robustness.json and
RESULTS.md between the robustness markers.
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

from nsjax.data import convert, perturb  # noqa: E402
from nsjax.data import store as store_lib  # noqa: E402
from nsjax.reasoning import precompute  # noqa: E402
from nsjax.data.decisions import read_traces  # noqa: E402
from nsjax.data.decisions import load_decisions  # noqa: E402

PRESETS = ("light", "medium", "heavy")
RESULTS_JSON = REPO / "experiments" / "results" / "robustness.json"
BEGIN, END = "<!-- robustness:begin (written by experiments/robustness.py) -->", "<!-- robustness:end -->"
SUBSETS = (("mini_all", "10 nuScenes-mini scenes"), ("mini_heldout4", "4 mini val scenes (held out)"),
           ("synth_all", "10 held-out synthetic scenes (seed 101; training data uses seed 0)"))
SYNTH_SCENES, SYNTH_SEED = 10, 101


def decide(store_dir: pathlib.Path, out: pathlib.Path) -> None:
    if out.exists():
        shutil.rmtree(out)  # fresh decisions every run
    precompute.precompute(store_dir, out, progress=False)


def condition(part: str, store_dir: pathlib.Path, dec_dir: pathlib.Path, names: dict) -> dict:
    if part == "synth":
        return {"synth_all": D.score(store_dir, dec_dir)}
    return {"mini_all": D.score(store_dir, dec_dir), "mini_heldout4": D.score(store_dir, dec_dir, D.HELD_OUT_SCENES, names)}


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


def run_part(part: str, gt: pathlib.Path, source: str, input_path: pathlib.Path, work: pathlib.Path, seeds: list[int],
             threshold: float, names: dict) -> dict:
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
            agents = sum(int(store_lib.open_store(st).record(i)["agents.valid"].sum()) for i in range(summary["samples"]))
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


def run(shared: pathlib.Path, work: pathlib.Path, seeds: list[int], threshold: float, parts: list[str]) -> dict:
    names = D.scene_names(shared)
    out = {"commit": D._git_commit(), "date": time.strftime("%Y-%m-%d"), "score_threshold": threshold, "seeds": seeds, "parts": {}}
    if "mini" in parts:
        sn = shared / "nuscenes-mini-scenarionet"
        gt = D.ensure_store(work / "mini-gt", "scenarionet", sn, None)
        out["parts"]["mini"] = run_part("mini", gt, "scenarionet", sn, work, seeds, threshold, names)
    if "synth" in parts:
        gt = convert.synthetic_store(work / "synth", num_scenes=SYNTH_SCENES, seed=SYNTH_SEED, progress=False)
        out["parts"]["synth"] = run_part("synth", gt, "synthetic", work / "synth" / "nuscenes", work, seeds, threshold, names)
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
        same = _ms([x["same_decision_as_gt"] for x in runs]) if key != "mini_heldout4" else "-"  # over all frames of the part
        lines.append(f"| {preset} | {_ms(get(lambda e: e['lon']['accuracy']))} | {_ms(get(lambda e: e['lon']['macro_recall']))} | "
                     f"{_ms(get(lambda e: e['lat']['accuracy']))} | {_ms(get(lambda e: e['lat']['macro_recall']))} | "
                     f"{_ms(get(lambda e: e['false_stops']), '{:.1f}')} | {_ms(get(lambda e: e['misses']), '{:.1f}')} | "
                     f"{_ms(get(lambda e: e['emergency_stops']), '{:.1f}')} | {same} |")  # fmt: skip
    ref = g["references"]
    lines.append(f"| keep the current speed | {ref['keep_speed']['lon']['accuracy']:.3f} | {ref['keep_speed']['lon']['macro_recall']:.3f} "
                 f"| - | - | {ref['keep_speed']['false_stops']} | {ref['keep_speed']['misses']} | - | - |")
    lines.append(f"| follow the navigation command | - | - | {ref['follow_command']['lat']['accuracy']:.3f} | "
                 f"{ref['follow_command']['lat']['macro_recall']:.3f} | - | - | - | - |")
    return lines + [""]


def _axiom_table(part: dict, title: str, n_seeds: int) -> list[str]:
    names = sorted({k for p in part["presets"].values() for x in p for k in x["axioms"]} | set(part["gt_fired"]))
    frames = next(iter(part["gt"].values()))["frames"]
    lines = [f"**Axioms, {title}** ({frames} frames): frames where each fires on GT perception, and under each preset the "
             f"frames where it fires but not on GT (false alarms, +) and fires on GT but not here (misses, -), mean over "
             f"{n_seeds} seeds.", "", "| axiom | fires on GT | " + " | ".join(PRESETS) + " |", "|---|---|" + "---|" * len(PRESETS)]
    for name in names:
        cells = []
        for preset in PRESETS:
            runs = part["presets"].get(preset, [])
            fa = np.mean([x["axioms"].get(name, {}).get("false_alarms", 0) for x in runs]) if runs else 0
            mi = np.mean([x["axioms"].get(name, {}).get("misses", 0) for x in runs]) if runs else 0
            cells.append(f"+{fa:.1f} / -{mi:.1f}")
        lines.append(f"| {name} | {part['gt_fired'].get(name, 0)} | " + " | ".join(cells) + " |")
    kept = {p: np.mean([1 - x["perturb"]["missed"] / max(x["perturb"]["gt_agents"], 1) for x in v]) for p, v in part["presets"].items()}
    fps = {p: np.mean([x["perturb"]["false_positives"] for x in v]) for p, v in part["presets"].items()}
    lines += ["", "GT agents detected before the threshold: " + ", ".join(f"{p} {kept[p]:.0%}" for p in kept)
              + "; false positives before the threshold: " + ", ".join(f"{p} {fps[p]:.0f}" for p in fps) + ".", ""]
    return lines


PART_TITLES = {"mini": "10 nuScenes-mini scenes", "synth": "10 held-out synthetic scenes"}


def markdown(r: dict) -> str:
    n_seeds = len(r["seeds"])
    lines = [f"Decisions (template extractor, default config) on GT perception and on perturbed perception (`nsjax data perturb`,",
             f"presets of docs/perception.md, tracking files, `--score-threshold {r['score_threshold']}`), scored against the driver",
             "as in the decision-quality section (`nsjax reason score`). Presets: mean ± std over seeds "
             f"{', '.join(map(str, r['seeds']))}. \"same as GT\": share of all frames whose (action, speed) equals the decision",
             f"on GT perception. Commit {r['commit']}, {r['date']}. Written by `experiments/robustness.py` from",
             "`experiments/results/robustness.json`.", ""]
    for part_name, part in r["parts"].items():
        for key, title in SUBSETS:
            if key in part["gt"]:
                lines += _subset_table(part, key, title)
        lines += _axiom_table(part, PART_TITLES[part_name], n_seeds)
    return "\n".join(lines).rstrip("\n")


def write_results_md(r: dict) -> None:
    text = D.RESULTS_MD.read_text()
    block = f"{BEGIN}\n{markdown(r)}\n{END}"
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        text = head + block + rest.split(END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n## Decisions under perception errors (issue 12)\n\n" + block + "\n"
    D._atomic_write(D.RESULTS_MD, text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--shared", default=str(REPO.parent / "shared" / "data"), help="folder with the real data")
    p.add_argument("--work", default=str(REPO / "runs" / "robustness"), help="stores, results files and decisions go here")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--score-threshold", type=float, default=0.3)
    p.add_argument("--parts", default="mini,synth", help="comma list of mini (nuScenes-mini), synth (held-out synthetic)")
    p.add_argument("--report", action="store_true", help="only rewrite RESULTS.md from robustness.json")
    args = p.parse_args(argv)
    if args.report:
        r = json.loads(RESULTS_JSON.read_text())
    else:
        work = pathlib.Path(args.work)
        work.mkdir(parents=True, exist_ok=True)
        r = run(pathlib.Path(args.shared), work, [int(s) for s in args.seeds.split(",")], args.score_threshold,
                args.parts.split(","))
        D._atomic_write(RESULTS_JSON, json.dumps(r, indent=1) + "\n")
        print(f"wrote {RESULTS_JSON}")
    write_results_md(r)
    print(markdown(r))
    print(f"wrote {D.RESULTS_MD} (between {BEGIN!r} and {END!r})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
