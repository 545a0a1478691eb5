"""`train(config, workdir)`: the whole training job, resumable (`nsjax train` evaluates after it).

Inputs are prepared on first use (see `nsjax.workdir.inputs`), with
`train.pack_buckets` > 0 each batch is packed to the agents and polylines it
holds (`nsjax.data.packing`: the step compiles once per bucket of shapes),
with `train.pack_rows` the encoder works on the valid tokens only (one row
capacity per run, `packing.fit_row_capacity`),
metrics are pulled to the host only every `log_every` steps, and a
checkpoint (model, optimiser, step, grain iterator) is written
every `checkpoint_every` steps and at the end. Re-running with the same
workdir resumes from the latest checkpoint and continues the same run.

Compiling ahead: the planner's initialisation and the train step's first
batch are compiled on a worker thread while the inputs are still being
prepared. XLA compiles with the GIL released, and what follows the train
store (its decisions, the validation store and its decisions) is Python on
one core, so the compiles (~7 s and ~17 s at `make train`'s config) take
the core it leaves idle. Tracing and lowering stay on the calling thread
(Python: on a worker they would only contend for the GIL). The step is
lowered for the abstract state and the first batch's shapes, read from
the train store without decisions (a Decision's shapes and dtypes do not
depend on them); jit's cache then holds the executable, and the loop's first
call of the same jitted step runs it without tracing or compiling again.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import pathlib
import time
from collections.abc import Callable

import grain
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from nsjax import losses, model as model_lib, optim, types
from nsjax.data import augment as augment_lib, packing, pipeline, store as store_lib
from nsjax.train import distributed, logs, step as step_lib
from nsjax.workdir import checkpoint, inputs as inputs_lib, state as state_lib
from nsjax.workdir.config import check_config


def make_loss_fn(config: ml_collections.ConfigDict):
    def loss_fn(model, batch):
        plan = model(batch.sample, batch.decision, deterministic=False, capacity=batch.capacity)
        return losses.total_loss(plan, batch.sample, batch.decision, config.loss)

    return loss_fn


def make_augment(config: ml_collections.ConfigDict):
    """`augment(batch, key) -> batch` mirroring each row with probability train.mirror_probability; None at 0."""
    p = float(config.train.mirror_probability)
    if p <= 0:
        return None

    def augment(batch, key):
        flip = jax.random.bernoulli(key, p, jnp.shape(batch.sample.command))
        sample, decision = augment_lib.mirror(batch.sample, batch.decision, flip)
        return batch.replace(sample=sample, decision=decision)

    return augment


def _train_dataset(config: ml_collections.ConfigDict, store_dir, decisions_dir):
    """This process's rows of every global batch (all processes draw the same global batches); batch k is step k's."""
    return pipeline.make_dataset(
        store_dir,
        decisions_dir=decisions_dir,
        batch_size=config.train.batch_size,
        seed=config.seed,
        shuffle=True,
        repeat=True,
        allow_missing_decisions=False,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
    )


# grain's default read-ahead (16 threads, 500 batches) is sized for remote disks: here it held ~580 MB of batches
# (peak RSS of 100 steps at make train's config 2.11 -> 1.53 GiB with these) and ran 16 threads against the loop's
# GIL. Two threads stay far ahead: a batch takes ~10 ms to read and join, a step ~180 ms.
READ_OPTIONS = {"num_threads": 2, "prefetch_buffer_size": 8}


def make_data_iterator(config: ml_collections.ConfigDict, prepared: inputs_lib.Inputs):
    """This process's rows of every global batch (all processes draw the same global batches)."""
    dataset = _train_dataset(config, prepared.train_store, prepared.train_decisions)
    return iter(dataset.to_iter_dataset(grain.ReadOptions(**READ_OPTIONS)))


def prepare_inputs(config: ml_collections.ConfigDict, workdir, dist: distributed.Settings, *,
                   on_train_store=None) -> inputs_lib.Inputs:
    """Process 0 prepares data and decisions; the others wait, then find them complete. `on_train_store(path)` is
    called in every process once the train store exists (`inputs.prepare`)."""
    if jax.process_index() == 0:
        prepared = inputs_lib.prepare(config, workdir, on_train_store=on_train_store)
    distributed.barrier("inputs-prepared", int(config.train.prepare_timeout_s))
    if jax.process_index() != 0:
        prepared = inputs_lib.prepare(config, workdir, on_train_store=on_train_store)
    return prepared


def _pack_buckets(config: ml_collections.ConfigDict) -> int:
    return config.train.pack_buckets if jax.process_count() == 1 else 0  # processes must agree on shapes


def _host_batch(host, buckets: int, rows: types.RowCapacity | None):
    """A batch from the iterator, packed as the step takes it (`pack_batch`, then its row capacity)."""
    host = packing.pack_batch(host, buckets)
    return host.replace(capacity=packing.row_capacity(host, rows))


