"""`make train` end to end: this checkout against an earlier commit, run alternately on one host.

    .venv/bin/python benchmarks/run.py --only make_train     # its rows into results.json and BENCHMARKS.md
    .venv/bin/python benchmarks/bench_make_train.py [--base REV] [--rounds N]   # printed only

Each contender runs what `make train` runs (`nsjax train --config
experiments/default.py --workdir <fresh directory>`) from its own tree: this
checkout, and a detached git worktree of the base commit (removed afterwards)
with PYTHONPATH on it, both with this venv's Python and packages. The
environment is a fresh shell's: the forced device count of `run.py` and the
huge-pages tunable are taken out, so each commit maps its memory as its own
`make train` did (this checkout re-executes itself with the tunable,
nsjax/runtime/host_memory.py; the base may predate that). Round k runs this checkout
first when k is even and the base first when it is odd (this, base, base,
this, ...), so a host whose speed drifts meets both alike; the figure is the
median round's ratio of the base's wall time to this checkout's, with the
spread over rounds. Wall seconds are the child's, from start to exit (Python
start-up and imports included); CPU seconds are user + system of it and its
children (the simulation workers). Each run's validation L2 and collision
averages are read from its output, so a faster run that trains a different
planner shows.

The default base, 1b7e38b, is the last commit before the train-step issue's
speed work whose README measured `make train` on a quiet machine (5 min 15 s;
the issue quotes 5 min 8 s): the same data and recipe as the issue's
measurement. A run takes minutes, so this section is not part of `make bench`'s
default sections; ask for it with `--only make_train`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402
from nsjax.runtime import host_memory  # noqa: E402

BASE = "1b7e38b"
TRAIN_ARGS = ("train", "--config", "experiments/default.py")  # what `make train` runs (Makefile), with --workdir
ROUNDS = 3  # a median of 3 rounds, as the train-step ratios (bench_train.py)
RUN_TIMEOUT_S = 1800.0
_LAST_NUMBER = re.compile(r"(-?\d+(?:\.\d+)?)\s*$")


def fresh_env(environ) -> dict:
    """`environ` as a fresh shell would have it: without run.py's forced device count (`plain_env`) and without the
    huge-pages tunable or its opt-out (this checkout's `nsjax` then sets the tunable itself, as under `make train`)."""
    env = host_memory.without_huge_pages(C.plain_env(environ))
    del env[host_memory.OPT_OUT_ENV]  # without_huge_pages sets it for its own baselines
    return env


def schedule(rounds: int) -> list[tuple[int, str]]:
    """(round, contender) in running order: round k runs "checkout" first when k is even, "base" first when odd."""
    pair = ("checkout", "base")
    return [(k, tag) for k in range(rounds) for tag in (pair if k % 2 == 0 else pair[::-1])]


def read_output(text: str) -> dict:
    """From `nsjax train`'s output: the validation L2 and collision averages (the last column of the eval table)
    and the run's own wall-time line; None where a line is missing."""
    found = {"l2_avg_m": None, "collision_avg_pct": None, "wall_time_line": None}
    for line in text.replace("\r", "\n").splitlines():
        s = line.strip()
        key = "l2_avg_m" if s.startswith("L2 (m)") else "collision_avg_pct" if s.startswith("Col. (%)") else None
        if key and (m := _LAST_NUMBER.search(s)):
            found[key] = float(m.group(1))
        elif "wall time" in s and s.startswith("nsjax train:"):
            found["wall_time_line"] = s.removeprefix("nsjax train:").strip()
    return found


@dataclasses.dataclass
class Run:
    """One contender's run: wall and CPU seconds, the 1-minute load average before and after, what it printed."""

    contender: str
    round: int
    wall_s: float
    cpu_s: float
    load_before: float
    load_after: float
    l2_avg_m: float | None
    collision_avg_pct: float | None
    wall_time_line: str | None


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_once(
    contender: str, k: int, tree: pathlib.Path, *, train_args=TRAIN_ARGS, timeout: float = RUN_TIMEOUT_S
) -> Run:
    """`python -m nsjax.cli <train_args> --workdir <fresh>` from `tree`, its nsjax first on the path."""
    env = fresh_env(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(tree)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    with tempfile.TemporaryDirectory(prefix=f"nsjax-make-train-{contender}-") as workdir:
        cmd = [sys.executable, "-m", "nsjax.cli", *train_args, "--workdir", workdir]
        load_before, cpu0, t0 = round(os.getloadavg()[0], 2), _children_cpu_s(), time.perf_counter()
        proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=timeout)
        wall, cpu = time.perf_counter() - t0, _children_cpu_s() - cpu0
    if proc.returncode:
        tail = (proc.stdout + proc.stderr)[-2000:]
        raise RuntimeError(f"{contender} ({tree}): {' '.join(cmd[1:5])} ... exited {proc.returncode}:\n{tail}")
    return Run(contender=contender, round=k, wall_s=round(wall, 2), cpu_s=round(cpu, 2), load_before=load_before,
               load_after=round(os.getloadavg()[0], 2), **read_output(proc.stdout + proc.stderr))  # fmt: skip


@contextlib.contextmanager
def worktree(rev: str, *, repo: pathlib.Path = C.REPO):
    """A detached git worktree of `rev` in a temporary directory; removed (and pruned) afterwards."""
    parent = pathlib.Path(tempfile.mkdtemp(prefix="nsjax-base-"))
    tree = parent / "tree"
    git = ["git", "-C", str(repo)]
    subprocess.run(git + ["worktree", "add", "--detach", "--quiet", str(tree), rev], check=True, capture_output=True,
                   text=True)  # fmt: skip
    try:
        yield tree
    finally:
        subprocess.run(git + ["worktree", "remove", "--force", str(tree)], capture_output=True)
        subprocess.run(git + ["worktree", "prune"], capture_output=True)
        shutil.rmtree(parent, ignore_errors=True)


def commit_of(rev: str, *, repo: pathlib.Path = C.REPO) -> str:
    out = subprocess.run(
        ["git", "-C", str(repo), "rev-parse", "--short", rev], check=True, capture_output=True, text=True
    )
    return out.stdout.strip()


def checkout_label(repo: pathlib.Path = C.REPO) -> str:
    """HEAD's short hash, marked where tracked files differ from it (what ran is then not that commit)."""
    dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"], check=True,
                           capture_output=True, text=True).stdout.strip()  # fmt: skip
    return commit_of("HEAD", repo=repo) + (" with uncommitted changes" if dirty else "")


