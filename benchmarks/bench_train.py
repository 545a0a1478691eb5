"""Train-step benchmarks: JAX vs PyTorch, 1 vs 2 devices, achieved FLOP/s, input pipeline headroom.

    .venv/bin/python benchmarks/bench_train.py [--steps 12] [--tiny]

All on `make train`'s config (`configs.cpu_budget`: batch 32, D 128, 64
agents, 96 polylines x 20 vertices) and the same host batches (a synthetic store with template
decisions, prefetched so that only the step is timed):
- the jit-compiled nsjax train step (`make_train_step`: forward, losses,
  grads, clipped AdamW) in samples/s, against `torch_planner` (the same
  planner and losses in PyTorch, same parameter count and same loss on the
  same batch asserted), eager and `torch.compile`d, with AdamW + clipping,
  the JAX step timed in blocks on either side of each PyTorch contender,
  three rounds (JAX, PyTorch, JAX) per contender: the median round's ratio
  with the spread of all three;
- the step on batches packed as `nsjax train` packs them (`nsjax.data.packing`:
  valid agents / polylines first, axes cut to the batch's bucketed maximum;
  every JAX figure here uses them) against the same step on the store's
  padded shapes, alternating blocks;
- the step as `nsjax train` compiles it (XLA:CPU's concurrency-optimised
  scheduler off: `runtime.sequential_scheduler`) against the same step
  with XLA's default scheduling, alternating blocks;
- the step with glibc's large blocks on transparent huge pages, as every
  benchmark and `nsjax` command runs (`nsjax.runtime.host_memory`), against the same
  step (and PyTorch eager) in a child process on glibc's default pages, the
  parent's blocks on either side of the child;
- a 2-device data-parallel mesh against a 1-device one, in alternating
  blocks on 2 forced host devices (XLA_FLAGS=--xla_force_host_platform_device_count=2);
- the step's FLOPs (XLA cost analysis of the compiled step) per second as a
  fraction of this machine's measured float32 matmul FLOP/s (three rounds of
  ceiling then step, the median with the spread);
- grain batches/s of the training pipeline (read, shuffle, decision join,
  batch) against the batches/s the train step consumes;
- the ego-only step (real nuScenes ego trajectories, no agents or map): the
  store converted with shapes that follow the data (A = G = P = 0; the
  encoder skips those inputs) against the same frames in the default padded
  shapes (64 agents, 128 GT boxes, 96 x 20 map points, all invalid), same
  model width, alternating blocks.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import pathlib
import resource
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402

MATMUL_N = 1024  # square float32 matmul used as the machine's FLOP/s ceiling
PACK_BUCKETS = 4  # the packed side of the packed-vs-padded row (train.pack_buckets is 0 by default)


def host_batches(store, decisions, *, batch_size: int, count: int) -> list:
    from nsjax.data import pipeline

    it = iter(pipeline.make_dataset(store, decisions_dir=decisions, batch_size=batch_size, seed=0))
    return [next(it) for _ in range(count)]


def _cost_flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax: one dict per computation
        cost = cost[0] if cost else {}
    return float((cost or {}).get("flops", float("nan")))


class JaxTrainer:
    """The jit-compiled nsjax train step on a `num_devices` mesh, compiled once and timed in blocks.

    Timing in blocks lets the run interleave contenders (JAX, then PyTorch,
    then JAX again; 1 device, 2 devices, 1, 2) so that both sides of a ratio
    see the same machine load.
    """

    def __init__(
        self,
        config,
        anchors,
        batches,
        *,
        num_devices: int = 1,
        pack_buckets: int | None = None,
        sequential_scheduler: bool = True,
        rows_store=None,
    ):
        import jax

        from nsjax import model as model_lib
        from nsjax.data import packing
        from nsjax import optim
        from nsjax.runtime import tuning
        from nsjax.train import loop, step as step_lib
        from nsjax.workdir import state as state_lib

        mesh = step_lib.make_mesh(num_devices)
        model = model_lib.build_model(config, anchors)
        tx = optim.make_optimizer(config.train)
        graphdef, state = state_lib.init_state(model, tx)
        self.state = jax.device_put(state, step_lib.replicated(mesh))
        options = tuning.decide(config.runtime).step_compiler_options() if sequential_scheduler else None
        train_step = step_lib.make_train_step(graphdef, tx, loop.make_loss_fn(config), mesh, compiler_options=options)
        # Packed as `nsjax train` packs them (train.pack_buckets); all batches cut to the largest of their shapes,
        # so one executable serves them all.
        buckets = config.train.pack_buckets if pack_buckets is None else pack_buckets
        sizes = [packing.packed_sizes(b.sample, buckets) for b in batches] if buckets > 0 else []
        if sizes:
            largest = packing.PackedSizes(
                *(max(getattr(s, f) for s in sizes) for f in ("agents", "polylines", "points"))
            )
            batches = [b.replace(sample=packing.pack_sample(b.sample, largest)) for b in batches]
        # Valid tokens packed into rows as `nsjax train` packs them (train.pack_rows, the capacity fitted on the
        # store `rows_store`; None: padded rows); one capacity for all batches, so one executable serves them all.
        fitted = None if rows_store is None else loop.fit_rows(config, rows_store, groups=int(mesh.devices.size))
        capacities = {packing.row_capacity(b, fitted) for b in batches}
        self.capacity = capacities.pop() if len(capacities) == 1 else None
        batches = [b.replace(capacity=self.capacity) for b in batches]
        self.shape = {"agents": np.shape(batches[0].sample.agents.valid)[1], "polylines": np.shape(batches[0].sample.map.valid)[1],
                      "points": np.shape(batches[0].sample.map.valid)[2]}  # fmt: skip
        self.batches = itertools.cycle([step_lib.shard_batch(b, mesh) for b in batches])
        self.batch_size = int(np.shape(batches[0].sample.command)[0])
        self.key = jax.random.PRNGKey(0)
        t0 = time.perf_counter()
        self.step = train_step.lower(self.state, next(self.batches), self.key).compile()  # the executable, called below
        self.compile_s = time.perf_counter() - t0
        self.flops_per_step = _cost_flops(self.step)
        self.seconds, self.steps = 0.0, 0
        self.run(1)  # warm-up

    def run(self, steps: int) -> float:
        """Wall seconds of `steps` train steps (blocking); a non-finite loss raises."""
        import jax

        t0 = time.perf_counter()
        for _ in range(steps):
            self.state, m = self.step(self.state, next(self.batches), self.key)
        jax.block_until_ready((self.state, m))
        dt = time.perf_counter() - t0
        if not np.isfinite(float(m["loss"])):
            raise RuntimeError(f"JAX train step produced a non-finite loss {float(m['loss'])}")
        return dt

    def timed(self, steps: int) -> float:
        """`run` whose time counts toward `rate()`."""
        dt = self.run(steps)
        self.seconds, self.steps = self.seconds + dt, self.steps + steps
        return dt

    def rate(self, blocks: list[float] | None = None, steps_per_block: int | None = None) -> dict:
        """samples/s over all timed blocks, or over the given `blocks` of `steps_per_block` steps."""
        seconds, steps = (self.seconds, self.steps) if blocks is None else (sum(blocks), steps_per_block * len(blocks))
        return {"samples_per_s": steps * self.batch_size / seconds, "step_s": seconds / steps, "compile_s": self.compile_s,
                "flops_per_step": self.flops_per_step}  # fmt: skip


def step_compiler_options() -> dict | None:
    """The compile options `nsjax train` gives the train step on this machine (`runtime.sequential_scheduler`)."""
    from nsjax.runtime import tuning

    return tuning.decide().step_compiler_options()


def interleaved_devices(
    config, anchors, batches, *, steps: int, one: JaxTrainer | None = None, rows_store=None
) -> dict:
    """1- vs 2-device samples/s, timed in alternating blocks (1, 2, 1, 2) on 2 host devices."""
    one = one or JaxTrainer(config, anchors, batches, num_devices=1, rows_store=rows_store)
    two = JaxTrainer(config, anchors, batches, num_devices=2, rows_store=rows_store)
    half = max(1, steps // 2)
    a, b = [], []
    for _ in range(2):
        a.append(one.run(half))
        b.append(two.run(half))
    return {"devices_1": one.rate(a, half), "devices_2": two.rate(b, half)}


def jax_train_rate(config, anchors, batches, *, steps: int, num_devices: int = 1) -> dict:
    """samples/s of `make_train_step` over `steps` steps (after the compile and a warm-up step), and its FLOPs."""
    t = JaxTrainer(config, anchors, batches, num_devices=num_devices)
    t.timed(steps)
    return t.rate()


def check_torch_port(config, anchors, batch) -> dict:
    """Same parameter count and same deterministic loss as the Flax planner on one batch (asserted)."""
    import jax
    import torch
    from flax import nnx

    import torch_planner as tp
    from nsjax import losses
    from nsjax import model as model_lib

    model = model_lib.build_model(config, anchors)
    _, params, _ = nnx.split(model, nnx.Param, ...)
    n_jax = int(sum(x.size for x in jax.tree.leaves(params)))
    tm = tp.TorchPlanner(config.model, anchors)
    n_torch = tp.num_params(tm)
    if n_jax != n_torch:
        raise AssertionError(f"parameter counts differ: flax {n_jax}, torch {n_torch}")
    tp.load_nnx_params(tm, params.to_pure_dict())
    tm.eval()

    @nnx.jit
    def jax_loss(model, batch):
        plan = model(batch.sample, batch.decision, deterministic=True)
        return losses.total_loss(plan, batch.sample, batch.decision, config.loss)[0]

    want = float(jax_loss(model, batch))
    b = tp.batch_tensors(batch)
    with torch.no_grad():
        got = float(tp.total_loss(tm(b), b, config.loss, tm.k)[0])
    if not np.isclose(got, want, rtol=1e-4, atol=1e-5):
        raise AssertionError(f"torch loss {got} != flax loss {want} on the same batch and parameters")
    return {"params": n_jax, "loss_flax": want, "loss_torch": got}


class TorchTrainer:
    """A PyTorch train step (forward, losses, backward, clip, AdamW), eager or `torch.compile`d, timed in blocks."""

    def __init__(self, config, anchors, batches, *, compiled: bool):
        import torch

        import torch_planner as tp

        torch.manual_seed(0)
        model = tp.TorchPlanner(config.model, anchors)
        model.train()
        c = config.train
        opt = torch.optim.AdamW(model.parameters(), lr=c.learning_rate, betas=(c.b1, c.b2), weight_decay=c.weight_decay)
        self.batches = itertools.cycle([tp.batch_tensors(b) for b in batches])
        self.batch_size = int(np.shape(batches[0].sample.command)[0])
        self.threads = torch.get_num_threads()

        def loss_of(b):
            return tp.total_loss(model(b), b, config.loss, model.k)[0]

        fn = torch.compile(loss_of) if compiled else loss_of

        def step(b):
            opt.zero_grad(set_to_none=True)
            loss = fn(b)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), c.grad_clip_norm)
            opt.step()
            return loss

        self.step = step
        t0 = time.perf_counter()
        step(next(self.batches))  # warm-up (and the compile)
        self.first_step_s = time.perf_counter() - t0

    def run(self, steps: int) -> float:
        """Wall seconds of `steps` train steps; a non-finite loss raises."""
        import torch

        t0 = time.perf_counter()
        for _ in range(steps):
            loss = self.step(next(self.batches))
        dt = time.perf_counter() - t0
        if not torch.isfinite(loss):
            raise RuntimeError("torch train step produced a non-finite loss")
        return dt


def alternating_ratio(jx: JaxTrainer, other: TorchTrainer, *, jax_steps: int, other_steps: int, rounds: int) -> dict:
    """JAX / PyTorch samples/s in `rounds` rounds of (JAX, PyTorch, JAX) blocks: each round's ratio uses the JAX
    blocks on either side of its PyTorch block; the median round and the spread of all rounds."""
    ratios, jax_rates, other_rates = [], [], []
    for _ in range(rounds):
        before = jx.timed(jax_steps)
        theirs = other_steps * other.batch_size / other.run(other_steps)
        ours = jx.rate([before, jx.timed(jax_steps)], jax_steps)["samples_per_s"]
        ratios.append(ours / theirs)
        jax_rates.append(ours)
        other_rates.append(theirs)
    mid = int(np.argsort(ratios)[len(ratios) // 2])  # the median round (rounds is odd): its own two rates
    return {"ratio": ratios[mid], "jax": jax_rates[mid], "other": other_rates[mid], "ratios": [round(r, 3) for r in ratios],
            "spread": [round(min(ratios), 3), round(max(ratios), 3)], "rounds": rounds,
            "jax_samples_per_s": [round(r, 1) for r in jax_rates], "torch_samples_per_s": [round(r, 1) for r in other_rates]}  # fmt: skip


def matmul_flops(n: int = MATMUL_N, repeats: int = 10) -> float:
    """This machine's float32 matmul FLOP/s through XLA (best of `repeats`)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x, y: x @ y)
    t = C.times(lambda: f(a, a).block_until_ready(), repeats=repeats, warmup=2)
    return 2.0 * n**3 / float(t.min())


