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
nuScenes val scenes. It also counts, per axiom, the frames where it fires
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
from nsjax.reasoning.score import read_traces  # noqa: E402
from nsjax.reasoning.store import load_decisions  # noqa: E402

PRESETS = ("light", "medium", "heavy")
RESULTS_JSON = REPO / "experiments" / "results" / "robustness.json"
BEGIN, END = "<!-- robustness:begin (written by experiments/robustness.py) -->", "<!-- robustness:end -->"
SUBSETS = (("mini_all", "10 nuScenes-mini scenes"), ("mini_heldout4", "4 mini val scenes (held out)"))


def decide(store_dir: pathlib.Path, out: pathlib.Path) -> None:
    if out.exists():
        shutil.rmtree(out)  # fresh decisions every run
    precompute.precompute(store_dir, out, progress=False)


def condition(store_dir: pathlib.Path, dec_dir: pathlib.Path, names: dict) -> dict:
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


def run(shared: pathlib.Path, work: pathlib.Path, seeds: list[int], threshold: float) -> dict:
    names = D.scene_names(shared)
    gt = D.ensure_store(work / "gt", "scenarionet", shared / "nuscenes-mini-scenarionet", None)
    decide(gt, work / "dec-gt")
    gt_fired = fired(work / "dec-gt")
    out = {"commit": D._git_commit(), "date": time.strftime("%Y-%m-%d"), "score_threshold": threshold, "seeds": seeds,
           "gt": condition(gt, work / "dec-gt", names), "gt_fired": {k: len(v) for k, v in gt_fired.items()}, "presets": {}}
    for preset in PRESETS:
        runs = []
        for seed in seeds:
            t0 = time.perf_counter()
            res = work / f"{preset}-{seed}.json"
            summary = perturb.perturb_store(gt, res, preset=preset, seed=seed)
            st = work / f"store-{preset}-{seed}"
            convert.convert_source("scenarionet", st, input_path=shared / "nuscenes-mini-scenarionet", progress=False,
                                   perception=res, score_threshold=threshold, overwrite=True)
            agents = sum(int(store_lib.open_store(st).record(i)["agents.valid"].sum()) for i in range(summary["samples"]))
            dec = work / f"dec-{preset}-{seed}"
            decide(st, dec)
            f = fired(dec)
            axioms = {k: {"false_alarms": len(f.get(k, set()) - gt_fired.get(k, set())),
                          "misses": len(gt_fired.get(k, set()) - f.get(k, set())), "fired": len(f.get(k, set()))}
                      for k in sorted(set(f) | set(gt_fired))}  # fmt: skip
            runs.append(dict(condition(st, dec, names), seed=seed, perturb=summary, agents_after_threshold=agents,
                             same_decision_as_gt=same_decisions(work / "dec-gt", dec), axioms=axioms))  # fmt: skip
            print(f"{preset} seed {seed}: {time.perf_counter() - t0:.1f} s, lon acc {runs[-1]['mini_all']['engine']['lon']['accuracy']:.3f}, "
                  f"same decision as GT perception {runs[-1]['same_decision_as_gt']:.3f}", flush=True)  # fmt: skip
        out["presets"][preset] = runs
    return out


def _ms(values, fmt="{:.3f}") -> str:
    v = np.asarray(values, float)
    return fmt.format(v.mean()) + (" ± " + fmt.format(v.std(ddof=1)) if len(v) > 1 else "")