def measure(*, base: str = BASE, rounds: int = ROUNDS, train_args=TRAIN_ARGS, repo: pathlib.Path = C.REPO) -> dict:
    """Every run of `schedule(rounds)`, and per round the base's wall time over this checkout's."""
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    runs = []
    with worktree(base, repo=repo) as base_tree:
        trees = {"checkout": repo, "base": base_tree}
        for k, contender in schedule(rounds):
            C.log(f"make_train: round {k + 1}/{rounds}, {contender} ...")
            runs.append(run_once(contender, k, trees[contender], train_args=train_args))
            C.log(
                f"make_train: round {k + 1}/{rounds}, {contender}: {runs[-1].wall_s:.1f} s wall, {runs[-1].cpu_s:.0f} s CPU"
            )
    wall = {(r.round, r.contender): r.wall_s for r in runs}
    ratios = [wall[k, "base"] / wall[k, "checkout"] for k in range(rounds)]
    return {"base": commit_of(base, repo=repo), "checkout": checkout_label(repo), "rounds": rounds,
            "runs": [dataclasses.asdict(r) for r in runs], "ratios": [round(x, 4) for x in ratios]}  # fmt: skip


def rows_of(result: dict) -> list[dict]:
    """The wall-time speed-up (the median round's ratio; the lower middle one of an even count, so the value is one
    round's a / b) and the CPU seconds' ratio (medians over rounds)."""
    runs, ratios = result["runs"], np.asarray(result["ratios"])
    med = lambda contender, key: float(np.median([r[key] for r in runs if r["contender"] == contender]))
    median_round = int(np.argsort(ratios)[(len(ratios) - 1) // 2])
    wall = {r["contender"]: r["wall_s"] for r in runs if r["round"] == median_round}
    base_name = f"`make train` at {result['base']}"
    here = f"`make train` at {result['checkout']} (this checkout)"
    detail = {"runs": runs, "ratios": result["ratios"], "median_round": median_round + 1}
    if len(ratios) > 1:
        detail["spread"] = [float(ratios.min()), float(ratios.max())]
    return [
        C.row("make_train_speedup_vs_base", float(ratios[median_round]), "x", a=f"{base_name} (s wall)", b=f"{here} (s wall)",
              a_value=wall["base"], b_value=wall["checkout"], unit_ab="s", **detail),
        C.row("make_train_cpu_base_vs_checkout", med("base", "cpu_s") / med("checkout", "cpu_s"), "x",
              a=f"{base_name} (CPU s, user + system with children)", b=f"{here} (CPU s)",
              a_value=med("base", "cpu_s"), b_value=med("checkout", "cpu_s"), unit_ab="s"),
    ]  # fmt: skip


def run(*, quick: bool = False, tiny: bool = False) -> list[dict]:
    """run.py's entry point: ROUNDS rounds (1 with `quick`). There is no tiny size: the figure is `make train` itself."""
    if tiny:
        raise ValueError("make_train has no tiny size (it times `make train` itself); run it with --only make_train")
    return rows_of(measure(rounds=1 if quick else ROUNDS))


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", default=BASE, help=f"the commit to compare against (default {BASE})")
    p.add_argument("--rounds", type=int, default=ROUNDS, help=f"rounds of one run each (default {ROUNDS})")
    args = p.parse_args(argv)
    result = measure(base=args.base, rounds=args.rounds)
    for r in result["runs"]:
        print(
            f"round {r['round'] + 1} {r['contender']:8s} {r['wall_s']:8.1f} s wall {r['cpu_s']:7.0f} s CPU  load "
            f"{r['load_before']}-{r['load_after']}  L2 Avg. {r['l2_avg_m']} m, Col. {r['collision_avg_pct']} %"
        )
    for row in rows_of(result):
        print(
            f"{row['name']}: {row['value']:.3f} {row['unit']} ({row['a_value']} vs {row['b_value']} {row['unit_ab']})"
        )
    return 0


if __name__ == "__main__":
    C.reexec_with_huge_pages()
    sys.exit(main())