def pipeline_rate(store, decisions, *, batch_size: int, batches: int) -> float:
    from bench_data import pipeline_batches_per_s

    return pipeline_batches_per_s(store, batch_size=batch_size, batches=batches, decisions_dir=decisions)


def devices_rates(
    config, anchors, batches, *, steps: int, tiny: bool, one: JaxTrainer, timeout: float = 900, rows_store=None
) -> dict:
    """1- vs 2-device mesh samples/s on 2 forced host devices (`interleaved_devices`).

    `run.py` forces 2 host devices for the whole benchmark process (a
    1-device program on device 0 runs as it would alone), so both meshes are
    timed here, `one` being this process's 1-device trainer. Where this
    process has a single device (imported elsewhere, jax already started)
    both are measured in one child with XLA_FLAGS=--xla_force_host_platform_device_count=2.
    """
    import jax

    if jax.device_count() >= 2:
        return {
            **interleaved_devices(config, anchors, batches, steps=steps, one=one, rows_store=rows_store),
            "where": "this process",
        }
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + C.FORCE_2_DEVICES).strip())
    cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--devices-child", "--steps", str(steps)] + (
        ["--tiny"] if tiny else []
    )
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=C.REPO)
    if out.returncode:
        raise RuntimeError(f"devices child failed ({out.returncode}):\n{out.stderr[-3000:]}")
    return {**json.loads(out.stdout.strip().splitlines()[-1]), "where": "a child process"}