def markdown(r: dict) -> str:
    n_seeds = len(r["seeds"])
    lines = [f"Decisions (template extractor, default config) on GT perception and on perturbed perception (`nsjax data perturb`,",
             f"presets of docs/perception.md, tracking files, `--score-threshold {r['score_threshold']}`), scored against the driver",
             "as in the decision-quality section (`nsjax reason score`). Presets: mean ± std over seeds "
             f"{', '.join(map(str, r['seeds']))}. \"same as GT\": frames whose (action, speed) equals the decision on GT perception.",
             f"Commit {r['commit']}, {r['date']}. Written by `experiments/robustness.py` from `experiments/results/robustness.json`.", ""]
    for key, title in SUBSETS:
        g = r["gt"][key]
        lines += [f"**{title}**: {g['labelled_frames']} labelled of {g['frames']} frames.", "",
                  "| perception | lon acc | lon mR | lat acc | lat mR | false stops | misses | e-stops | same as GT |",
                  "|---|---|---|---|---|---|---|---|---|"]
        e = g["engine"]
        lines.append(f"| ground truth | {e['lon']['accuracy']:.3f} | {e['lon']['macro_recall']:.3f} | {e['lat']['accuracy']:.3f} | "
                     f"{e['lat']['macro_recall']:.3f} | {e['false_stops']} | {e['misses']} | {e['emergency_stops']} | 1 |")
        for preset in PRESETS:
            runs = r["presets"].get(preset, [])
            if not runs:
                continue
            get = lambda f: [f(x[key]["engine"]) for x in runs]
            lines.append(f"| {preset} | {_ms(get(lambda e: e['lon']['accuracy']))} | {_ms(get(lambda e: e['lon']['macro_recall']))} | "
                         f"{_ms(get(lambda e: e['lat']['accuracy']))} | {_ms(get(lambda e: e['lat']['macro_recall']))} | "
                         f"{_ms(get(lambda e: e['false_stops']), '{:.1f}')} | {_ms(get(lambda e: e['misses']), '{:.1f}')} | "
                         f"{_ms(get(lambda e: e['emergency_stops']), '{:.1f}')} | "
                         + (_ms([x["same_decision_as_gt"] for x in runs]) if key == "mini_all" else "-") + " |")  # fmt: skip
        ref = g["references"]
        lines.append(f"| keep the current speed | {ref['keep_speed']['lon']['accuracy']:.3f} | {ref['keep_speed']['lon']['macro_recall']:.3f} "
                     f"| - | - | {ref['keep_speed']['false_stops']} | {ref['keep_speed']['misses']} | - | - |")
        lines.append(f"| follow the navigation command | - | - | {ref['follow_command']['lat']['accuracy']:.3f} | "
                     f"{ref['follow_command']['lat']['macro_recall']:.3f} | - | - | - | - |")
        lines.append("")
    names = sorted({k for p in r["presets"].values() for x in p for k in x["axioms"]} | set(r["gt_fired"]))
    lines += [f"**Axioms on the 10 scenes** ({r['gt']['mini_all']['frames']} frames): frames where each fires on GT perception, and "
              f"under each preset the frames where it fires but not on GT (false alarms, +) and fires on GT but not here "
              f"(misses, -), mean over {n_seeds} seeds.", "",
              "| axiom | fires on GT | " + " | ".join(PRESETS) + " |", "|---|---|" + "---|" * len(PRESETS)]
    for name in names:
        cells = []
        for preset in PRESETS:
            runs = r["presets"].get(preset, [])
            fa = np.mean([x["axioms"].get(name, {}).get("false_alarms", 0) for x in runs]) if runs else 0
            mi = np.mean([x["axioms"].get(name, {}).get("misses", 0) for x in runs]) if runs else 0
            cells.append(f"+{fa:.1f} / -{mi:.1f}")
        lines.append(f"| {name} | {r['gt_fired'].get(name, 0)} | " + " | ".join(cells) + " |")
    lines.append("")
    kept = {p: np.mean([1 - x["perturb"]["missed"] / x["perturb"]["gt_agents"] for x in r["presets"][p]]) for p in r["presets"]}
    fps = {p: np.mean([x["perturb"]["false_positives"] for x in r["presets"][p]]) for p in r["presets"]}
    lines.append("GT agents detected before the threshold: " + ", ".join(f"{p} {kept[p]:.0%}" for p in kept)
                 + "; false positives before the threshold: " + ", ".join(f"{p} {fps[p]:.0f}" for p in fps) + ".")
    return "\n".join(lines)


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
    p.add_argument("--report", action="store_true", help="only rewrite RESULTS.md from robustness.json")
    args = p.parse_args(argv)
    if args.report:
        r = json.loads(RESULTS_JSON.read_text())
    else:
        work = pathlib.Path(args.work)
        work.mkdir(parents=True, exist_ok=True)
        r = run(pathlib.Path(args.shared), work, [int(s) for s in args.seeds.split(",")], args.score_threshold)
        D._atomic_write(RESULTS_JSON, json.dumps(r, indent=1) + "\n")
        print(f"wrote {RESULTS_JSON}")
    write_results_md(r)
    print(markdown(r))
    print(f"wrote {D.RESULTS_MD} (between {BEGIN!r} and {END!r})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
