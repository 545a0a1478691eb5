"""Decision quality of the reasoning engine on real frames, written into RESULTS.md.

    python experiments/decisions.py --shared ../shared/data --work runs/decisions            # the engine of this tree
    python experiments/decisions.py --shared ../shared/data --work runs/decisions-before --tag before \
        --tree EXPORT --commit 8767860     # the engine of another tree (git archive 8767860 | tar -x -C EXPORT)

Converts the 10 nuScenes-mini ScenarioNet scenes and the nuScenes ego-val
keyframes (ego poses only, no agents and no map) into stores under --work on
first use, decides every frame afresh with the template extractor (`nsjax
reason precompute`, into a new directory each run), and scores the decisions
against the driver's GT future (`nsjax.reasoning.score`, its default labels)
beside the "keep the current speed" and "follow the navigation command"
references, on: all 10 mini scenes; the 6 that are nuScenes train scenes
(0061, 0655, 0757, 1077, 1094, 1100: the rules were tuned on these); the 4
nuScenes val scenes (0103, 0553, 0796, 0916: held out); the ego-val frames.
Scene names come from the ego-trajectory files (scene token -> name).

The results are stored under --tag (default "now") in
experiments/results/decisions.json, which keeps the other tags (e.g. the
"before" run of the engine at the start of issue 13), and RESULTS.md's
decision-quality section is rewritten from that file, between its markers.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]

TRAIN_SCENES = ("scene-0061", "scene-0655", "scene-0757", "scene-1077", "scene-1094", "scene-1100")
HELD_OUT_SCENES = ("scene-0103", "scene-0553", "scene-0796", "scene-0916")
RESULTS_JSON = REPO / "experiments" / "results" / "decisions.json"
RESULTS_MD = REPO / "RESULTS.md"
BEGIN, END = "<!-- decisions:begin (written by experiments/decisions.py) -->", "<!-- decisions:end -->"
TAG_TITLES = {"before": "engine at the start of issue 13", "now": "engine now"}


def scene_names(shared: pathlib.Path) -> dict[str, str]:
    """scene token -> "scene-NNNN" from both ego-trajectory files."""
    from nsjax.data import ego_trajectories

    out = {}
    for split in ("train", "val"):
        path = ego_trajectories.default_file(shared / "nuscenes-ego-trajectories", split)
        for entries in ego_trajectories.load_json(path)["scenes"].values():
            out.update({e["scene_token"]: e["scene_name"] for e in entries})
    return out


def ensure_store(out: pathlib.Path, source: str, input_path: pathlib.Path, split: str | None) -> pathlib.Path:
    from nsjax.data import convert
    from nsjax.data import store as store_lib
    from nsjax.data.config import get_section

    try:
        store_lib.open_store(out)
    except Exception:  # missing or incomplete: (re)convert, resumably
        data = get_section()
        if split:
            data.split = split
        print(f"converting {source} {input_path} -> {out}")
        convert.convert_source(source, out, config=data, input_path=input_path, progress=False)
    return out


def tree_store(store: pathlib.Path, tree: pathlib.Path, source: str, input_path: pathlib.Path, split: str | None):
    """The store the engine of `tree` decides on: `store` for this repository; for another tree a store that
    tree converts itself (`nsjax data convert` in a child process: its store schema may differ from ours),
    next to `store`. Sample tokens are the same, so this repository scores its decisions on `store`."""
    if tree == REPO:
        return store
    own = store.with_name(store.name + "-tree")
    if not (own / "manifest.json").is_file():
        cmd = [
            sys.executable,
            "-m",
            "nsjax.cli",
            "data",
            "convert",
            "--source",
            source,
            "--out",
            str(own.resolve()),
            "--input",
            str(input_path.resolve()),
            "--no-progress",
        ] + (["--split", split] if split else [])
        subprocess.run(cmd, env=dict(os.environ, PYTHONPATH=str(tree)), cwd=tree, check=True)
    return own


def decide(store: pathlib.Path, out: pathlib.Path, tree: pathlib.Path) -> float:
    """Fresh decisions of the engine of source tree `tree` (`nsjax reason precompute` in a child process that
    imports that tree's nsjax; the scoring stays this repository's); returns the seconds taken."""
    if out.exists():
        shutil.rmtree(out)  # the precompute's resume key does not cover code changes: start clean
    env = dict(os.environ, PYTHONPATH=str(tree))
    t0 = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "nsjax.cli",
            "reason",
            "precompute",
            "--store",
            str(store.resolve()),
            "--out",
            str(out.resolve()),
            "--no-progress",
        ],
        env=env,
        cwd=tree,
        check=True,
    )  # cwd: `-m` puts it first on sys.path
    return time.perf_counter() - t0


def score(store_dir: pathlib.Path, dec_dir: pathlib.Path, select_scenes=None, names=None) -> dict:
    from nsjax.data.store import open_store
    from nsjax.reasoning import score as S
    from nsjax.reasoning.config import get_section
    from nsjax.data.decisions import load_decisions, read_traces

    store = open_store(store_dir)
    arrays = S.store_arrays(store)
    codes = S.lookup_codes(load_decisions(dec_dir), arrays["token"])
    select = None
    if select_scenes is not None:
        select = np.array([names.get(t, "") in select_scenes for t in arrays["scene_token"]])
        found = {names.get(t) for t in arrays["scene_token"][select]}
        if found != set(select_scenes):
            raise SystemExit(f"{store_dir}: scenes {sorted(set(select_scenes) - found)} not found")
    return S.score_arrays(arrays, codes, get_section(), traces=read_traces(dec_dir), select=select)


def _git_commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _row(name: str, lon: dict | None, lat: dict | None, extra: dict | None) -> str:
    f = lambda d, k: f"{d[k]:.3f}" if d is not None else "-"
    fs = "-" if extra is None else str(extra.get("false_stops", "-"))
    ms = "-" if extra is None else str(extra.get("misses", "-"))
    es = (
        "-"
        if extra is None or "emergency_stops" not in extra
        else (f"{extra['emergency_stops']} ({extra['emergency_stops_driver_kept_or_accelerated']})")
    )
    return (
        f"| {name} | {f(lon, 'accuracy')} | {f(lon, 'macro_recall')} | {f(lat, 'accuracy')} | "
        f"{f(lat, 'macro_recall')} | {fs} | {ms} | {es} |"
    )


SUBSETS = (
    ("mini_all", "10 nuScenes-mini scenes"),
    ("mini_train6", "6 mini train scenes (tuned on)"),
    ("mini_heldout4", "4 mini val scenes (held out)"),
    ("ego_val", "nuScenes ego-val keyframes (no agents, no map)"),
)


def markdown(results: dict) -> str:
    lines = [
        "Agreement of the engine's decisions with what the human driver did (`nsjax reason score`; labels from the",
        "GT future as defined in `nsjax/reasoning/score.py`: stop / decelerate / keep / accelerate, left / straight /",
        "right). mR = macro recall; false stops = stop decisions where the driver kept speed or accelerated;",
        "misses = the driver stopped or braked, the engine kept going; e-stops = `emergency_stop` decisions (in",
        "brackets: where the driver kept speed or accelerated). Template extractor, default config; deterministic",
        "(no seeds). Written by `experiments/decisions.py` from `experiments/results/decisions.json`.",
        "",
    ]
    tags = [t for t in ("before", "now") if t in results] + [t for t in results if t not in ("before", "now")]
    for key, title in SUBSETS:
        first = next((results[t][key] for t in tags if key in results[t]), None)
        if first is None:
            continue
        lines += [
            f"**{title}**: {first['labelled_frames']} labelled of {first['frames']} frames.",
            "",
            "| predictor | lon acc | lon mR | lat acc | lat mR | false stops | misses | e-stops |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for t in tags:
            r = results[t].get(key)
            if r is None:
                continue
            e = r["engine"]
            lines.append(_row(f"{TAG_TITLES.get(t, t)} ({results[t]['commit']})", e["lon"], e["lat"], e))
        latest = next(results[t][key] for t in reversed(tags) if key in results[t])
        ref = latest["references"]  # the trivial references at this repository's ego-speed estimate
        lines.append(_row("keep the current speed", ref["keep_speed"]["lon"], None, ref["keep_speed"]))
        lines.append(_row("follow the navigation command", None, ref["follow_command"]["lat"], None))
        lines.append("")
    return "\n".join(lines)


def write_results_md(results: dict) -> None:
    from nsjax import io

    io.write_section(RESULTS_MD, BEGIN, END, markdown(results))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--shared", default=str(REPO.parent / "shared" / "data"), help="folder with the real data")
    p.add_argument("--work", default=str(REPO / "runs" / "decisions"), help="stores and decisions are written here")
    p.add_argument("--tag", default="now", help="name of this run in decisions.json (before | now | ...)")
    p.add_argument("--parts", default="mini,ego", help="comma list of mini, ego")
    p.add_argument("--report", action="store_true", help="only rewrite RESULTS.md from decisions.json")
    p.add_argument(
        "--tree",
        default=str(REPO),
        help="source tree whose nsjax decides (e.g. an export of an older "
        "commit); the scores always come from this repository's nsjax.reasoning.score",
    )
    p.add_argument("--commit", default=None, help="commit recorded for --tree (default: this repository's HEAD)")
    args = p.parse_args(argv)
    sys.path.insert(0, str(REPO))  # this repository's nsjax scores (before the first nsjax import)
    tree = pathlib.Path(args.tree).resolve()
    results = json.loads(RESULTS_JSON.read_text()) if RESULTS_JSON.is_file() else {}
    if not args.report:
        shared, work = pathlib.Path(args.shared), pathlib.Path(args.work)
        parts = set(args.parts.split(","))
        names = scene_names(shared)
        run = dict(results.get(args.tag, {}), commit=args.commit or _git_commit(), date=time.strftime("%Y-%m-%d"))
        if "mini" in parts:
            mini = ensure_store(work / "sn-mini", "scenarionet", shared / "nuscenes-mini-scenarionet", None)
            own = tree_store(mini, tree, "scenarionet", shared / "nuscenes-mini-scenarionet", None)
            run["mini_decide_seconds"] = round(decide(own, work / "dec-mini", tree), 1)
            run["mini_all"] = score(mini, work / "dec-mini")
            run["mini_train6"] = score(mini, work / "dec-mini", TRAIN_SCENES, names)
            run["mini_heldout4"] = score(mini, work / "dec-mini", HELD_OUT_SCENES, names)
        if "ego" in parts:
            ego = ensure_store(work / "ego-val", "ego-trajectories", shared / "nuscenes-ego-trajectories", "val")
            own = tree_store(ego, tree, "ego-trajectories", shared / "nuscenes-ego-trajectories", "val")
            run["ego_decide_seconds"] = round(decide(own, work / "dec-ego-val", tree), 1)
            run["ego_val"] = score(ego, work / "dec-ego-val")
        results[args.tag] = run
        from nsjax import io

        RESULTS_JSON.parent.mkdir(parents=True, exist_ok=True)
        io.write_text(RESULTS_JSON, json.dumps(results, indent=1) + "\n")
        print(f"wrote {RESULTS_JSON}")
    write_results_md(results)
    print(markdown(results))
    print(f"wrote {RESULTS_MD} (between {BEGIN!r} and {END!r})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