def ego_lean_vs_padded(config, *, steps: int, rounds: int = 2) -> dict:
    """samples/s of the ego-only train step on a lean store against a padded one, alternating blocks."""
    from nsjax import model as model_lib

    trainers = {}
    for lean in (True, False):
        store, decisions = C.ego_subset_inputs(lean=lean)
        anchors = model_lib.fit_anchors(config, store)
        trainers[lean] = JaxTrainer(
            config, anchors, host_batches(store, decisions, batch_size=config.train.batch_size, count=4), pack_buckets=0
        )  # the store's shapes as they are: that is the comparison
    for _ in range(rounds):
        for lean in (False, True):
            trainers[lean].timed(steps)
    return {"lean": trainers[True].rate(), "padded": trainers[False].rate()}


def _inputs(config, *, tiny: bool, count: int):
    from nsjax import model as model_lib

    store, decisions = C.synthetic_inputs(scenes=2 if tiny else C.SYNTH_SCENES, seconds=12.0 if tiny else C.SYNTH_SECONDS,
                                          config=config)  # fmt: skip
    anchors = model_lib.fit_anchors(config, store)
    return store, decisions, anchors, host_batches(store, decisions, batch_size=config.train.batch_size, count=count)


def default_malloc_rates(config, *, steps: int, tiny: bool, timeout: float = 900) -> dict:
    """JAX and PyTorch eager samples/s and minor page faults per step in a child on glibc's default pages."""
    env = C.host_memory.without_huge_pages(C.plain_env())
    cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--malloc-child", "--steps", str(steps)] + (
        ["--tiny"] if tiny else []
    )
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=C.REPO)
    if out.returncode:
        raise RuntimeError(f"default-malloc child failed ({out.returncode}):\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def faults_per_step(fn, steps: int) -> tuple[float, float]:
    """(seconds, minor page faults per step) of `fn(steps)`, which returns its seconds."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    seconds = fn(steps)
    return seconds, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / steps


def _malloc_child(args) -> int:
    config = C.bench_config(tiny=args.tiny)
    if args.tiny:
        config.train.batch_size = 8
    store, _, anchors, batches = _inputs(config, tiny=args.tiny, count=4)
    jx = JaxTrainer(config, anchors, batches, rows_store=store)
    seconds, faults = faults_per_step(jx.run, args.steps)
    te = TorchTrainer(config, anchors, batches, compiled=False)
    te_seconds, te_faults = faults_per_step(te.run, args.steps)
    print(json.dumps({"jax": jx.rate([seconds], args.steps), "jax_faults_per_step": faults,
                      "torch_eager": {"samples_per_s": args.steps * te.batch_size / te_seconds},
                      "torch_faults_per_step": te_faults, "host_memory": C.host_memory.status()}))  # fmt: skip
    return 0


def _devices_child(args) -> int:
    config = C.bench_config(tiny=args.tiny)
    if args.tiny:
        config.train.batch_size = 8
    store, _, anchors, batches = _inputs(config, tiny=args.tiny, count=4)
    print(json.dumps(interleaved_devices(config, anchors, batches, steps=args.steps, rows_store=store)))
    return 0


def run(
    *, quick: bool = False, tiny: bool = False, torch_compile: bool | None = None, devices: bool = True
) -> list[dict]:
    """Rows of the train-step, devices, FLOP/s and pipeline figures (torch.compile: default only in full runs).

    The JAX step is timed in blocks of `steps // 2` on either side of each
    PyTorch block, in 3 rounds (1 when tiny) per contender; each round's ratio
    uses the two JAX blocks around its PyTorch block, so both sides share the
    load, and the row reports the median round with the spread.
    """
    steps = 2 if tiny else (6 if quick else 20)
    torch_steps = steps if tiny else (3 if quick else 10)  # PyTorch eager is the slow contender: seconds per step
    half = max(1, steps // 2)
    rounds = 1 if tiny else 3
    if torch_compile is None:
        torch_compile = not (quick or tiny)  # its first step compiles for minutes on 2 cores
    config = C.bench_config(tiny=tiny)
    if tiny:
        config.train.batch_size = 8
    bs = config.train.batch_size
    store, decisions, anchors, batches = _inputs(config, tiny=tiny, count=4)
    C.log(f"train: batch {bs}, JAX blocks of {half} steps, {torch_steps} PyTorch steps; checking the torch port")
    try:
        check = check_torch_port(config, anchors, batches[0])
    except (AssertionError, ValueError) as e:  # the port lags the planner: no PyTorch figure rather than a wrong one
        check = {"skipped": f"torch port does not match the planner: {e}"}
        C.log(f"train: {check['skipped']}; PyTorch rows skipped")
    jx = JaxTrainer(config, anchors, batches, rows_store=store)  # as `nsjax train` runs it: valid tokens in rows
    C.log(
        f"train: jax compiled in {jx.compile_s:.1f} s (rows {jx.capacity}); {rounds} rounds of (JAX, PyTorch, JAX) blocks per contender"
    )
    skipped_nan = {
        "ratio": float("nan"),
        "jax": float("nan"),
        "other": float("nan"),
        "ratios": [],
        "spread": [],
        "rounds": 0,
    }
    if "skipped" in check:
        eager, te = dict(skipped_nan), {"first_step_s": float("nan"), "threads": 0}
    else:
        torch_eager = TorchTrainer(config, anchors, batches, compiled=False)
        eager = alternating_ratio(jx, torch_eager, jax_steps=half, other_steps=torch_steps, rounds=rounds)
        te = {"first_step_s": torch_eager.first_step_s, "threads": torch_eager.threads}
        del torch_eager
    C.log(
        f"train: torch eager {eager['other']:.1f} samples/s; jax around it {eager['jax']:.1f}; ratios {eager['ratios']}"
    )
    if torch_compile and "skipped" not in check:
        torch_compiled = TorchTrainer(config, anchors, batches, compiled=True)
        compiled = alternating_ratio(jx, torch_compiled, jax_steps=half, other_steps=torch_steps, rounds=rounds)
        tc = {"first_step_s": torch_compiled.first_step_s, "threads": torch_compiled.threads}
        del torch_compiled
        C.log(f"train: torch.compile {compiled['other']:.1f} samples/s (first step {tc['first_step_s']:.1f} s); "
              f"jax around it {compiled['jax']:.1f}; ratios {compiled['ratios']}")  # fmt: skip
    else:
        why = check.get("skipped") or "quick/tiny mode: torch.compile's first step compiles for minutes on 2 cores"
        compiled, tc = dict(skipped_nan), {"first_step_s": float("nan"), "threads": te["threads"], "skipped": why}
        C.log(f"train: torch.compile skipped ({why})")
    n = 256 if tiny else MATMUL_N
    fractions = []  # rounds of (matmul ceiling, the step's block right after it)
    for _ in range(rounds):
        peak_r = matmul_flops(n)
        achieved_r = jx.flops_per_step * half / jx.run(half)
        fractions.append((achieved_r / peak_r, achieved_r, peak_r))
    fraction, achieved, peak = sorted(fractions)[len(fractions) // 2]
    pipe = pipeline_rate(store, decisions, batch_size=bs, batches=4 if tiny else (20 if quick else 60))
    consume = jx.rate([jx.run(half)], half)["samples_per_s"] / bs  # the step right after the pipeline
    all_rows = JaxTrainer(config, anchors, batches)  # every padded token (train.pack_rows=False)
    rows_ratio = alternating_ratio(jx, all_rows, jax_steps=half, other_steps=half, rounds=rounds)
    C.log(
        f"train: valid tokens in rows {rows_ratio['jax']:.1f} vs every padded token {rows_ratio['other']:.1f} samples/s; "
        f"ratios {rows_ratio['ratios']}"
    )
    del all_rows
    padded = JaxTrainer(config, anchors, batches, pack_buckets=0)  # both without rows: the shapes alone
    packed = JaxTrainer(config, anchors, batches, pack_buckets=PACK_BUCKETS)
    packed_blocks, padded_blocks = [], []
    for _ in range(2):  # alternating blocks: padded, packed, padded, packed
        padded_blocks.append(padded.run(half))
        packed_blocks.append(packed.run(half))
    packed_rate, padded_rate = packed.rate(packed_blocks, half), padded.rate(padded_blocks, half)
    C.log(
        f"train: packed {packed_rate['samples_per_s']:.1f} vs padded {padded_rate['samples_per_s']:.1f} samples/s ({packed.shape})"
    )
    concurrent = JaxTrainer(config, anchors, batches, sequential_scheduler=False, rows_store=store)
    seq_blocks, conc_blocks = [], []
    for _ in range(2):  # alternating blocks: XLA's default scheduler, the step's, default, the step's
        conc_blocks.append(concurrent.run(half))
        seq_blocks.append(jx.run(half))
    seq_rate, conc_rate = jx.rate(seq_blocks, half), concurrent.rate(conc_blocks, half)
    C.log(
        f"train: sequential scheduler {seq_rate['samples_per_s']:.1f} vs XLA's concurrent default "
        f"{conc_rate['samples_per_s']:.1f} samples/s"
    )
    huge_before, huge_faults = faults_per_step(jx.run, half)
    default = default_malloc_rates(config, steps=half, tiny=tiny)
    huge_after, huge_faults_after = faults_per_step(jx.run, half)
    huge_rate = jx.rate([huge_before, huge_after], half)
    C.log(
        f"train: huge host pages {huge_rate['samples_per_s']:.1f} ({(huge_faults + huge_faults_after) / 2:.0f} page faults/step) "
        f"vs glibc's default {default['jax']['samples_per_s']:.1f} samples/s ({default['jax_faults_per_step']:.0f}/step); "
        f"PyTorch eager on the default {default['torch_eager']['samples_per_s']:.1f}"
    )
    nan = {"samples_per_s": float("nan")}
    dev = devices_rates(config, anchors, batches, steps=steps, tiny=tiny, one=jx, rows_store=store) if devices else \
        {"devices_1": nan, "devices_2": nan, "where": "skipped"}  # fmt: skip
    C.log(
        f"train: 2 devices {dev['devices_2']['samples_per_s']:.1f} vs 1 device {dev['devices_1']['samples_per_s']:.1f} samples/s"
    )
    ego = ego_lean_vs_padded(config, steps=half if tiny else max(half, 5), rounds=1 if tiny else 2)
    C.log(
        f"train: ego-only step lean {ego['lean']['samples_per_s']:.1f} vs padded {ego['padded']['samples_per_s']:.1f} samples/s"
    )
    shape = f"batch {bs}, D {config.model.d_model}, A {config.data.max_agents}, P {config.data.max_polylines}"
    return [
        C.row("train_step_jax_vs_torch_eager", eager["ratio"], "x",
              a="nsjax jit train step (samples/s)", b="PyTorch eager train step (samples/s)",
              a_value=eager["jax"], b_value=eager["other"], unit_ab="samples/s", shape=shape,
              ratios=eager["ratios"], spread=eager["spread"], rounds=eager["rounds"],
              jax_samples_per_s=eager.get("jax_samples_per_s"), torch_samples_per_s=eager.get("torch_samples_per_s"),
              timing="median of rounds of (JAX, PyTorch, JAX) blocks", compile_s_jax=jx.compile_s,
              torch_threads=te["threads"], jax_packed_shape=jx.shape, **check),
        C.row("train_step_jax_vs_torch_compile", compiled["ratio"], "x",
              a="nsjax jit train step (samples/s)", b="PyTorch torch.compile train step (samples/s)",
              a_value=compiled["jax"], b_value=compiled["other"], unit_ab="samples/s",
              ratios=compiled["ratios"], spread=compiled["spread"], rounds=compiled["rounds"],
              jax_samples_per_s=compiled.get("jax_samples_per_s"), torch_samples_per_s=compiled.get("torch_samples_per_s"),
              timing="median of rounds of (JAX, PyTorch, JAX) blocks",
              compile_s_jax=jx.compile_s, first_step_s_torch_compile=tc["first_step_s"], torch_threads=tc["threads"],
              **({"skipped": tc["skipped"]} if "skipped" in tc else {})),
        C.row("train_step_rows_vs_padded", rows_ratio["ratio"], "x",
              a="nsjax train step, the encoder's per-token work on the valid tokens packed into rows, as `nsjax train` "
              "runs it (train.pack_rows) (samples/s)", b="the same step on every padded token (samples/s)",
              a_value=rows_ratio["jax"], b_value=rows_ratio["other"], unit_ab="samples/s", capacity=str(jx.capacity),
              flops_per_step_rows=jx.flops_per_step, ratios=rows_ratio["ratios"], spread=rows_ratio["spread"],
              rounds=rows_ratio["rounds"], timing="median of rounds of (rows, padded, rows) blocks"),
        C.row("train_step_packed_vs_padded", packed_rate["samples_per_s"] / padded_rate["samples_per_s"], "x",
              a="nsjax train step on batches packed to their valid agents / polylines / points (samples/s)",
              b="the same step on the store's padded shapes (samples/s)", a_value=packed_rate["samples_per_s"],
              b_value=padded_rate["samples_per_s"], unit_ab="samples/s", packed_shape=packed.shape, padded_shape=padded.shape,
              flops_per_step_packed=packed.flops_per_step, flops_per_step_padded=padded.flops_per_step,
              timing="alternating blocks padded, packed, padded, packed"),
        C.row("train_step_sequential_vs_concurrent_scheduler", seq_rate["samples_per_s"] / conc_rate["samples_per_s"], "x",
              a="nsjax train step compiled with XLA:CPU's concurrency-optimised scheduler off, as `nsjax train` "
              "compiles it (samples/s)", b="the same step with XLA's default scheduling (samples/s)",
              a_value=seq_rate["samples_per_s"], b_value=conc_rate["samples_per_s"], unit_ab="samples/s",
              options=step_compiler_options(), timing="alternating blocks default, sequential, default, sequential"),
        C.row("train_step_huge_vs_small_host_pages", huge_rate["samples_per_s"] / default["jax"]["samples_per_s"], "x",
              a="nsjax train step, glibc's large blocks on transparent huge pages as every benchmark and nsjax command "
              "runs (nsjax.runtime.host_memory) (samples/s)", b="the same step in a child process on glibc's default pages (samples/s)",
              a_value=huge_rate["samples_per_s"], b_value=default["jax"]["samples_per_s"], unit_ab="samples/s",
              host_memory=C.host_memory.status(), host_memory_default=default["host_memory"], minor_faults_per_step=(huge_faults + huge_faults_after) / 2,
              minor_faults_per_step_default=default["jax_faults_per_step"],
              torch_eager_default_malloc=default["torch_eager"]["samples_per_s"],
              torch_eager_default_malloc_faults_per_step=default["torch_faults_per_step"],
              torch_eager_huge_pages=eager["other"], timing="this process's blocks on either side of the child"),
        C.row("train_step_2_vs_1_devices", dev["devices_2"]["samples_per_s"] / dev["devices_1"]["samples_per_s"], "x",
              a="2 forced CPU devices, data-parallel mesh (samples/s)", b="1 device (samples/s)",
              a_value=dev["devices_2"]["samples_per_s"], b_value=dev["devices_1"]["samples_per_s"], unit_ab="samples/s",
              measured_in=dev["where"], timing="alternating blocks 1, 2, 1, 2"),
        C.row("train_step_flops_fraction", fraction, "fraction",
              a="train step achieved FLOP/s (XLA cost analysis / step time)", b=f"measured {n}^2 f32 matmul FLOP/s",
              a_value=achieved, b_value=peak, unit_ab="FLOP/s", flops_per_step=jx.flops_per_step,
              fractions=[round(f[0], 3) for f in fractions], spread=[round(min(f[0] for f in fractions), 3),
              round(max(f[0] for f in fractions), 3)], timing="median of rounds of (matmul ceiling, step block)"),
        C.row("ego_step_lean_vs_padded", ego["lean"]["samples_per_s"] / ego["padded"]["samples_per_s"], "x",
              a="ego-only train step, store shapes follow the data (A = G = P = 0) (samples/s)",
              b="same frames and model in the padded default shapes (A 64, G 128, P 96 x 20) (samples/s)",
              a_value=ego["lean"]["samples_per_s"], b_value=ego["padded"]["samples_per_s"], unit_ab="samples/s",
              shape=f"batch {bs}, D {config.model.d_model}", compile_s_lean=ego["lean"]["compile_s"],
              compile_s_padded=ego["padded"]["compile_s"], timing="alternating blocks padded, lean, padded, lean"),
        C.row("pipeline_vs_train_step", pipe / consume, "x",
              a="grain pipeline batches/s (read, shuffle, decision join, batch)", b="batches/s the train step consumes",
              a_value=pipe, b_value=consume, unit_ab="batches/s"),
    ]  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--tiny", action="store_true", help="tiny model and data (the rot test)")
    p.add_argument("--steps", type=int, default=6, help="timed steps (devices child)")
    p.add_argument("--devices-child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--malloc-child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.devices_child:
        return _devices_child(args)
    if args.malloc_child:
        return _malloc_child(args)
    C.force_two_devices()
    for r in run(quick=args.quick, tiny=args.tiny):
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    C.reexec_with_huge_pages()
    sys.exit(main())
