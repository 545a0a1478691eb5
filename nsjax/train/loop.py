"""`train(config, workdir)`: the whole training job, resumable (`nsjax train` evaluates after it).

Inputs are prepared on first use (see `nsjax.train.inputs`), with
`train.pack_buckets` > 0 each batch is packed to the agents and polylines it
holds (`nsjax.data.packing`: the step compiles once per bucket of shapes),
with `train.pack_rows` the encoder works on the valid tokens only (one row
capacity per run, `packing.fit_row_capacity`),
metrics are pulled to the host only every `log_every` steps, and a
checkpoint (model, optimiser, step, grain iterator) is written
every `checkpoint_every` steps and at the end. Re-running with the same
workdir resumes from the latest checkpoint and continues the same run.
"""

from __future__ import annotations

import pathlib
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx

from nsjax import losses, model as model_lib, types
from nsjax.data import augment as augment_lib, packing, pipeline, store as store_lib
from nsjax.train import checkpoint, distributed, inputs as inputs_lib, logs, optim, step as step_lib
from nsjax.train.config import check_config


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


def make_data_iterator(config: ml_collections.ConfigDict, prepared: inputs_lib.Inputs):
    """This process's rows of every global batch (all processes draw the same global batches)."""
    dataset = pipeline.make_dataset(
        prepared.train_store,
        decisions_dir=prepared.train_decisions,
        batch_size=config.train.batch_size,
        seed=config.seed,
        shuffle=True,
        repeat=True,
        allow_missing_decisions=False,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
    )
    return iter(dataset)


def prepare_inputs(config: ml_collections.ConfigDict, workdir, dist: distributed.Settings) -> inputs_lib.Inputs:
    """Process 0 prepares data and decisions; the others wait, then find them complete."""
    if jax.process_index() == 0:
        prepared = inputs_lib.prepare(config, workdir)
    distributed.barrier("inputs-prepared", int(config.train.prepare_timeout_s))
    if jax.process_index() != 0:
        prepared = inputs_lib.prepare(config, workdir)
    return prepared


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


def _save_config(config, workdir: pathlib.Path) -> None:
    (workdir / "config.json").write_text(config.to_json_best_effort(indent=2))


def train(config: ml_collections.ConfigDict, workdir, *, progress: bool = True) -> dict:
    """Trains to `config.train.num_steps`; returns the last logged scalars, paths, the final state, the inputs, and
    `seconds`: wall seconds spent preparing inputs, building (or restoring) the model, in the first step of this
    run (its compile), the other steps (host pulls and logging included) and the checkpoint saves."""
    workdir = pathlib.Path(workdir)
    check_config(config)  # bad values fail here, before any data work
    workdir.mkdir(parents=True, exist_ok=True)
    dist = distributed.settings(config)
    distributed.initialize(dist)
    is_main = jax.process_index() == 0
    clock = time.perf_counter()
    prepared = prepare_inputs(config, workdir, dist)
    seconds = {"inputs": time.perf_counter() - clock}  # where the wall time went (printed by `nsjax train`)
    clock = time.perf_counter()
    mesh = step_lib.make_mesh(config.train.num_devices)
    if config.train.batch_size % mesh.devices.size:
        raise ValueError(f"train.batch_size={config.train.batch_size} does not split over {mesh.devices.size} devices")

    anchors = model_lib.fit_anchors(config, prepared.train_store)
    model = model_lib.build_model(config, anchors)
    tx = optim.make_optimizer(config.train)
    graphdef, state = step_lib.init_state(model, tx)
    state = step_lib.replicate(state, mesh)
    data_iter = make_data_iterator(config, prepared)

    manager = checkpoint.make_manager(workdir, keep=config.train.keep_checkpoints)
    if manager.latest_step() is not None:
        state = checkpoint.restore(manager, state, data_iter, move_damaged=True)
        print(f"nsjax train: resumed from {manager.directory} at step {int(state.step)}")
    elif config.train.init_from:
        state = checkpoint.restore_params_from(config.train.init_from, state)
        state = step_lib.replicate(state, mesh)
        print(f"nsjax train: initialised parameters from {config.train.init_from}")
    if is_main:
        _save_config(config, workdir)
        np.save(workdir / "anchors.npy", np.asarray(anchors))

    train_step = step_lib.make_train_step(graphdef, tx, make_loss_fn(config), mesh, schedule=optim.learning_rate_schedule(config.train),
                                      augment=make_augment(config))
    key = jax.random.PRNGKey(config.seed)
    logger = logs.MetricsLogger(workdir, enabled=is_main, resume_step=int(state.step))
    start, total = int(state.step), config.train.num_steps
    bar = _progress(start, total, enabled=progress and is_main)
    pending, last, t0, seen = [], {}, time.perf_counter(), 0
    buckets = config.train.pack_buckets if jax.process_count() == 1 else 0  # processes must agree on shapes
    rows = fit_rows(config, prepared.train_store, groups=int(mesh.devices.size))
    seconds["model"] = time.perf_counter() - clock
    seconds.update(first_step=0.0, steps=0.0, checkpoints=0.0)
    shapes = set()  # the packed shapes (and row capacities) the step has been given
    for step in range(start, total):
        clock = time.perf_counter()
        host = packing.pack_batch(next(data_iter), buckets)
        host = host.replace(capacity=packing.row_capacity(host, rows))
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
            "steps_run": total - start}


def _progress(start: int, total: int, *, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=start, desc="train", disable=not enabled, unit="step", dynamic_ncols=True)


def local_model(graphdef: nnx.GraphDef, state: step_lib.TrainState) -> nnx.Module:
    """The planner of a replicated `state` from this process's own copy (no collective needed)."""
    local = jax.tree.map(lambda x: x.addressable_data(0), (state.params, state.rest))
    return nnx.merge(graphdef, *local)
