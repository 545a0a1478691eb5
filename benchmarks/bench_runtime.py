"""Each `runtime` knob on against off, measured side by side (A B A B) on this machine.

    .venv/bin/python benchmarks/run.py --only runtime    # its rows into results.json and BENCHMARKS.md
    .venv/bin/python benchmarks/bench_runtime.py         # printed only

Small on purpose (a few minutes on 2 busy cores): the planner is the tiny
benchmark model (`C.bench_config(tiny=True)`: D 32, 16 agents and
polylines), the data a few synthetic scenes. The train section measures the
scheduler and huge pages again at `make train`'s size
(train_step_sequential_vs_concurrent_scheduler, train_step_huge_vs_small_host_pages).

- huge_pages: an XLA:CPU program with one 256 MB temporary (a dot's operand,
  materialised each call as the train step's buffer is), in child processes
  with and without glibc's tunable: ms per call and minor page faults per call
  (the train section's row measures the train step itself);
- init_compile_level_1: the planner's initialisation compiled at LLVM level 1
  against XLA's default level: wall and CPU seconds of the compile;
- sequential_scheduler: train-step samples/s compiled with and without it;
- small_read_ahead: train steps fed by grain's train iterator, with the
  small read-ahead against grain's defaults: samples/s and the memory added;
- nice_background_split: `inputs.prepare` of a fresh tiny run with the
  validation split's process niced or not: seconds until the train store exists
  (the foreground split, what the train step's compile waits for);
- compile_ahead: a one-step smoke-sized `train` on fresh inputs (one train
  and one validation scene) with the compiles on a worker thread or in turn:
  wall seconds of inputs + model.
"""

from __future__ import annotations

import json
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402

TEMP_MB = 256  # the temporary of the huge-pages program, near `make train`'s step buffer


def _big_temporary_child(calls: int) -> int:
    """Prints (ms per call, minor faults per call) of a program whose dot operand is a fresh TEMP_MB buffer."""
    import jax
    import jax.numpy as jnp

    rows = TEMP_MB * 2**20 // (4 * 1024)
    x = jnp.ones((rows, 1024), jnp.float32) * 0.5
    w = jnp.ones((1024, 8), jnp.float32)
    f = jax.jit(lambda x, w: jnp.tanh(x * 3.0) @ w)  # the tanh's result is materialised for the dot
    jax.block_until_ready(f(x, w))
    before, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
    for _ in range(calls):
        jax.block_until_ready(f(x, w))
    ms = 1e3 * (time.perf_counter() - t0) / calls
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / calls
    print(json.dumps({"ms_per_call": ms, "faults_per_call": faults, "host_memory": C.host_memory.status()}))
    return 0


