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

The batched online loop decides each frame of a batch, then plans the
batch: its frames/s against planning the same batches alone. It is timed
here, not in every `nsjax eval`, so an evaluation spends its time on the
metrics and a throughput figure is measured beside the others it compares to.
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


def loop_throughput(config, model, store, *, frames: int, batch_size: int) -> dict:
    """Frames/s of the online loop on the first `frames` frames: decide each frame, then plan the batch.

    The reasoner (config.reasoning, the template extractor) is warmed up on
    one frame and the planner compiled before the clock starts.
    """
    from nsjax import types
    from nsjax.evaluate import predict
    from nsjax.evaluate.scoring import decisions_from_codes, plan_all, take
    from nsjax.reasoning import Reasoner, scene_from_sample

    n = min(int(frames), len(store))
    reasoner = Reasoner(config.reasoning, "template")
    samples = store.samples(np.arange(n))
    reasoner.decide(scene_from_sample(store.sample(0)), trace_facts=False)
    forward = predict.make_forward(model)
    first = slice(0, min(n, batch_size))
    dummy = types.Decision(*(np.zeros(n, np.int32),) * 3, valid=np.ones(n, bool))
    plan_all(model, take(samples, first), take(dummy, first), batch_size=batch_size, forward=forward)  # compile
    reason_s = plan_s = 0.0
    for s in range(0, n, batch_size):
        idx = np.arange(s, min(s + batch_size, n))
        t0 = time.perf_counter()
        scenes = [scene_from_sample(store.sample(int(i))) for i in idx]
        codes = np.array([reasoner.decide(scene, trace_facts=False).codes for scene in scenes], np.int32).T
        t1 = time.perf_counter()
        for _ in predict.plan_batches(model, [(take(samples, idx), decisions_from_codes(codes))], batch_size=batch_size,
                                      forward=forward):  # fmt: skip
            pass
        plan_s += time.perf_counter() - t1
        reason_s += t1 - t0
    return {
        "frames": n,
        "batch_size": batch_size,
        "loop_frames_per_s": n / (reason_s + plan_s),
        "planner_frames_per_s": n / plan_s,
        "reasoning_ms_per_frame": 1e3 * reason_s / n,
    }


def loop_row(loop: dict) -> dict:
    """The batched loop's frames/s against its planner's alone (a ratio below 1: the reasoning's share)."""
    return C.row("inference_batched_loop_vs_planner", loop["loop_frames_per_s"] / loop["planner_frames_per_s"], "x",
                 a=f"decide each frame, then plan the batch of {loop['batch_size']} (frames/s)",
                 b="plan the same batches alone (frames/s)", a_value=loop["loop_frames_per_s"],
                 b_value=loop["planner_frames_per_s"], unit_ab="frames/s",
                 reasoning_ms_per_frame=loop["reasoning_ms_per_frame"], frames=loop["frames"])  # fmt: skip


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
    model = model_lib.build_model(config, model_lib.fit_anchors(config, store_dir))
    forward = make_forward(model)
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
    C.log(
        f"inference: planner p50 {plan['p50_ms']:.2f} p99 {plan['p99_ms']:.2f} ms; decide+plan p50 {full['p50_ms']:.2f} "
        f"p99 {full['p99_ms']:.2f} ms"
    )
    rows = []
    for name, what, p in (("planner", "planner alone, batch 1", plan), ("decide_plan", "decide + plan, batch 1", full)):
        for budget, ms, label in (("10fps", BUDGET_PAPER_MS, "paper's 10 FPS budget (100 ms)"),
                                  ("2hz", BUDGET_2HZ_MS, "nuScenes 2 Hz keyframe budget (500 ms)")):  # fmt: skip
            rows.append(C.row(f"inference_{name}_headroom_{budget}", ms / p["p99_ms"], "x", a=label,
                              b=f"{what}, p99 latency (ms)", **p, frames=frames))  # fmt: skip
    rows.append(C.row("inference_decide_plan_vs_planner", full["p50_ms"] / plan["p50_ms"], "x",
                      a="decide + plan p50 (ms)", b="planner alone p50 (ms)", a_value=full["p50_ms"], b_value=plan["p50_ms"],
                      unit_ab="ms"))  # fmt: skip
    loop = loop_throughput(config, model, store, frames=16 if tiny else 256, batch_size=8 if tiny else 64)
    C.log(
        f"inference: batched loop {loop['loop_frames_per_s']:.0f} frames/s, planner in it "
        f"{loop['planner_frames_per_s']:.0f} frames/s, reasoning {loop['reasoning_ms_per_frame']:.2f} ms/frame"
    )
    rows.append(loop_row(loop))
    return rows


if __name__ == "__main__":
    sys.exit(C.section_main(run, __doc__))
