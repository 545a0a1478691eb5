"""Benchmark of the reasoning engine: per-frame latency, precompute throughput, memory over many frames.

  .venv/bin/python benchmarks/bench_reasoning.py                      # all three, defaults
  .venv/bin/python benchmarks/bench_reasoning.py --latency 2000 --precompute 34149 --memory 100000

1. Latency: random scenes with 20-60 objects (seeded). Per frame, facts
   encoding + grounding (new rules, external switching) + solving, three ways:
   axioms only; a fixed extracted rule set (the dual-rate steady state); the
   template extractor's rules every frame (plus its extraction + validation,
   also reported left out: the facts + ground + solve of that mode).
   Wall-clock and CPU (thread) time, because a shared machine's wall clock
   includes waiting for a core. With --repeats R > 1 each frame is also
   timed R times (before each repeat the previous frame is decided again,
   untimed, so every timed solve switches the externals as in a sequence)
   and the fastest is kept: the per-frame cost with the interference of other
   jobs on a shared machine (caches, a busy core) taken out, printed beside
   the plain figures.
2. Precompute: the template extractor over real samples (the nuScenes-mini
   ScenarioNet store built from ../shared/data, or --store), cycled with
   unique tokens up to --precompute frames, traces on; frames/s.
3. Memory: RSS every 10 % of --memory frames of the template path on random
   scenes (Clingo is known to grow in long processes).
4. Phases (--phases N, off by default): the latency frames' CPU time split
   into facts encoding, extraction + validation, grounding new rules,
   switching the externals, solving, and reading the model into an Outcome
   (the engine's private steps timed in turn; relative shares stay
   meaningful on a loaded machine). An engine without the C-API model
   reader counts reading the model's symbols as solving.
5. Fuzz (--fuzz N, off by default): the worst case of the rule path, the
   seeded generated and mutated rules of tests/test_reasoning_fuzz.py, 8
   new rules on every frame (each grounded, many of them rebuilding or
   regrounding the Control); wall-clock and CPU p50/p99/max per frame and
   the Controls built. The fuzz test bounds this work deterministically
   (Controls built per frame, ground instances per rule); this is its time.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from nsjax import vocab  # noqa: E402
from nsjax.reasoning import Reasoner  # noqa: E402
from nsjax.reasoning import config as rconfig  # noqa: E402
from nsjax.reasoning import facts as F  # noqa: E402
from nsjax.reasoning.scene import validate_scene  # noqa: E402

FIXED_RULES = """
suggestion(keep_lane, slow, safety) :- object(I, pedestrian, D, _, _, _, moving, _), D < 20.
suggestion(change_lane_left, normal, efficiency) :- lead(I), object(I, vehicle, _, V, _, _, moving, _), V < 4, left_lane_free.
suggestion(yield, creep, safety) :- in_path(I), within_stop(I).
suggestion(keep_lane, normal, efficiency) :- command(straight), not lead(_), not entering_path(_).
"""


def random_scene(rng, n: int) -> dict:
    objs = []
    for i in range(n):
        objs.append(
            {
                "id": f"o{i}",
                "category": str(rng.choice(vocab.CATEGORIES)),
                "x": float(rng.uniform(-15, 70)),
                "y": float(rng.uniform(-15, 15)),
                "vx": float(rng.normal(0, 4)),
                "vy": float(rng.normal(0, 1)),
                "length": float(rng.uniform(0.4, 5)),
                "width": float(rng.uniform(0.4, 2.5)),
                "yaw": float(rng.uniform(-3, 3)),
            }
        )
    return {
        "ego": {"speed": float(rng.uniform(0, 15)), "command": str(rng.choice(vocab.COMMANDS))},
        "objects": objs,
        "map": {
            "left_lane_free": bool(rng.random() < 0.5),
            "right_lane_free": bool(rng.random() < 0.5),
            "speed_limit": float(rng.uniform(5, 20)),
        },
    }


def pct(a) -> dict:
    a = np.asarray(a) * 1e3
    return {
        "p50": round(float(np.median(a)), 3),
        "p90": round(float(np.percentile(a, 90)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
        "mean": round(float(a.mean()), 3),
    }


def bench_latency(n_frames: int, seed: int, repeats: int = 1) -> dict:
    rng = np.random.default_rng(seed)
    cfg = rconfig.get_section()
    scenes = [validate_scene(random_scene(rng, int(rng.integers(20, 61)))) for _ in range(n_frames)]
    out = {}
    for mode in ("axioms_only", "fixed_rules", "template_every_frame"):
        r = Reasoner(cfg, "template" if mode == "template_every_frame" else None)
        fixed = r.validate(None, FIXED_RULES).compiled() if mode == "fixed_rules" else ()
        warm = scenes[: min(50, n_frames)]
        for s in warm:  # warm-up: first groundings of the rule pool
            f = F.encode(s, cfg)
            rules = r.validate(r.extract(s, f)).compiled() if mode == "template_every_frame" else fixed
            r.engine.decide(f.atoms, rules)
        wall, cpu, best, no_extract = [], [], [], []
        prev = None
        for s in scenes:
            times = []
            for rep in range(repeats):
                if rep and prev is not None:
                    r.engine.decide(*prev)  # untimed: the timed solve below switches from the previous frame again
                w0, c0 = time.perf_counter(), time.thread_time()
                f = F.encode(s, cfg)
                w1 = time.perf_counter()
                rules = r.validate(r.extract(s, f)).compiled() if mode == "template_every_frame" else fixed
                w2 = time.perf_counter()
                r.engine.decide(f.atoms, rules)
                w3 = time.perf_counter()
                times.append((w3 - w0, time.thread_time() - c0, (w1 - w0) + (w3 - w2)))
            prev = (f.atoms, rules)
            wall.append(times[0][0])
            cpu.append(times[0][1])
            no_extract.append(times[0][2])
            best.append(min(c for _, c, _ in times))
        out[mode] = {
            "wall_ms": pct(wall),
            "cpu_ms": pct(cpu),
            "rebuilds": r.engine.rebuilds,
            "pool_rules": r.engine.num_rules,
        }
        if mode == "template_every_frame":  # "facts + ground + solve": the extractor's own time left out
            out[mode]["facts_ground_solve_wall_ms"] = pct(no_extract)
        line = (
            f"latency {mode:22s} wall p50 {out[mode]['wall_ms']['p50']:.3f} p99 {out[mode]['wall_ms']['p99']:.3f} ms | "
            f"cpu p50 {out[mode]['cpu_ms']['p50']:.3f} p99 {out[mode]['cpu_ms']['p99']:.3f} ms"
        )
        if repeats > 1:
            out[mode]["cpu_best_of_repeats_ms"] = pct(best)
            out[mode]["repeats"] = repeats
            line += (
                f" | cpu best of {repeats} p50 {out[mode]['cpu_best_of_repeats_ms']['p50']:.3f} "
                f"p99 {out[mode]['cpu_best_of_repeats_ms']['p99']:.3f} ms"
            )
        if "facts_ground_solve_wall_ms" in out[mode]:
            fgs = out[mode]["facts_ground_solve_wall_ms"]
            line += f" | without extraction + validation: wall p50 {fgs['p50']:.3f} p99 {fgs['p99']:.3f} ms"
        print(line)
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(f"latency: load average {out['load_average_1min']} (1 min) on {os.cpu_count()} cores")
    return out


def bench_phases(n_frames: int, seed: int) -> dict:
    from nsjax.reasoning import engine as E

    rng = np.random.default_rng(seed)
    cfg = rconfig.get_section()
    scenes = [validate_scene(random_scene(rng, int(rng.integers(20, 61)))) for _ in range(n_frames)]
    tt, spent = time.thread_time, {}

    def timed(name, f):
        def wrapper(*a, **k):
            t0 = tt()
            try:
                return f(*a, **k)
            finally:
                spent[name] = spent.get(name, 0.0) + tt() - t0

        return wrapper

    saved = {name: getattr(E, name) for name in ("_assign_all", "_solve_shown") if hasattr(E, name)}
    read = E.Engine.__dict__["_read"]
    E._assign_all = timed("switch_externals", saved["_assign_all"])
    if "_solve_shown" in saved:
        E._solve_shown = timed("solve", saved["_solve_shown"])
    E.Engine._read = staticmethod(timed("read", read.__func__))
    out = {}
    try:
        for mode in ("axioms_only", "fixed_rules", "template_every_frame"):
            r = Reasoner(cfg, "template" if mode == "template_every_frame" else None)
            fixed = r.validate(None, FIXED_RULES).compiled() if mode == "fixed_rules" else ()
            acc = dict.fromkeys(("encode", "extract_validate", "new_rules", "switch_externals", "solve", "read"), 0.0)
            total = []
            for i, s in enumerate(scenes[: min(50, n_frames)] + scenes):  # the first 50: warm-up
                spent.clear()
                t0 = tt()
                f = F.encode(s, cfg)
                t1 = tt()
                rules = r.validate(r.extract(s, f)).compiled() if mode == "template_every_frame" else fixed
                t2 = tt()
                numbers, ground_ms = r.engine._rule_numbers(rules)
                t3 = tt()
                r.engine._solve(f.atoms, rules, numbers, ground_ms)
                t4 = tt()
                if i < min(50, n_frames):
                    continue
                acc["encode"] += t1 - t0
                acc["extract_validate"] += t2 - t1
                acc["new_rules"] += t3 - t2
                inner = dict(spent)
                if "_solve_shown" not in saved:  # Control.solve inside _solve, with the model read into strings
                    inner["solve"] = t4 - t3 - inner.get("switch_externals", 0.0) - inner.get("read", 0.0)
                acc["switch_externals"] += inner.get("switch_externals", 0.0)
                acc["solve"] += inner.get("solve", 0.0)
                acc["read"] += t4 - t3 - inner.get("switch_externals", 0.0) - inner.get("solve", 0.0)  # + bookkeeping
                total.append(t4 - t0)
            whole = sum(total)
            out[mode] = {
                "cpu_ms": pct(total),
                "share": {k: round(v / whole, 3) for k, v in acc.items()},
                "mean_ms": {k: round(v / n_frames * 1e3, 4) for k, v in acc.items()},
            }
            print(
                f"phases {mode:22s} cpu p50 {out[mode]['cpu_ms']['p50']:.3f} ms | "
                + " ".join(f"{k} {100 * v:.0f}%" for k, v in out[mode]["share"].items())
            )
    finally:
        for name, f in saved.items():
            setattr(E, name, f)
        E.Engine._read = read
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(f"phases: load average {out['load_average_1min']} (1 min) on {os.cpu_count()} cores")
    return out


class Cycled:
    """A store cycled to n samples with unique tokens (the same scenes repeated as new ones)."""

    def __init__(self, store, n: int):
        m = len(store)
        idx = np.arange(n) % m
        rep = np.arange(n) // m
        self.store, self.idx = store, idx
        self.tokens = np.array([f"{t}-c{r}" for t, r in zip(np.asarray(store.tokens)[idx], rep)])
        self.scene_tokens = np.array([f"{t}-c{r}" for t, r in zip(np.asarray(store.scene_tokens)[idx], rep)])
        self.path = f"{store.path}#cycled{n}"

    def __len__(self):
        return len(self.tokens)

    def sample(self, i):
        return self.store.sample(int(self.idx[i]))

    def record(self, i):
        return self.store.record(int(self.idx[i]))


def open_real_store(path: str | None):
    from nsjax.data.store import open_store

    if path:
        return open_store(path)
    src = REPO.parent / "shared" / "data" / "nuscenes-mini-scenarionet"
    if not src.is_dir():
        raise SystemExit("no --store given and ../shared/data/nuscenes-mini-scenarionet is absent")
    from nsjax.data.convert import convert_source

    out = pathlib.Path(tempfile.mkdtemp(prefix="bench_reasoning_")) / "store"
    convert_source("scenarionet", out, input_path=src, progress=False)
    return open_store(out)


def bench_precompute(
    n_frames: int, store_path: str | None, workers: int, shard=(0, 1), out_dir: str | None = None
) -> dict:
    from nsjax.reasoning.precompute import plan_units, precompute

    store = open_real_store(store_path)
    view = Cycled(store, n_frames) if n_frames != len(store) or workers == 1 else store
    with tempfile.TemporaryDirectory() as tmp:
        tmp = out_dir or tmp
        t0 = time.perf_counter()
        if workers > 1:
            precompute(store, tmp, extractor="template", workers=workers, progress=False)
            n = len(store)
        else:
            # with --shard, run I = 0..N-1 as parallel processes on the same --precompute-out
            precompute(view, tmp, extractor="template", progress=False, shard=shard)
            units = plan_units(view.scene_tokens)
            n = sum(b - a for u, (a, b) in enumerate(units) if u % shard[1] == shard[0])
        dt = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in pathlib.Path(tmp).glob("*") if p.is_file())
    out = {
        "frames": n,
        "seconds": round(dt, 2),
        "frames_per_s": round(n / dt, 1),
        "workers": workers,
        "extrapolated_34149_s": round(34149 / (n / dt), 1),
        "output_bytes": size,
        "source": str(store.path),
    }
    print(
        f"precompute template: {n} frames in {dt:.1f} s = {n / dt:.0f} frames/s (workers {workers}); "
        f"34,149 frames -> {34149 / (n / dt):.0f} s"
    )
    return out


def bench_fuzz(n_frames: int, seed: int) -> dict:
    sys.path.insert(0, str(REPO / "tests"))
    import test_reasoning_fuzz as fuzz  # the fuzz test's rule generators and scenes: one definition of the fuzz

    rng = __import__("random").Random(seed)
    r = Reasoner(rconfig.get_section(), extractor=None)
    wall, cpu = [], []
    for _ in range(n_frames):
        sc = fuzz.SCENES[rng.randrange(len(fuzz.SCENES))]
        rules = [(fuzz._mutated if rng.random() < 0.6 else fuzz._generated)(rng) for _ in range(8)]
        w0, c0 = time.perf_counter(), time.thread_time()
        r.decide(sc, rules)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)
    out = {
        "frames": n_frames,
        "wall_ms": pct(wall),
        "cpu_ms": pct(cpu),
        "controls_built": r.engine.builds,
        "rebuilds": r.engine.rebuilds,
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    print(
        f"fuzz {n_frames} frames x 8 rules: wall p50 {out['wall_ms']['p50']:.1f} p99 {out['wall_ms']['p99']:.1f} "
        f"max {out['wall_ms']['max']:.1f} ms | cpu p50 {out['cpu_ms']['p50']:.1f} p99 {out['cpu_ms']['p99']:.1f} "
        f"max {out['cpu_ms']['max']:.1f} ms | {r.engine.builds} Controls built | load {out['load_average_1min']}"
    )
    return out


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench_memory(n_frames: int, seed: int) -> dict:
    rng = np.random.default_rng(seed + 1)
    cfg = rconfig.get_section()
    pool = [validate_scene(random_scene(rng, int(rng.integers(20, 61)))) for _ in range(1000)]
    rss_start = rss_mb()  # before the engine exists
    r = Reasoner(cfg, "template")
    marks, t0 = [], time.perf_counter()
    step = max(1, n_frames // 10)
    for i in range(n_frames):
        r.decide(pool[i % len(pool)], validated=True)
        if (i + 1) % step == 0 or i == 0:
            marks.append({"frame": i + 1, "rss_mb": round(rss_mb(), 1), "rebuilds": r.engine.rebuilds})
            print(f"memory: frame {i + 1:7d} rss {marks[-1]['rss_mb']:.1f} MB rebuilds {r.engine.rebuilds}")
    dt = time.perf_counter() - t0
    print(
        f"memory: {n_frames} frames in {dt:.0f} s; rss {rss_start:.1f} MB before the engine, "
        f"{marks[0]['rss_mb']:.1f} MB after frame 1, {marks[-1]['rss_mb']:.1f} MB after frame {n_frames}"
    )
    return {
        "frames": n_frames,
        "seconds": round(dt, 1),
        "rss_start_mb": round(rss_start, 1),
        "marks": marks,
        "growth_mb_after_first_10pct": round(marks[-1]["rss_mb"] - marks[1]["rss_mb"], 1) if len(marks) > 1 else 0.0,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--latency", type=int, default=1000, help="frames for the latency benchmark (0: skip)")
    p.add_argument("--precompute", type=int, default=2000, help="frames for the precompute benchmark (0: skip)")
    p.add_argument("--memory", type=int, default=20000, help="frames for the memory benchmark (0: skip)")
    p.add_argument(
        "--phases", type=int, default=0, help="frames for the per-phase CPU split of the latency path (0: skip)"
    )
    p.add_argument("--fuzz", type=int, default=0, help="frames of fuzzed rules, 8 per frame (0: skip)")
    p.add_argument(
        "--store", help="sample store for the precompute benchmark (default: nuScenes-mini from ../shared/data)"
    )
    p.add_argument("--workers", type=int, default=1, help="precompute workers (>1 runs the whole store, not cycled)")
    p.add_argument(
        "--shard", default="0/1", metavar="I/N", help="precompute only this shard (run I = 0..N-1 in parallel)"
    )
    p.add_argument("--precompute-out", help="precompute output directory (needed to run shards in parallel)")
    p.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="latency: also time each frame this many times and keep "
        "the fastest (shared-machine interference taken out)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="write the results as JSON here")
    args = p.parse_args()
    res = {}
    if args.latency:
        res["latency"] = bench_latency(args.latency, args.seed, max(1, args.repeats))
    if args.precompute:
        shard = tuple(int(v) for v in args.shard.split("/"))
        res["precompute"] = bench_precompute(args.precompute, args.store, args.workers, shard, args.precompute_out)
    if args.memory:
        res["memory"] = bench_memory(args.memory, args.seed)
    if args.phases:
        res["phases"] = bench_phases(args.phases, args.seed)
    if args.fuzz:
        res["fuzz"] = bench_fuzz(args.fuzz, args.seed)
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(res, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
