"""Per-frame latency at batch 1: the planner alone, and decide + plan, against real-time budgets.

    .venv/bin/python benchmarks/bench_inference.py [--quick]

Frames are the synthetic store's keyframes (default config: 64 agents, 96
polylines), one at a time. "Planner alone" is host sample -> jit forward
(`deterministic=True`, precomputed decision) -> the chosen plan back on the
host. "Decide + plan" first turns the frame into the scene contract
(`scene_from_sample`), decides it with a `Reasoner` (template extractor:
facts, rules, validation, Clingo), then plans with that decision. The
budgets: nuScenes keyframes arrive at 2 Hz (500 ms), the paper reports
10 FPS (100 ms); headroom = budget / p99.
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402

BUDGET_2HZ_MS = 500.0  # ms, nuScenes keyframe interval
BUDGET_PAPER_MS = 100.0  # ms, the paper's 10 FPS


def make_forward(model):
    import jax
    from flax import nnx

    graphdef, state = nnx.split(model)

    @jax.jit
    def forward(state, sample, decision):
        return nnx.merge(graphdef, state)(sample, decision, deterministic=True).chosen

    return lambda sample, decision: np.asarray(forward(state, sample, decision))


def _one(tree):
    import jax

    return jax.tree.map(lambda x: np.asarray(x)[None], tree)


def run(*, quick: bool = False, tiny: bool = False) -> list[dict]:
    from nsjax import types
    from nsjax.data.store import open_store
    from nsjax.reasoning import Reasoner, scene_from_sample
    from nsjax.data.decisions import load_decisions
    from nsjax import model as model_lib

    frames = 10 if tiny else (100 if quick else 400)
    config = C.bench_config(tiny=tiny)
    store_dir, decisions_dir = C.synthetic_inputs(scenes=2 if tiny else C.SYNTH_SCENES,
                                                  seconds=12.0 if tiny else C.SYNTH_SECONDS, config=config)  # fmt: skip
    store = open_store(store_dir)
    table = load_decisions(decisions_dir)
    forward = make_forward(model_lib.build_model(config, model_lib.fit_anchors(config, store_dir)))
    samples = [store.sample(i % len(store)) for i in range(frames)]
    tokens = np.asarray(store.tokens)
    reasoner = Reasoner(config.reasoning, "template")

    def stored_decision(i):
        a, s, t, found = table.lookup(tokens[[i % len(store)]])
        return types.Decision(action=a, speed=s, tier=t, valid=found)

    def decide(sample):
        d = reasoner.decide(scene_from_sample(sample), trace_facts=False)
        a, s, t = d.codes
        return types.Decision(action=np.array([a], np.int32), speed=np.array([s], np.int32),
                              tier=np.array([t], np.int32), valid=np.array([True]))  # fmt: skip

    forward(_one(samples[0]), stored_decision(0))  # compile
    decide(samples[0])  # first grounding
    plan_t, full_t = np.empty(frames), np.empty(frames)
    for i, sample in enumerate(samples):  # interleaved, so both see the same machine load
        dec = stored_decision(i)
        t0 = time.perf_counter()
        forward(_one(sample), dec)
        plan_t[i] = time.perf_counter() - t0
        t0 = time.perf_counter()
        forward(_one(sample), decide(sample))
        full_t[i] = time.perf_counter() - t0
    plan, full = C.pct_ms(plan_t), C.pct_ms(full_t)
    C.log(f"inference: planner p50 {plan['p50_ms']:.2f} p99 {plan['p99_ms']:.2f} ms; decide+plan p50 {full['p50_ms']:.2f} "
          f"p99 {full['p99_ms']:.2f} ms")
    rows = []
    for name, what, p in (("planner", "planner alone, batch 1", plan), ("decide_plan", "decide + plan, batch 1", full)):
        for budget, ms, label in (("10fps", BUDGET_PAPER_MS, "paper's 10 FPS budget (100 ms)"),
                                  ("2hz", BUDGET_2HZ_MS, "nuScenes 2 Hz keyframe budget (500 ms)")):  # fmt: skip
            rows.append(C.row(f"inference_{name}_headroom_{budget}", ms / p["p99_ms"], "x", a=label,
                              b=f"{what}, p99 latency (ms)", **p, frames=frames))  # fmt: skip
    rows.append(C.row("inference_decide_plan_vs_planner", full["p50_ms"] / plan["p50_ms"], "x",
                      a="decide + plan p50 (ms)", b="planner alone p50 (ms)", a_value=full["p50_ms"], b_value=plan["p50_ms"],
                      unit_ab="ms"))  # fmt: skip
    return rows


if __name__ == "__main__":
    sys.exit(C.section_main(run, __doc__))