def fit_rows(config: ml_collections.ConfigDict, store_dir, *, groups: int) -> types.RowCapacity | None:
    """The row capacity of a run on the train store `store_dir` (`train.pack_rows`; `groups`: one per device),
    None where rows are not packed.

    Multi-process runs do not pack: whether a batch fits is decided on the whole batch, which no process holds."""
    if not config.train.pack_rows or jax.process_count() > 1:
        return None
    rows = packing.fit_row_capacity(store_lib.open_store(store_dir), batch_size=config.train.batch_size, groups=groups)
    if jax.process_index() == 0:
        print("nsjax train: packing valid tokens into rows: "
              + (f"{rows.tokens} scene tokens, {rows.polylines} polylines per group of "
                 f"{config.train.batch_size // rows.groups} samples" if rows else "no (too little padding to pay)"))
    return rows


@dataclasses.dataclass
class _Ahead:
    """What the run sets going once its train store exists (see the module docstring).

    Attributes:
      anchors: (M, T, 2) the mode anchors fitted on the train store.
      rows: the run's row capacity (`fit_rows`).
      train_step: the jitted train step.
      first_step: the compile of its lowering for the run's first batch (its result is what jit's cache holds),
        None where no step is left to run.
    """

    anchors: np.ndarray
    rows: types.RowCapacity | None
    train_step: Callable
    first_step: concurrent.futures.Future | None


def _timed(fn: Callable, seconds: dict, name: str) -> Callable:
    def run():
        clock = time.perf_counter()
        out = fn()
        seconds[name] = time.perf_counter() - clock
        return out

    return run


def _lower_ahead(config: ml_collections.ConfigDict, store_dir, *, initializer: model_lib.Initializer, tx, mesh,
                 key, start: int, compiler: concurrent.futures.Executor, compiled: dict) -> _Ahead:
    """Anchors and row capacity from the train store `store_dir`, the train step, and its lowering for batch
    `start` (the first this run takes) submitted to `compiler` (unless `start` is past the last step). The anchors
    are fitted once the compile runs: the lowering needs only their shape."""
    rows = fit_rows(config, store_dir, groups=int(mesh.devices.size))
    graphdef, state = state_lib.abstract_state(initializer.abstract_model(), tx, step_lib.replicated(mesh))
    train_step = step_lib.make_train_step(graphdef, tx, make_loss_fn(config), mesh,
                                          schedule=optim.learning_rate_schedule(config.train), augment=make_augment(config))
    first_step = None
    if start < config.train.num_steps:
        host = _host_batch(_train_dataset(config, store_dir, decisions_dir=None)[start], _pack_buckets(config), rows)
        lowered = train_step.trace(state, step_lib.abstract_batch(host, mesh), key).lower()
        first_step = compiler.submit(_timed(lowered.compile, compiled, "first step"))
    anchors = model_lib.fit_anchors(config, store_dir)
    return _Ahead(anchors=anchors, rows=rows, train_step=train_step, first_step=first_step)


def _save_config(config, workdir: pathlib.Path) -> None:
    (workdir / "config.json").write_text(config.to_json_best_effort(indent=2))


