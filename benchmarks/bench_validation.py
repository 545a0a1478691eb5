"""Benchmark of rule validation (nsjax/reasoning/validate.py): cost per rule set and the bounds on bad input.

  .venv/bin/python benchmarks/bench_validation.py [--repeats 300]

1. Cost per rule set: the template extractor's rules of random scenes, validated
   cold (the per-text memo cleared: every statement goes through Clingo's parser
   and the whitelist) and warm (memo filled, as for rules that repeat across
   frames; `Reasoner` also caches whole rule sets). Median over --repeats.
2. Bounds: a 120 KB text of `%* ` (unterminated block comments) with the size cap
   lifted, and an 8.4 MB file of invalid rules, capped (default config) and with
   the caps lifted; seconds and the number of rejections reported.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from nsjax.reasoning import Reasoner  # noqa: E402
from nsjax.reasoning import config as rconfig  # noqa: E402
from nsjax.reasoning import validate  # noqa: E402


def _scene(rng: np.random.Generator) -> dict:
    objects = [
        {
            "category": str(rng.choice(["vehicle", "pedestrian", "cyclist", "barrier"])),
            "x": float(rng.uniform(-5, 50)),
            "y": float(rng.uniform(-8, 8)),
            "vx": float(rng.uniform(-3, 10)),
            "vy": float(rng.uniform(-1, 1)),
        }
        for _ in range(rng.integers(3, 20))
    ]
    return {
        "ego": {"speed": float(rng.uniform(0, 14)), "command": str(rng.choice(["left", "right", "straight"]))},
        "objects": objects,
        "map": {},
    }


def rule_sets(n: int) -> list[list[str]]:
    r = Reasoner(rconfig.get_section(), "template")
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        sc, facts, _ = r.encode(_scene(rng))
        out.append(list(r.extract(sc, facts).rules))
    return out


def cost(sets: list[list[str]], repeats: int) -> dict:
    cfg = rconfig.get_section()
    cold, warm = [], []
    for i in range(repeats):
        rules = sets[i % len(sets)]
        validate._PARSED.clear()
        t0 = time.perf_counter()
        validate.validate_rules(rules, cfg)
        t1 = time.perf_counter()
        validate.validate_rules(rules, cfg)
        t2 = time.perf_counter()
        cold.append((t1 - t0) * 1e3)
        warm.append((t2 - t1) * 1e3)
    n_rules = float(np.mean([len(s) for s in sets]))
    return {"rules_per_set": n_rules, "cold_ms": float(np.median(cold)), "warm_ms": float(np.median(warm))}


def bounds() -> list[tuple[str, float, int]]:
    capped = rconfig.get_section()
    lifted = rconfig.get_section()
    lifted.max_rule_text_chars = 10**9
    lifted.max_statements = 10**9
    comments = "%* " * 40_000
    invalid = "suggestion(fly, fast, comfort) :- lead(I), zebra(I).\n" * 160_000  # 8.5 MB
    rows = []
    for name, text, cfg in (
        ("120 KB '%* ', caps lifted", comments, lifted),
        ("8.5 MB invalid rules, default caps", invalid, capped),
        ("8.5 MB invalid rules, caps lifted (scan only, first 64 parsed)", invalid, _statements_capped(lifted)),
    ):
        t0 = time.perf_counter()
        v = validate.validate_rules(text, cfg)
        rows.append((name, time.perf_counter() - t0, len(v.rejected)))
    return rows


def _statements_capped(cfg):
    c = rconfig.get_section()
    c.max_rule_text_chars = cfg.max_rule_text_chars
    return c


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=300)
    args = p.parse_args()
    c = cost(rule_sets(50), args.repeats)
    print(
        f"validation per rule set ({c['rules_per_set']:.1f} template rules): cold {c['cold_ms']:.3f} ms "
        f"(Clingo parser + whitelist), warm {c['warm_ms']:.3f} ms (memo); ratio {c['cold_ms'] / c['warm_ms']:.1f}x"
    )
    for name, seconds, n in bounds():
        print(f"{name}: {seconds:.3f} s, {n} rejection(s) reported")
    return 0


if __name__ == "__main__":
    sys.exit(main())
