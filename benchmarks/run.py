"""`make bench`: every benchmark of nsjax, side by side with what users would run instead.

    .venv/bin/python benchmarks/run.py            # full: writes benchmarks/results.json and BENCHMARKS.md
    .venv/bin/python benchmarks/run.py --quick    # routine check (no memory section): benchmarks/results-quick.json only
    .venv/bin/python benchmarks/run.py --tiny --out FILE   # tiny sizes of every section (tests/test_benchmarks.py)
    .venv/bin/python benchmarks/run.py --only kbm,inference   # reruns some sections (full: their rows in results.json)
    .venv/bin/python benchmarks/run.py --report   # BENCHMARKS.md's table again from results.json

Sections (each a module under benchmarks/ with `run(quick=, tiny=) -> rows`):
metrics, train (JAX vs PyTorch, 1 vs 2 devices, FLOP/s, input pipeline),
profile (the train step per part, both frameworks: its own table in BENCHMARKS.md), inference, reasoning, kbm, sim (closed loop), memory,
and, only when named with --only, make_train (`make train` end to end against an earlier commit) and runtime (each
host-tuning knob of the `runtime` config section on against off). A row is one named figure: value, unit,
the two things compared (`a` vs `b`, measured in this run) and details; the
machine is recorded once per file and named on every row. A section that
fails is recorded as an error row and the run exits non-zero.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import math
import os
import pathlib
import resource
import sys
import time
import traceback

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402
from nsjax import io  # noqa: E402

SECTIONS = {  # name -> module
    "metrics": "bench_metrics_rows",
    "train": "bench_train",
    "profile": "bench_profile",
    "inference": "bench_inference",
    "reasoning": "bench_reasoning_rows",
    "kbm": "bench_kbm",
    "sim": "bench_sim",
    "memory": "bench_memory",
    "make_train": "bench_make_train",
    "runtime": "bench_runtime",
}
# Asked for by name only (--only): `make train` end to end against an earlier commit, alternately, takes
# ~40 minutes of runs on this 2-core machine (bench_make_train.py).
OPT_IN_SECTIONS = ("make_train", "runtime")  # runtime: each host-tuning knob on vs off (bench_runtime.py)
DEFAULT_SECTIONS = tuple(s for s in SECTIONS if s not in OPT_IN_SECTIONS)
# The quick mode's sections: memory runs `nsjax train` and `nsjax eval` over
# 6,019 frames as children (minutes by nature), so only full and tiny runs do.
QUICK_SECTIONS = ("metrics", "train", "inference", "reasoning", "kbm", "sim")
RESULTS = C.REPO / "benchmarks" / "results.json"
QUICK_RESULTS = C.REPO / "benchmarks" / "results-quick.json"
REPORT = C.REPO / "BENCHMARKS.md"
BEGIN, END = "<!-- results:begin (written by benchmarks/run.py) -->", "<!-- results:end -->"


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its finished children so far."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


MAX_LOAD = 1.5  # 1-minute load average above which ratios are not trusted (2 cores: other jobs skew each side)


def run_sections(names, *, quick: bool, tiny: bool = False, cpu: dict | None = None) -> tuple[list[dict], dict]:
    """(rows, wall seconds per section); `cpu`, if given, receives the CPU seconds per section.

    Every row records the load average before and after its section, so a
    reader sees what else ran while it was measured."""
    rows, seconds = [], {}
    for name in names:
        load_before = round(os.getloadavg()[0], 2)
        t0, c0 = time.perf_counter(), _cpu_s()
        C.log(f"section {name} ...")
        try:
            got = importlib.import_module(SECTIONS[name]).run(quick=quick, tiny=tiny)
        except Exception as e:  # record and go on: one broken section must not hide the others
            traceback.print_exc()
            got = [
                {
                    "name": f"{name}_error",
                    "value": float("nan"),
                    "unit": "",
                    "a": "",
                    "b": "",
                    "error": f"{type(e).__name__}: {e}",
                }
            ]
        seconds[name] = round(time.perf_counter() - t0, 1)
        if cpu is not None:
            cpu[name] = round(_cpu_s() - c0, 1)
        load_after = round(os.getloadavg()[0], 2)
        for r in got:
            r["section"] = name
            r["load_before"], r["load_after"] = load_before, load_after
        rows += got
        C.log(f"section {name}: {seconds[name]:.0f} s")
    return rows, seconds


def _fmt(v) -> str:
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    a = abs(v)
    return f"{v:.3g}" if a < 1000 else f"{v:,.0f}"


def table(rows: list[dict]) -> str:
    """Markdown table: figure, value, unit, a vs b (with their own values where the row has them)."""
    lines = ["| figure | value | unit | a | b | a, b values |", "|---|---:|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['name']} | error | | {r['error'][:120]} | | |")
            continue
        ab = ""
        if "a_value" in r:
            ab = f"{_fmt(r['a_value'])} vs {_fmt(r['b_value'])} {r.get('unit_ab', '')}"
        elif "p50_ms" in r:
            ab = f"p50 {_fmt(r['p50_ms'])} ms, p99 {_fmt(r['p99_ms'])} ms"
        if r.get("spread"):  # rows measured in rounds: the value is the median round's
            ab += f"; median of {len(r.get('ratios') or r.get('fractions') or [])} rounds, spread {_fmt(r['spread'][0])}-{_fmt(r['spread'][1])}"
        lines.append(f"| {r['name']} | {_fmt(r['value'])} | {r['unit']} | {r['a']} | {r['b']} | {ab} |")
    return "\n".join(lines)


def _json(doc: dict) -> str:
    """Strict JSON: a figure not measured (NaN) is written as null."""

    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(doc), indent=1, default=str, allow_nan=False) + "\n"


def rerun_lines(reruns: list) -> list[str]:
    """One line naming the latest rerun of each section whose rows replace the full run's (git keeps the older
    ones), or none."""
    latest = {}
    for r in reruns:
        for section in r["sections"]:
            latest[section] = r
    if not latest:
        return []
    rows = [f"{s} on {r['date']} (load average {r['load_average_1m']})" for s, r in latest.items()]
    return [f"Sections rerun since, whose rows replace the full run's: {'; '.join(rows)}."]


def results_block(doc: dict) -> str:
    m = doc["machine"]
    return "\n".join([
        f"Full run of {doc['date']} on {C.machine_label(m)} (load average {m.get('load_average_1m', '?')} at the start; "
        f"jax {m.get('jax')}, torch {m.get('torch', 'absent')}); {doc['seconds_total']:.0f} s in all "
        f"({', '.join(f'{k} {v:.0f} s' for k, v in doc['seconds'].items())}; CPU seconds, user + system with children: "
        f"{', '.join(f'{k} {v:.0f}' for k, v in doc.get('cpu_seconds', {}).items())}).",
        "",
        *rerun_lines(doc.get("reruns", [])),
        "",
        table(doc["rows"]),
    ])  # fmt: skip


TEMPLATE = """# Benchmarks

