"""Per-part profile of one train step, nsjax and the PyTorch port side by side.

    .venv/bin/python benchmarks/bench_profile.py [--repeats 10] [--tiny] [--max-load 1.5]
    .venv/bin/python benchmarks/run.py --only profile          # the same, as a section of `make bench`

`make train`'s config and the same host batch on both sides (the train
benchmark's synthetic store). The parts are the model's named scopes
(`nsjax.model` for JAX, `torch_planner.PARTS` for PyTorch): ego, agent and
polyline encoders, scene (self-)attention, decoder attention, heads (action,
speed and decision embedder, the control / residual / score MLPs, the CTRA
prior), bicycle model (bounded controls, RK2 rollout, residual), losses,
optimizer (clipping, AdamW, the logged norms) and host work (drawing a batch
from the grain pipeline and handing it to the framework).

How each side is measured:
- nsjax: XLA fuses across scopes, so one compiled step has no per-scope
  times. Each part is instead jit-compiled on its own and timed on the same
  batch's real inputs (the activations of the parts before it): its forward,
  and its forward + backward (`jax.vjp` with a fixed cotangent, gradients
  for its parameters and its activation inputs), the backward being the
  difference. "heads" is the decoder (`Planner.decode`) minus the bicycle
  model timed alone. The whole compiled train step is timed too: its gap
  to the sum of parts is what fusion across parts saves (or dispatch costs).
- PyTorch: `torch.profiler` over whole eager train steps. Forward time is
  each `record_function` scope's; the backward of every autograd node is
  charged to the scope whose forward op created it (the profiler's sequence
  numbers link the two); what the autograd engine spends outside the nodes
  is its own row.

Milliseconds per step are medians over repeats. The table goes to
BENCHMARKS.md (between its profile markers) only when the 1-minute load
average at the start is at most `--max-load` (run.py's gate): on a busy
machine it is printed, marked, and nothing is written.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import functools
import json
import os
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402

PARTS = ("ego_encoder", "agent_encoder", "polyline_encoder", "scene_attention", "decoder_attention", "heads",
         "bicycle_model", "losses", "optimizer", "host")  # fmt: skip
REPORT = C.REPO / "BENCHMARKS.md"
BEGIN, END = "<!-- profile:begin (written by benchmarks/bench_profile.py) -->", "<!-- profile:end -->"


def _median_ms(fn, repeats: int) -> float:
    return float(np.median(C.times(fn, repeats=repeats, warmup=1))) * 1e3


# --- nsjax ------------------------------------------------------------------------------------------


def _floats(tree):
    """The inexact (differentiable) leaves of a pytree, as a list."""
    import jax
    import jax.numpy as jnp

    return [x for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)]


def _time_part(fn, graphdef, params, rest, acts, data, *, repeats: int, options: dict | None = None) -> dict:
    """Forward and forward + backward ms of fn(model, acts, data) -> float pytree, compiled with the XLA
    compile `options` of the train step.

    The backward is the vector-Jacobian product with a fixed cotangent (the
    forward's own outputs), for the model's parameters and for `acts`, taken
    as the train step takes its gradients (`nnx.value_and_grad` of a model
    merged under jit, so its dropout RNG state is traced at that level).
    """
    import jax
    import jax.numpy as jnp
    from flax import nnx

    fwd = jax.jit(lambda p, r, a, d: _floats(fn(nnx.merge(graphdef, p, r), a, d)), compiler_options=options)
    cotangent = fwd(params, rest, acts, data)

    @functools.partial(jax.jit, compiler_options=options)
    def fwd_bwd(p, r, a, d, ct):
        def scalar(model, a_):
            out = _floats(fn(model, a_, d))
            return sum(jnp.vdot(o, c) for o, c in zip(out, ct)), out

        grad_fn = nnx.value_and_grad(scalar, argnums=(nnx.DiffState(0, nnx.Param), 1), has_aux=True)
        (_, out), grads = grad_fn(nnx.merge(graphdef, p, r), a)
        # One scalar from all gradients: every real gradient is computed, while the zeros of the parameters
        # the part does not use fold away instead of being written out as a copy of the whole model.
        return out, sum(jnp.sum(g) for g in jax.tree.leaves(grads))

    f = _median_ms(lambda: jax.block_until_ready(fwd(params, rest, acts, data)), repeats)
    fb = _median_ms(lambda: jax.block_until_ready(fwd_bwd(params, rest, acts, data, cotangent)), repeats)
    return {"forward_ms": f, "backward_ms": fb - f, "total_ms": fb}


def jax_profile(config, anchors, batches, *, repeats: int, pipeline_iter, rows_store=None) -> dict:
    """{part: {forward_ms, backward_ms, total_ms}} of the nsjax train step, plus the whole compiled step."""
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from nsjax import losses, model as model_lib
    from nsjax.data import packing
    from nsjax.model import _rows
    from nsjax import optim
    from nsjax.runtime import tuning
    from nsjax.train import loop, step as step_lib
    from nsjax.workdir import state as state_lib

    model = model_lib.build_model(config, anchors)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    mesh = step_lib.make_mesh(1)
    options = tuning.decide(config.runtime).step_compiler_options()  # the parts compile as the train step does
    buckets = config.train.pack_buckets
    host = packing.pack_batch(batches[0], buckets)  # as `nsjax train` packs it: shapes, then rows
    fitted = None if rows_store is None else loop.fit_rows(config, rows_store, groups=1)
    cap = packing.row_capacity(host, fitted)
    batch = step_lib.shard_batch(host.replace(capacity=cap), mesh)
    sample, decision = batch.sample, batch.decision
    out = {}

    def run(fn, *args):  # fn(model, *args) under jit, the model merged inside (its RNG state is traced there)
        return jax.jit(lambda p, r, *a: fn(nnx.merge(graphdef, p, r), *a))(params, rest, *args)

    def t(fn, acts, data):  # fn(model, acts, data) timed as a part
        return _time_part(fn, graphdef, params, rest, acts, data, repeats=repeats, options=options)

    # Real activations of the batch, in the model's order (dropout on, as in training).
    ego, tokens, valid = run(lambda m, s: m.encoder.input_tokens(s, cap), sample)
    layout = None
    if cap is not None:  # the scene's valid tokens as packed rows, what the scene and decoder parts then work on
        layout = jax.jit(lambda v: _rows.row_layout(v, groups=cap.groups, capacity=cap.tokens))(valid)
        tokens = jax.jit(_rows.gather_rows)(tokens, layout)
    mixed = run(lambda m, x, v, lay: m.encoder.mix_scene(x, v, deterministic=False, layout=lay), tokens, valid, layout)
    q_plan = run(
        lambda m, e, x, v, lay: m.encoder.decode_modes(e, x, v, deterministic=False, layout=lay),
        ego,
        mixed,
        valid,
        layout,
    )
    start = model_lib.start_state(sample, use_ego_status=config.model.use_ego_status)

    out["ego_encoder"] = t(lambda m, a, s: m.encoder.ego_token(s), (), sample)
    out["agent_encoder"] = t(lambda m, a, s: m.encoder.agent_tokens(s.agents), (), sample)
    out["polyline_encoder"] = t(lambda m, a, s: m.encoder.polyline_tokens(s.map, cap)[0], (), sample)
    out["scene_attention"] = t(
        lambda m, a, d: m.encoder.mix_scene(a, d[0], deterministic=False, layout=d[1]), tokens, (valid, layout)
    )
    out["decoder_attention"] = t(
        lambda m, a, d: m.encoder.decode_modes(a[0], a[1], d[0], deterministic=False, layout=d[1]),
        (ego, mixed),
        (valid, layout),
    )

    def decode(m, q, d):
        return m.decode(q, *d).replace(chosen_mode=None)  # an int leaf: not differentiated

    decoder_part = t(decode, q_plan, (start, sample.command, decision))
    kbm_kwargs = dict(model.heads.kbm_kwargs)
    m, h = q_plan.shape[2], config.model.horizon
    raw = jax.random.normal(jax.random.PRNGKey(1), (2, q_plan.shape[0], m, h, 2), jnp.float32) * 0.3
    v0 = jnp.abs(start.speed) + 1.0
    prior = jnp.zeros(v0.shape + (h, 2), jnp.float32) + jnp.asarray([0.1, 0.01], jnp.float32)

    def bicycle(m, a, d):  # kbm_trajectories and the modes' sum, on head outputs of the real shapes
        controls, baseline, residual = model_lib.kbm_trajectories(a[0], a[1], a[2], prior=a[3], **kbm_kwargs)
        return controls, baseline + residual, residual

    out["bicycle_model"] = t(bicycle, (raw[0], raw[1], v0, prior), ())
    out["heads"] = {k: decoder_part[k] - out["bicycle_model"][k] for k in decoder_part}

    plan = run(lambda m, q: m.decode(q, start, sample.command, decision), q_plan)

    def loss(m, plan_floats, d):
        return losses.total_loss(plan_floats.replace(chosen_mode=d[2]), d[0], d[1], config.loss)[0]

    out["losses"] = t(loss, plan.replace(chosen_mode=None), (sample, decision, plan.chosen_mode))

    tx = optim.make_optimizer(config.train)
    _, state = state_lib.init_state(model, tx)
    loss_fn = loop.make_loss_fn(config)

    grad_fn = nnx.grad(lambda m: loss_fn(m, batch)[0], argnums=nnx.DiffState(0, nnx.Param))
    grads = jax.jit(lambda p, r: grad_fn(nnx.merge(graphdef, p, r)))(params, rest)

    @jax.jit
    def optimizer(g, opt_state, p):
        updates, opt_state = tx.update(g, opt_state, p)
        new = optax.apply_updates(p, updates)
        return new, opt_state, optax.tree.norm(g), optax.tree.norm(new), optax.tree.norm(updates)

    ms = _median_ms(lambda: jax.block_until_ready(optimizer(grads, state.opt_state, params)), repeats)
    out["optimizer"] = {"forward_ms": ms, "backward_ms": 0.0, "total_ms": ms}

    def draw():  # what the loop does to each batch before the step
        b = packing.pack_batch(next(pipeline_iter), buckets)
        return step_lib.shard_batch(b.replace(capacity=packing.row_capacity(b, fitted)), mesh)

    host = C.times(lambda: jax.block_until_ready(draw()), repeats=repeats, warmup=3)
    ms = float(np.median(host)) * 1e3
    out["host"] = {"forward_ms": ms, "backward_ms": 0.0, "total_ms": ms}

    train_step = step_lib.make_train_step(graphdef, tx, loss_fn, mesh)
    state = jax.device_put(state, step_lib.replicated(mesh))
    key = jax.random.PRNGKey(0)
    holder = [state]

    def whole():
        holder[0], metrics = train_step(holder[0], batch, key)
        jax.block_until_ready(metrics)

    step_ms = _median_ms(whole, repeats)
    shape = f"A {sample.agents.valid.shape[1]}, P {sample.map.valid.shape[1]} x {sample.map.valid.shape[2]}"
    rows = f"valid tokens in rows ({cap.tokens} tokens, {cap.polylines} polylines)" if cap else "every padded token"
    return {
        "parts": out,
        "step_ms": step_ms,
        "packed_shape": (shape if buckets > 0 else "not packed") + "; " + rows,
        "method": "each part jit-compiled alone: forward, and forward + backward (a vector-Jacobian product)",
    }


# --- PyTorch ----------------------------------------------------------------------------------------


def _scope_of_forward_ops(events, scopes) -> dict:
    """{autograd sequence number: scope} from the forward ops (sequence_nr >= 0) inside each scope's interval."""
    by_thread = collections.defaultdict(list)
    for s in scopes:
        by_thread[s.thread].append((s.time_range.start, s.time_range.end, s.name))
    for v in by_thread.values():
        v.sort()
    seq = {}
    for e in events:
        if e.sequence_nr < 0 or e.name in PARTS or "Backward" in e.name or e.name.startswith("autograd::"):
            continue
        for start, end, name in by_thread.get(e.thread, ()):
            if start <= e.time_range.start and e.time_range.end <= end:
                seq.setdefault(e.sequence_nr, name)
                break
    return seq


def torch_profile(config, anchors, pipeline_iter, *, steps: int) -> dict:
    """{part: {forward_ms, backward_ms, total_ms}} of the PyTorch eager train step under torch.profiler."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    import torch_planner as tp

    torch.manual_seed(0)
    model = tp.TorchPlanner(config.model, anchors)
    model.train()
    c = config.train
    opt = torch.optim.AdamW(model.parameters(), lr=c.learning_rate, betas=(c.b1, c.b2), weight_decay=c.weight_decay)

    def step():
        with tp.scope("host"):
            b = tp.batch_tensors(next(pipeline_iter))
        opt.zero_grad(set_to_none=True)
        loss = tp.total_loss(model(b), b, config.loss, model.k)[0]
        with tp.scope("backward"):
            loss.backward()
        with tp.scope("optimizer"):
            torch.nn.utils.clip_grad_norm_(model.parameters(), c.grad_clip_norm)
            opt.step()

    tp.PROFILE_SCOPES = True
    try:
        for _ in range(3):  # warm-up (the pipeline's first draws too)
            step()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            for _ in range(steps):
                step()
            wall = time.perf_counter() - t0
    finally:
        tp.PROFILE_SCOPES = False
    events = list(prof.events())
    names = set(PARTS) | {"backward"}
    scopes = [e for e in events if e.name in names]
    seq = _scope_of_forward_ops(events, [s for s in scopes if s.name in PARTS])
    fwd, bwd = collections.defaultdict(float), collections.defaultdict(float)
    for s in scopes:
        fwd[s.name] += s.cpu_time_total / 1e3
    # Autograd nodes ("AddmmBackward0", ...) carry the sequence number of the forward op that made them.
    nodes = [e for e in events if e.sequence_nr >= 0 and "Backward" in e.name and not e.name.startswith("autograd::")]
    for e in nodes:
        bwd[seq.get(e.sequence_nr, "backward_unattributed")] += e.cpu_time_total / 1e3
    parts = {}
    for p in PARTS:
        f, b = fwd.get(p, 0.0) / steps, bwd.get(p, 0.0) / steps
        parts[p] = {"forward_ms": f, "backward_ms": b, "total_ms": f + b}
    engine = (fwd["backward"] - sum(bwd.values())) / steps + bwd.get("backward_unattributed", 0.0) / steps
    parts["autograd_engine"] = {"forward_ms": 0.0, "backward_ms": engine, "total_ms": engine}
    return {"parts": parts, "step_ms": wall / steps * 1e3, "threads": torch.get_num_threads(),
            "method": f"torch.profiler over {steps} eager steps, backward nodes charged by sequence number"}  # fmt: skip


# --- the table --------------------------------------------------------------------------------------


def markdown(result: dict) -> str:
    j, t = result["jax"], result["torch"]
    rows = list(PARTS) + ["autograd_engine"]
    jsum = sum(j["parts"][p]["total_ms"] for p in PARTS)
    tsum = sum(t["parts"][p]["total_ms"] for p in rows)
    lines = [
        f"Run of {result['date']} on {result['machine']} (load average {result['load_before']} before, "
        f"{result['load_after']} after; {result['shape']}, nsjax's batch packed to {j.get('packed_shape', 'n/a')} as "
        f"`nsjax train` packs it, PyTorch's padded; PyTorch {t['threads']} threads, XLA the same cores).",
        "",
        "| part | nsjax fwd ms | nsjax bwd ms | nsjax ms | nsjax share | PyTorch fwd ms | PyTorch bwd ms | PyTorch ms | PyTorch share |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for p in rows:
        jp = j["parts"].get(p)
        tp_ = t["parts"][p]
        jcols = (f"{jp['forward_ms']:.2f} | {jp['backward_ms']:.2f} | {jp['total_ms']:.2f} | {jp['total_ms'] / jsum:.1%}"
                 if jp else "- | - | - | -")  # fmt: skip
        lines.append(f"| {p} | {jcols} | {tp_['forward_ms']:.2f} | {tp_['backward_ms']:.2f} | {tp_['total_ms']:.2f} | "
                     f"{tp_['total_ms'] / tsum:.1%} |")  # fmt: skip
    lines.append(f"| sum of parts | | | {jsum:.2f} | 100% | | | {tsum:.2f} | 100% |")
    lines.append(f"| whole step, measured | | | {j['step_ms']:.2f} | | | | {t['step_ms']:.2f} | |")
    lines += [
        "",
        f"nsjax: {j['method']}; heads is the decoder minus the bicycle model timed alone; the whole step is one "
        f"compiled train step (host work excluded, batch on device). PyTorch: {t['method']}, host work included; the profiler's own overhead is in its figures.",
    ]
    return "\n".join(lines)


def profile(*, tiny: bool = False, repeats: int | None = None) -> dict:
    import jax

    repeats = repeats or (3 if tiny else 10)
    config = C.bench_config(tiny=tiny)
    if tiny:
        config.train.batch_size = 8
    from bench_train import _inputs

    store, decisions, anchors, batches = _inputs(config, tiny=tiny, count=4)
    load_before = round(os.getloadavg()[0], 2)
    C.log(f"profile: nsjax parts ({repeats} repeats each)")
    pipe = iter(_pipeline(store, decisions, config.train.batch_size))
    j = jax_profile(config, anchors, batches, repeats=repeats, pipeline_iter=pipe, rows_store=store)
    C.log(f"profile: PyTorch eager steps under torch.profiler ({max(2, repeats // 2)} steps)")
    t = torch_profile(config, anchors, pipe, steps=max(2, repeats // 2))
    m = C.machine()
    return {"date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"), "machine": C.machine_label(m),
            "load_before": load_before, "load_after": round(os.getloadavg()[0], 2), "jax_version": jax.__version__,
            "shape": f"batch {config.train.batch_size}, D {config.model.d_model}, A {config.data.max_agents}, "
                     f"P {config.data.max_polylines} x {config.data.points_per_polyline}",
            "jax": j, "torch": t}  # fmt: skip


def _pipeline(store, decisions, batch_size):
    from nsjax.data import pipeline

    return pipeline.make_dataset(store, decisions_dir=decisions, batch_size=batch_size, seed=1)


def rows_of(result: dict) -> list[dict]:
    """One row per part: PyTorch ms over nsjax ms (> 1: nsjax is faster at that part)."""
    rows = []
    for p in PARTS:
        a, b = result["torch"]["parts"][p]["total_ms"], result["jax"]["parts"][p]["total_ms"]
        # heads is a difference of two timings (decoder minus bicycle model): at tiny sizes it can come out <= 0
        why = (
            {}
            if b > 0
            else {"skipped": f"nsjax's {p} time came out {b:.3f} ms: a difference of timings, below their noise"}
        )
        rows.append(C.row(f"profile_{p}_torch_vs_jax", a / b if b > 0 else float("nan"), "x",
                          a=f"PyTorch eager {p} ms per step (fwd + bwd)", b=f"nsjax {p} ms per step (fwd + bwd)",
                          a_value=a, b_value=b, unit_ab="ms", **why))  # fmt: skip
    a, b = result["torch"]["step_ms"], result["jax"]["step_ms"]
    rows.append(C.row("profile_step_torch_vs_jax", a / b, "x", a="PyTorch eager step ms (profiled)",
                      b="nsjax compiled step ms", a_value=a, b_value=b, unit_ab="ms"))  # fmt: skip
    return rows


def write_table(result: dict, path: pathlib.Path = REPORT) -> pathlib.Path:
    from nsjax import io

    return io.write_section(path, BEGIN, END, markdown(result))


def run(*, quick: bool = False, tiny: bool = False) -> list[dict]:
    """run.py's section: the rows; the markdown table rides on the first row (`table_md`) for run.py to write."""
    result = profile(tiny=tiny, repeats=5 if quick else None)
    print(markdown(result), file=sys.stderr)
    rows = rows_of(result)
    rows[0]["table_md"] = markdown(result)
    return rows


def main(argv=None) -> int:
    import run as bench_run

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="tiny model and data (a smoke run; writes nothing)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per part (default 10)")
    p.add_argument(
        "--max-load",
        type=float,
        default=bench_run.MAX_LOAD,
        help=f"1-minute load average at the start above which nothing is written (default {bench_run.MAX_LOAD})",
    )
    p.add_argument("--json", type=pathlib.Path, help="also write the raw result here")
    args = p.parse_args(argv)
    load = os.getloadavg()[0]
    result = profile(tiny=args.tiny, repeats=args.repeats)
    print(markdown(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1, default=float) + "\n")
        print(f"profile: wrote {args.json}")
    if load > args.max_load:
        print(f"profile: MACHINE BUSY (load average {load:.2f} > {args.max_load} at the start): wrote nothing to "
              f"{REPORT.name}")  # fmt: skip
    elif args.tiny:
        print("profile: tiny run, wrote nothing")
    else:
        print(f"profile: wrote the table to {write_table(result)}")
    return 0


if __name__ == "__main__":
    C.reexec_with_huge_pages()
    sys.exit(main())