def train(config: ml_collections.ConfigDict, workdir, *, progress: bool = True) -> dict:
    """Trains to `config.train.num_steps`; returns the last logged scalars, paths, the final state, the inputs,
    `seconds`: wall seconds spent preparing inputs (the lowerings of the compiles ahead included), building (or
    restoring) the model and waiting for those compiles, in the first step of this run, the other steps (host
    pulls and logging included) and the checkpoint saves, and `compiled_ahead`: the seconds each compile took on
    the worker thread, beside the inputs (overlapped: not part of the wall time), and `abstract_model`: the
    planner's shapes (`checkpoint.load_planner` restores into them)."""
    workdir = pathlib.Path(workdir)
    check_config(config)  # bad values fail here, before any data work
    workdir.mkdir(parents=True, exist_ok=True)
    dist = distributed.settings(config)
    distributed.initialize(dist)
    is_main = jax.process_index() == 0
    mesh = step_lib.make_mesh(config.train.num_devices)
    if config.train.batch_size % mesh.devices.size:
        raise ValueError(f"train.batch_size={config.train.batch_size} does not split over {mesh.devices.size} devices")
    tx = optim.make_optimizer(config.train)
    key = jax.random.PRNGKey(config.seed)
    manager = checkpoint.make_manager(workdir, keep=config.train.keep_checkpoints)
    clock = time.perf_counter()
    compiled = {}  # seconds each compile took on the worker thread (beside the input preparation)
    compiler = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="nsjax-compile")
    try:
        initializer = model_lib.lower_initialization(config)
        init = compiler.submit(_timed(initializer.compile, compiled, "initialisation"))
        ahead = []

        def on_train_store(store_dir):
            if is_main:
                print("nsjax train: compiling the planner's initialisation and first train step beside the input preparation")
            ahead.append(_lower_ahead(config, store_dir, initializer=initializer, tx=tx, mesh=mesh, key=key,
                                      start=manager.latest_step() or 0, compiler=compiler, compiled=compiled))

        prepared = prepare_inputs(config, workdir, dist, on_train_store=on_train_store)
        (ahead,) = ahead
        seconds = {"inputs": time.perf_counter() - clock}  # where the wall time went (printed by `nsjax train`)
        clock = time.perf_counter()
        model = initializer.build(ahead.anchors, init.result())
        graphdef, state = state_lib.init_state(model, tx)
        state = step_lib.replicate(state, mesh)
        data_iter = make_data_iterator(config, prepared)
        if manager.latest_step() is not None:
            checkpoint.check_matches_run(config, workdir)
            state = checkpoint.restore(manager, state, data_iter, move_damaged=True)
            print(f"nsjax train: resumed from {manager.directory} at step {int(state.step)}")
        elif config.train.init_from:
            state = checkpoint.restore_params_from(config.train.init_from, state)
            state = step_lib.replicate(state, mesh)
            print(f"nsjax train: initialised parameters from {config.train.init_from}")
        if is_main:
            _save_config(config, workdir)
            np.save(workdir / "anchors.npy", np.asarray(ahead.anchors))
        if ahead.first_step is not None:
            ahead.first_step.result()  # before the first call: that call then finds the executable in jit's cache
    finally:
        compiler.shutdown(wait=False, cancel_futures=True)  # after an error: do not wait for a compile nobody needs

    train_step, rows = ahead.train_step, ahead.rows
    logger = logs.MetricsLogger(workdir, enabled=is_main, resume_step=int(state.step))
    start, total = int(state.step), config.train.num_steps
    bar = _progress(start, total, enabled=progress and is_main)
    pending, last, t0, seen = [], {}, time.perf_counter(), 0
    buckets = _pack_buckets(config)
    seconds["model"] = time.perf_counter() - clock
    seconds.update(first_step=0.0, steps=0.0, checkpoints=0.0)
    shapes = set()  # the packed shapes (and row capacities) the step has been given
    for step in range(start, total):
        clock = time.perf_counter()
        host = _host_batch(next(data_iter), buckets, rows)
        shapes.add((host.capacity,) + tuple(np.shape(x) for x in jax.tree.leaves(host)))
        batch = step_lib.shard_batch(host, mesh)
        with distributed.peer_errors(f"step {step + 1}"):
            state, metrics = train_step(state, batch, key)
            if step == start:  # its compile and run, apart from the steady steps (the one extra sync of a run)
                jax.block_until_ready(metrics)
                seconds["first_step"] = time.perf_counter() - clock
                clock = time.perf_counter()
        pending.append(metrics)
        seen += config.train.batch_size
        done = step + 1
        if done % config.train.log_every == 0 or done == total:
            with distributed.peer_errors(f"step {done}"):
                pulled = jax.device_get(pending)  # the only host pull: every log_every steps
            last = {k: float(np.mean([m[k] for m in pulled])) for k in pulled[-1]}
            logs.check_finite(done, last)
            elapsed = time.perf_counter() - t0
            last["throughput/samples_per_s"] = seen / elapsed
            logger.write(done, last)
            bar.set_postfix(loss=f"{last['loss']:.3f}", sps=f"{last['throughput/samples_per_s']:.0f}")
            pending, t0, seen = [], time.perf_counter(), 0
        seconds["steps"] += time.perf_counter() - clock
        if done % config.train.checkpoint_every == 0 or done == total:
            clock = time.perf_counter()
            checkpoint.save(manager, state, data_iter)
            seconds["checkpoints"] += time.perf_counter() - clock
        bar.update(1)
    bar.close()
    logger.close()
    if train_step.num_traces() > len(shapes):  # compile once per packed shape
        raise RuntimeError(f"train step traced {train_step.num_traces()} times for {len(shapes)} batch shape(s); "
                           "dtypes or static arguments changed between steps")
    if is_main:
        print(f"nsjax train: checkpoints in {manager.directory} (step {int(state.step)}), logs in {logger.path}")
    return {"step": int(state.step), "metrics": last, "checkpoint_dir": str(manager.directory), "log": str(logger.path),
            "state": state, "graphdef": graphdef, "is_main": is_main, "inputs": prepared, "seconds": seconds,
            "compiled_ahead": compiled, "steps_run": total - start, "abstract_model": initializer.abstract_model()}


def _progress(start: int, total: int, *, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=start, desc="train", disable=not enabled, unit="step", dynamic_ncols=True)


def local_model(graphdef: nnx.GraphDef, state: state_lib.TrainState) -> nnx.Module:
    """The planner of a replicated `state` from this process's own copy (no collective needed)."""
    local = jax.tree.map(lambda x: x.addressable_data(0), (state.params, state.rest))
    return nnx.merge(graphdef, *local)