def _child(huge: bool, calls: int) -> dict:
    env = C.plain_env()
    if huge:
        env = C.host_memory.with_huge_pages(env) or env  # None: the tunable is set already
    else:
        env = C.host_memory.without_huge_pages(env)
    cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--temporary-child", str(calls)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=C.REPO)
    if out.returncode:
        raise RuntimeError(f"huge-pages child failed ({out.returncode}):\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _alternate(on, off, rounds: int) -> tuple[list, list, tuple]:
    """`on()` and `off()` results in rounds of (on, off), so both see the same drift of the machine's load, and
    the 1-minute load average before and after."""
    ons, offs, before = [], [], os.getloadavg()[0]
    for _ in range(rounds):
        ons.append(on())
        offs.append(off())
    return ons, offs, (before, os.getloadavg()[0])


def _knob_row(knob: str, value: float, unit: str, *, a: str, b: str, loads: tuple, name: str | None = None,
              **detail) -> dict:  # fmt: skip
    """A row of knob `knob` (named `runtime_<knob>_on_vs_off` unless `name` is given)."""
    return C.row(
        name or f"runtime_{knob}_on_vs_off",
        value,
        unit,
        a=a,
        b=b,
        knob=f"runtime.{knob}",
        load_average_1m=list(loads),
        timing="alternating on, off, on, off",
        **detail,
    )


def _seconds_row(knob: str, on, off, rounds: int, *, a: str, b: str, **detail) -> dict:
    """The row of a knob whose `on()` / `off()` return seconds (fewer is better): off / on of their medians."""
    ons, offs, loads = _alternate(on, off, rounds)
    on_s, off_s = float(np.median(ons)), float(np.median(offs))
    return _knob_row(knob, off_s / on_s, "x", a=a, b=b, a_value=off_s, b_value=on_s, unit_ab="s", loads=loads,
                     seconds_on=ons, seconds_off=offs, **detail)  # fmt: skip


def huge_pages(rounds: int, calls: int) -> dict:
    ons, offs, loads = _alternate(lambda: _child(True, calls), lambda: _child(False, calls), rounds)
    on_ms, off_ms = (float(np.median([r["ms_per_call"] for r in rs])) for rs in (ons, offs))
    return _knob_row(
        "huge_pages",
        off_ms / on_ms,
        "x",
        a="ms per call on glibc's default pages (off)",
        b="ms per call with large blocks on huge pages (on)",
        a_value=off_ms,
        b_value=on_ms,
        unit_ab="ms",
        loads=loads,
        temporary_mb=TEMP_MB,
        faults_per_call_on=float(np.median([r["faults_per_call"] for r in ons])),
        faults_per_call_off=float(np.median([r["faults_per_call"] for r in offs])),
        host_memory_on=ons[0]["host_memory"],
        host_memory_off=offs[0]["host_memory"],
    )


def init_compile(config, rounds: int) -> dict:
    from nsjax import model as model_lib
    from nsjax.runtime import tuning

    def compile_with(options):
        lowered = model_lib.lower_initialization(config).lowered  # afresh: a Lowered keeps its default compile
        wall, cpu = time.perf_counter(), time.process_time()
        lowered.compile(compiler_options=options)
        return time.perf_counter() - wall, time.process_time() - cpu

    ons, offs, loads = _alternate(lambda: compile_with(tuning.INIT_LEVEL_1), lambda: compile_with(None), rounds)
    on_s, off_s = float(np.median([w for w, _ in ons])), float(np.median([w for w, _ in offs]))
    return _knob_row(
        "init_compile_level_1",
        off_s / on_s,
        "x",
        a="initialisation compile at XLA's default level, wall s (off)",
        b="the same compile at LLVM level 1, wall s (on)",
        a_value=off_s,
        b_value=on_s,
        unit_ab="s",
        loads=loads,
        cpu_s_on=[c for _, c in ons],
        cpu_s_off=[c for _, c in offs],
        wall_s_on=[w for w, _ in ons],
        wall_s_off=[w for w, _ in offs],
    )


def scheduler(seq, conc, *, rounds: int, steps: int) -> dict:
    import bench_train

    ons, offs, loads = _alternate(lambda: seq.run(steps), lambda: conc.run(steps), rounds)
    on_rate, off_rate = seq.rate(ons, steps)["samples_per_s"], conc.rate(offs, steps)["samples_per_s"]
    return _knob_row(
        "sequential_scheduler",
        on_rate / off_rate,
        "x",
        a="train-step samples/s, concurrency-optimised scheduler off (on)",
        b="the same step with XLA's default scheduling (off)",
        a_value=on_rate,
        b_value=off_rate,
        unit_ab="samples/s",
        loads=loads,
        steps_per_block=steps,
        options=bench_train.step_compiler_options(),
    )


def _rss_mb() -> float:
    return int(pathlib.Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _fed_steps(trainer, config, prepared, read_options: dict, steps: int) -> tuple[float, float]:
    """(samples/s of `steps` train steps fed by grain's train iterator as `train` reads it, MB of resident memory
    added meanwhile)."""
    import jax

    from nsjax.train import loop, step as step_lib

    mesh, rss = step_lib.make_mesh(1), _rss_mb()
    it = loop.make_data_iterator(config, prepared, read_options=read_options)
    next(it)
    t0 = time.perf_counter()
    for _ in range(steps):
        host = loop._host_batch(next(it), 0, None)  # as `train` takes it (no packing here)
        trainer.state, m = trainer.step(trainer.state, step_lib.shard_batch(host, mesh), trainer.key)
    jax.block_until_ready(m)
    rate = steps * config.train.batch_size / (time.perf_counter() - t0)
    held = _rss_mb() - rss
    del it
    return rate, held


def read_ahead(trainer, config, prepared, *, rounds: int, steps: int) -> list[dict]:
    from nsjax.runtime import tuning

    ons, offs, loads = _alternate(
        lambda: _fed_steps(trainer, config, prepared, tuning.SMALL_READ_AHEAD, steps),
        lambda: _fed_steps(trainer, config, prepared, {}, steps),
        rounds,
    )
    on_rate, off_rate = float(np.median([r for r, _ in ons])), float(np.median([r for r, _ in offs]))
    on_mb, off_mb = float(np.median([m for _, m in ons])), float(np.median([m for _, m in offs]))
    return [
        _knob_row(
            "small_read_ahead",
            on_rate / off_rate,
            "x",
            a="train-step samples/s fed by grain reading 2 threads, 8 batches ahead (on)",
            b="fed with grain's default read-ahead (off)",
            a_value=on_rate,
            b_value=off_rate,
            unit_ab="samples/s",
            loads=loads,
            steps=steps,
            options=tuning.SMALL_READ_AHEAD,
        ),
        _knob_row(
            "small_read_ahead",
            off_mb / max(on_mb, 1.0),
            "x",
            name="runtime_small_read_ahead_memory_off_vs_on",
            a="MB of resident memory added while feeding the steps, grain's default read-ahead (off)",
            b="the same with 2 threads, 8 batches ahead (on; at least 1 MB counted)",
            a_value=off_mb,
            b_value=on_mb,
            unit_ab="MB",
            loads=loads,
            steps=steps,
        ),
    ]


def _tiny_run_config(data_dir: pathlib.Path, **runtime):
    from nsjax import config as config_lib

    overrides = [
        f"inputs.data_dir={str(data_dir)!r}",
        "inputs.train_scenes=1",
        "inputs.val_scenes=1",
        "data.synthetic_seconds=6.0",
        "train.num_steps=1",
        "train.log_every=1",
        "train.checkpoint_every=1",
    ]
    overrides += [f"runtime.{k}={v}" for k, v in runtime.items()]
    return config_lib.load_config(C.REPO / "experiments" / "smoke.py", overrides)


def _prepare(niced: bool) -> float:
    """Seconds until the train store of fresh tiny inputs exists, the validation split's process niced or not."""
    from nsjax.workdir import inputs

    with tempfile.TemporaryDirectory(prefix="nsjax-bench-runtime-") as tmp:
        config = _tiny_run_config(pathlib.Path(tmp) / "data", nice_background_split="on" if niced else "off")
        t0, ready = time.perf_counter(), {}
        inputs.prepare(config, tmp, on_train_store=lambda _: ready.setdefault("s", time.perf_counter() - t0))
        return ready["s"]


def nice_background(rounds: int) -> dict:
    return _seconds_row(
        "nice_background_split",
        lambda: _prepare(True),
        lambda: _prepare(False),
        rounds,
        a="s until the train store exists, validation split at the caller's priority (off)",
        b="the validation split's process at niceness 19 (on)",
        note="other sessions' processes outrank a niced one too",
    )


def _train(ahead: bool) -> float:
    """Wall seconds of inputs + model (the compiles ahead, or in turn) of a one-step run on fresh inputs."""
    from nsjax.train import loop

    with tempfile.TemporaryDirectory(prefix="nsjax-bench-runtime-") as tmp:
        config = _tiny_run_config(pathlib.Path(tmp) / "data", compile_ahead="on" if ahead else "off")
        result = loop.train(config, pathlib.Path(tmp) / "run", progress=False)
        return result.seconds["inputs"] + result.seconds["model"]


def compile_ahead(rounds: int) -> dict:
    return _seconds_row(
        "compile_ahead",
        lambda: _train(True),
        lambda: _train(False),
        rounds,
        a="s of inputs + model, compiling in turn (off)",
        b="compiling the initialisation and first step beside the inputs (on)",
    )


def run(*, quick: bool = False, tiny: bool = False) -> list[dict]:
    import bench_train

    from nsjax.workdir import inputs

    config = C.bench_config(tiny=True)
    config.train.batch_size = 8
    store, decisions, anchors, batches = bench_train._inputs(config, tiny=True, count=4)
    prepared = inputs.Inputs(train_store=store, val_store=store, train_decisions=decisions, val_decisions=decisions)
    rounds, steps = (1, 3) if tiny else (2, 10)
    rows = [huge_pages(rounds, calls=5 if tiny else 10)]
    seq = bench_train.JaxTrainer(config, anchors, batches)  # padded rows: the iterator's batches fit its executable
    conc = bench_train.JaxTrainer(config, anchors, batches, sequential_scheduler=False)
    rows += [
        scheduler(seq, conc, rounds=rounds, steps=steps),
        *read_ahead(seq, config, prepared, rounds=rounds, steps=steps),
        init_compile(config, rounds),
        nice_background(rounds),
        compile_ahead(rounds),
    ]
    for r in rows:
        C.log(
            f"runtime: {r['name']} {r['value']:.3g} ({r['a_value']:.4g} vs {r['b_value']:.4g} {r['unit_ab']}), "
            f"load {r['load_average_1m']}"
        )
    return rows


if __name__ == "__main__":
    if sys.argv[1:2] == ["--temporary-child"]:
        sys.exit(_big_temporary_child(int(sys.argv[2])))
    sys.exit(C.section_main(run, __doc__))