Every figure is a ratio (or a latency against a budget) measured side by side
in one run on the same machine: absolute times drift on a shared machine,
ratios hold. `a` is compared against `b`; the value is a / b unless the unit
says otherwise.

## How to rerun

    make bench            # full run: benchmarks/results.json and the table below
    make bench QUICK=1    # routine check, smaller sizes: benchmarks/results-quick.json, this file untouched
    .venv/bin/python benchmarks/run.py --only kbm,inference   # some sections (a full run updates their rows)
    .venv/bin/python benchmarks/run.py --tiny --out runs/bench/tiny.json   # tiny sizes: what tests/test_benchmarks.py runs

The process forces 2 host CPU devices (`--xla_force_host_platform_device_count=2`)
for the 1- vs 2-device figure; the children whose memory is measured run
without it, as `make train` does.

## Results

{block}

## Reading

(Written by hand from the run above.)
"""


def write_report(doc: dict) -> None:
    block = results_block(doc)
    new = io.replace_section(REPORT.read_text(), BEGIN, END, block) if REPORT.is_file() else None
    io.write_text(REPORT, new if new is not None else TEMPLATE.format(block=f"{BEGIN}\n{block}\n{END}"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"short runs of {','.join(QUICK_SECTIONS)} (no torch.compile, LLM or memory); writes results-quick.json",
    )
    p.add_argument("--tiny", action="store_true", help="tiny sizes of every section, no files written (the rot test)")
    p.add_argument("--only", help=f"comma-separated sections of {','.join(SECTIONS)}")
    p.add_argument("--no-write", action="store_true", help="print only")
    p.add_argument(
        "--report", action="store_true", help="only rewrite BENCHMARKS.md's table from benchmarks/results.json"
    )
    p.add_argument("--out", type=pathlib.Path, help="write the results here instead (and leave BENCHMARKS.md alone)")
    p.add_argument(
        "--max-load",
        type=float,
        default=MAX_LOAD,
        help=f"1-minute load average at the start above which the machine counts as busy: its ratios are "
        f"printed, marked, but not written to BENCHMARKS.md or results.json (default {MAX_LOAD})",
    )
    args = p.parse_args(argv)
    if args.report:
        write_report(json.loads(RESULTS.read_text()))
        print(f"bench: wrote {REPORT.relative_to(C.REPO)} from {RESULTS.relative_to(C.REPO)}")
        return 0
    names = args.only.split(",") if args.only else list(QUICK_SECTIONS if args.quick else DEFAULT_SECTIONS)
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        p.error(f"unknown section(s) {unknown}; known: {', '.join(SECTIONS)}")
    C.force_two_devices()  # before jax starts: the train section's 2-device mesh (children of `memory` drop it)
    m = C.machine()
    busy = m.get("load_average_1m", 0.0) > args.max_load
    if busy:
        C.log(
            f"machine busy: load average {m['load_average_1m']} > {args.max_load} at the start; the ratios below "
            "are marked and no ratio is written to BENCHMARKS.md or benchmarks/results.json"
        )
    t0 = time.perf_counter()
    cpu: dict = {}
    rows, seconds = run_sections(names, quick=args.quick, tiny=args.tiny, cpu=cpu)
    label = C.machine_label(m)
    tables = [r.pop("table_md") for r in rows if "table_md" in r]  # the profile's own table (bench_profile.py)
    for r in rows:
        r["machine"] = label
    mode = "tiny" if args.tiny else ("quick" if args.quick else "full")
    doc = {"date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"), "mode": mode,
           "machine": m, "seconds": seconds, "seconds_total": round(time.perf_counter() - t0, 1), "cpu_seconds": cpu,
           "load_average_1m_end": round(os.getloadavg()[0], 2), "busy": busy, "max_load": args.max_load,
           "rows": rows}  # fmt: skip
    print(table(rows))
    if busy:
        print(
            f"bench: MACHINE BUSY (load average {m['load_average_1m']} > {args.max_load} at the start): these ratios "
            "measure the load as much as nsjax"
        )
    print(f"\nbench: {len(rows)} figures in {doc['seconds_total']:.0f} s on {label} (load average {m.get('load_average_1m')} at "
          f"the start, {doc['load_average_1m_end']} at the end); per section: "
          + ", ".join(f"{k} {seconds[k]:.0f} s wall / {cpu[k]:.0f} s CPU" for k in seconds))  # fmt: skip
    if args.out:
        io.write_text(args.out, _json(doc))
        print(f"bench: wrote {args.out}")
    elif busy and not (args.no_write or args.tiny or args.quick):
        print(
            "bench: wrote nothing (busy machine); rerun when the load average is below "
            f"{args.max_load}, or pass --max-load to override"
        )
    elif not (args.no_write or args.tiny):
        out = QUICK_RESULTS if args.quick else RESULTS
        if not args.quick and args.only:  # a partial full run updates its rows in results.json
            old = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"rows": [], "seconds": {}}
            doc["rows"] = [r for r in old["rows"] if r.get("section") not in names] + rows
            doc["seconds"] = {**old.get("seconds", {}), **seconds}
            doc["cpu_seconds"] = {**old.get("cpu_seconds", {}), **cpu}
            if "date" in old:  # the file stays the full run of its date, with these sections rerun later
                doc["reruns"] = old.get("reruns", []) + [{"date": doc["date"], "sections": names,
                                                          "load_average_1m": m.get("load_average_1m")}]  # fmt: skip
                doc["date"], doc["machine"] = (
                    old["date"],
                    {**m, "load_average_1m": old["machine"].get("load_average_1m")},
                )
            doc["seconds_total"] = round(sum(doc["seconds"].values()), 1)
            order = list(SECTIONS)
            doc["rows"].sort(key=lambda r: order.index(r["section"]) if r.get("section") in order else len(order))
        io.write_text(out, _json(doc))
        print(f"bench: wrote {out.relative_to(C.REPO)}")
        if not args.quick:
            write_report(doc)
            print(f"bench: wrote {REPORT.relative_to(C.REPO)}")
            if tables:
                import bench_profile

                io.write_section(REPORT, bench_profile.BEGIN, bench_profile.END, tables[0])
                print(f"bench: wrote the train-step profile table to {REPORT.relative_to(C.REPO)}")
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    C.reexec_with_huge_pages()
    sys.exit(main())
