"""Peak RSS of the training phase and of evaluation over the 6,019 nuScenes val frames.

    .venv/bin/python benchmarks/bench_memory.py [--quick]

Each job runs as its own child process (`nsjax train` / `nsjax eval`, as
`make train` and `make eval` run them) and its peak resident set size is
read from `os.wait4`'s rusage of that child alone, taken by a bare launcher
(`LAUNCHER`) so that this process's own size cannot leak in. The floor is a child
that only imports jax and nsjax and runs one jitted op. Training: the
default config on the benchmark's synthetic store (`inputs.source=store`,
so only the training phase runs: anchors, compile, steps, checkpoints).
Evaluation: the trained checkpoint planning and scoring the real
6,019-keyframe val ego store (`--store`, no agents or map in that source).
"""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402

FLOOR = "import jax, nsjax.train.loop, nsjax.evaluate.run; jax.jit(lambda x: x + 1)(1.0).block_until_ready()"


# A small launcher between this (large) process and the job: on Linux a child's
# ru_maxrss starts from the RSS of the process it was forked from (subprocess
# uses vfork, and exec keeps the old high-water mark), so a job started directly
# from a benchmark process that holds jax and torch would report at least that
# process's size. The launcher is a bare Python (~10 MiB); it waits for the job
# and writes the job's own peak RSS (KiB) to the file named by argv[1].
LAUNCHER = """import os, subprocess, sys
proc = subprocess.Popen(sys.argv[2:])
_, status, usage = os.wait4(proc.pid, 0)
open(sys.argv[1], "w").write(f"{usage.ru_maxrss} {os.waitstatus_to_exitcode(status)}")
"""


def peak_rss_mib(cmd: list[str], *, timeout: float, cwd=C.REPO) -> tuple[float, str]:
    """Runs `cmd` as a child (through `LAUNCHER`); (its peak RSS in MiB, the tail of its output). A failure raises."""
    import signal
    import tempfile

    with tempfile.TemporaryDirectory() as tmp, tempfile.TemporaryFile("w+") as log:
        report = pathlib.Path(tmp) / "rss"
        proc = subprocess.Popen([sys.executable, "-c", LAUNCHER, str(report)] + cmd, stdout=log, stderr=subprocess.STDOUT,
                                cwd=cwd, text=True, start_new_session=True, env=C.plain_env())  # fmt: skip
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the launcher's own session: it and the job
            proc.wait()
            raise TimeoutError(f"{' '.join(cmd[:4])} ... ran past {timeout:.0f} s") from None
        log.seek(0)
        out = log.read()
        if proc.returncode or not report.is_file():
            raise RuntimeError(f"launcher of {' '.join(cmd)} failed ({proc.returncode}):\n{out[-3000:]}")
        kib, code = (int(x) for x in report.read_text().split())
    if code:
        raise RuntimeError(f"{' '.join(cmd)} failed ({code}):\n{out[-3000:]}")
    return kib / 1024.0, out[-2000:]  # ru_maxrss is KiB on Linux


def _nsjax() -> list[str]:
    return [sys.executable, "-m", "nsjax.cli"] if not (pathlib.Path(sys.executable).parent / "nsjax").is_file() else \
        [str(pathlib.Path(sys.executable).parent / "nsjax")]  # fmt: skip


def run(*, quick: bool = False, tiny: bool = False, timeout: float = 1200) -> list[dict]:
    steps = 2 if tiny else (10 if quick else 20)  # the peak comes with the compile and the first steps
    config = C.bench_config(tiny=tiny)
    store, decisions = C.synthetic_inputs(scenes=2 if tiny else C.SYNTH_SCENES,
                                          seconds=12.0 if tiny else C.SYNTH_SECONDS, config=config)  # fmt: skip
    workdir = C.WORK / ("mem-train-tiny" if tiny else "mem-train")
    shutil.rmtree(workdir, ignore_errors=True)  # a fresh run, not a resume
    overrides = ["inputs.source=store", f"inputs.train_store={store}", f"inputs.val_store={store}",
                 f"inputs.train_decisions={decisions}", f"inputs.val_decisions={decisions}", f"train.num_steps={steps}",
                 f"train.log_every={steps}", f"train.checkpoint_every={steps}", "train.warmup_steps=1",
                 "train.allow_pooled_anchors=True"]  # fmt: skip
    if tiny:
        overrides += ["model.d_model=32", "model.num_heads=2", "model.decoder_layers=1", "model.mlp_ratio=2",
                      "data.max_agents=16", "data.max_polylines=16", "train.batch_size=8"]  # fmt: skip
    experiment = str(C.REPO / "experiments" / "default.py")
    floor, _ = peak_rss_mib([sys.executable, "-c", FLOOR], timeout=timeout)
    train, _ = peak_rss_mib(_nsjax() + ["train", "--config", experiment, "--workdir", str(workdir), "--no-eval"] + overrides,
                            timeout=timeout)  # fmt: skip
    C.log(f"memory: floor {floor:.0f} MiB, training phase ({steps} steps) {train:.0f} MiB")
    if tiny:
        eval_store, eval_decisions, frames = store, decisions, None
    else:
        eval_store, eval_decisions = C.ego_val_inputs()
        frames = 6019
    evaluation, tail = peak_rss_mib(_nsjax() + ["eval", "--config", experiment, "--workdir", str(workdir), "--store",
                                                str(eval_store), "--decisions", str(eval_decisions), "--out",
                                                str(workdir / "eval-mem")] + overrides, timeout=timeout)  # fmt: skip
    C.log(f"memory: evaluation {evaluation:.0f} MiB")
    ram = C.machine().get("memory_gib", float("nan")) * 1024
    return [
        C.row("memory_train_peak_vs_floor", train / floor, "x", a=f"peak RSS of `nsjax train` (default config, {steps} steps)",
              b="peak RSS of a bare `import jax, nsjax` process", a_value=train, b_value=floor, unit_ab="MiB",
              fraction_of_ram=train / ram),
        C.row("memory_eval_peak_vs_floor", evaluation / floor, "x",
              a=f"peak RSS of `nsjax eval` over {frames or 'the tiny store'} frames", b="peak RSS of a bare `import jax, nsjax` process",
              a_value=evaluation, b_value=floor, unit_ab="MiB", fraction_of_ram=evaluation / ram),
    ]  # fmt: skip


if __name__ == "__main__":
    sys.exit(C.section_main(run, __doc__))
