"""`train(config, workdir) -> TrainResult`: the whole training job, resumable (`nsjax train` evaluates after it).

Inputs are prepared on first use (see `nsjax.workdir.inputs`), with
`train.pack_buckets` > 0 each batch is packed to the agents and polylines it
holds (`nsjax.data.packing`: the step compiles once per bucket of shapes),
with `train.pack_rows` the encoder works on the valid tokens only (one row
capacity per run, `packing.fit_row_capacity`),
metrics are pulled to the host only every `log_every` steps, and a
checkpoint (model, optimiser, step, grain iterator) is written
every `checkpoint_every` steps and at the end. Re-running with the same
workdir resumes from the latest checkpoint and continues the same run.

Compiling ahead (`runtime.compile_ahead`; off, they compile in turn at the
same points): the planner's initialisation and the train step's first
batch are compiled on a worker thread while the inputs are still being
prepared. XLA compiles with the GIL released, and what follows the train
store (its decisions, the validation store and its decisions) is Python on
one core, so the compiles take the core it leaves idle. Tracing and
lowering stay on the calling thread (Python: on a worker they would only
contend for the GIL). The step is lowered for the abstract state and the
first batch's shapes, read from the train store without decisions (a Decision's shapes and dtypes do not
depend on them); jit's cache then holds the executable, and the loop's first
call of the same jitted step runs it without tracing or compiling again.

`train` reads top to bottom: `_set_up` (config checks, processes, mesh,
optimiser, checkpoint manager), the inputs, `_build` (the planner, resumed
or started), `_train_steps`, and a frozen `TrainResult`. Compiling ahead
(`_CompileAhead`) and where the wall time goes (`_WallTime`) wrap those
parts without changing what they compute: a first reading can skip them.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import pathlib
import time
from collections.abc import Callable

import grain
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import nnx

from nsjax import losses, model as model_lib, optim, types
from nsjax.data import augment as augment_lib, packing, pipeline, store as store_lib
from nsjax.runtime import tuning as tuning_lib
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


def make_data_iterator(config: ml_collections.ConfigDict, prepared: inputs_lib.Inputs, *, read_options: dict):
    """This process's rows of every global batch (all processes draw the same global batches), read ahead with
    `read_options` (`grain.ReadOptions`' keywords, as `runtime.small_read_ahead` decides)."""
    dataset = _train_dataset(config, prepared.train_store, prepared.train_decisions)
    return iter(dataset.to_iter_dataset(grain.ReadOptions(**read_options)))


def prepare_inputs(
    config: ml_collections.ConfigDict, workdir, dist: distributed.Settings, *, on_train_store=None
) -> inputs_lib.Inputs:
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
        print(
            "nsjax train: packing valid tokens into rows: "
            + (
                f"{rows.tokens} scene tokens, {rows.polylines} polylines per group of "
                f"{config.train.batch_size // rows.groups} samples"
                if rows
                else "no (too little padding to pay)"
            )
        )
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


def _lower_ahead(
    config: ml_collections.ConfigDict,
    store_dir,
    *,
    initializer: model_lib.Initializer,
    tx,
    mesh,
    key,
    start: int,
    compiler: concurrent.futures.Executor,
    compiled: dict,
    options: dict | None,
) -> _Ahead:
    """Anchors and row capacity from the train store `store_dir`, the train step, and its lowering for batch
    `start` (the first this run takes) submitted to `compiler` (unless `start` is past the last step), compiled
    with `options`. The anchors are fitted once the compile runs: the lowering needs only their shape."""
    rows = fit_rows(config, store_dir, groups=int(mesh.devices.size))
    graphdef, state = state_lib.abstract_state(initializer.abstract_model(), tx, step_lib.replicated(mesh))
    train_step = step_lib.make_train_step(
        graphdef,
        tx,
        make_loss_fn(config),
        mesh,
        schedule=optim.learning_rate_schedule(config.train),
        augment=make_augment(config),
        compiler_options=options,
    )
    first_step = None
    if start < config.train.num_steps:
        host = _host_batch(_train_dataset(config, store_dir, decisions_dir=None)[start], _pack_buckets(config), rows)
        lowered = train_step.trace(state, step_lib.abstract_batch(host, mesh), key).lower()
        first_step = compiler.submit(_timed(lowered.compile, compiled, "first step"))
    anchors = model_lib.fit_anchors(config, store_dir)
    return _Ahead(anchors=anchors, rows=rows, train_step=train_step, first_step=first_step)


def _save_config(config, workdir: pathlib.Path) -> None:
    (workdir / "config.json").write_text(config.to_json_best_effort(indent=2))


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What `train` hands back; every process gets its own (process 0 reports for all).

    Attributes:
      step: updates applied in the final state (those of a resumed run included), = `train.num_steps`.
      steps_run: updates this call applied (0 when the workdir was already trained to `train.num_steps`).
      metrics: the last logged scalars, each the mean over the steps since the line before: `loss` and its terms
        (`loss/...`, unitless), `norm/...`, `learning_rate`, `throughput/samples_per_s` (samples/s); {} when
        no step ran.
      checkpoint_dir: the workdir's orbax checkpoint directory (`WORKDIR/checkpoints`).
      log: the metrics log, one JSON line per logged step (`WORKDIR/logs/metrics.jsonl`).
      state: the final `TrainState`, replicated over the run's mesh.
      graphdef: the planner's graph (`local_model(graphdef, state)` is the trained planner).
      abstract_model: the planner's shapes, `jax.ShapeDtypeStruct` leaves (`checkpoint.load_planner` restores into
        them without tracing the planner again).
      inputs: the train and validation stores and their decisions.
      is_main: whether this is process 0, the one that writes the workdir's files and reports.
      seconds: wall seconds (s) per phase, each timed once: `inputs` (the lowerings of the compiles ahead
        included), `model` (building or restoring it, waiting for those compiles), `first_step` (this run's
        first), `steps` (the others, host pulls and logging included), `checkpoints` (the saves).
      compiled_ahead: seconds (s) each compile ahead took on the worker thread (`initialisation`, `first step`),
        beside the inputs: overlapped, so not part of `seconds`.
    """

    step: int
    steps_run: int
    metrics: dict[str, float]
    checkpoint_dir: pathlib.Path
    log: pathlib.Path
    state: state_lib.TrainState
    graphdef: nnx.GraphDef
    abstract_model: nnx.Module
    inputs: inputs_lib.Inputs
    is_main: bool
    seconds: dict[str, float]
    compiled_ahead: dict[str, float]


@dataclasses.dataclass(frozen=True)
class _Run:
    """What every part of a run shares, set up before any data work."""

    config: ml_collections.ConfigDict
    workdir: pathlib.Path
    dist: distributed.Settings
    mesh: jax.sharding.Mesh
    tx: optax.GradientTransformation
    key: jax.Array
    manager: ocp.CheckpointManager
    is_main: bool
    tuning: tuning_lib.Tuning


def _set_up(config: ml_collections.ConfigDict, workdir) -> _Run:
    """Checks the config, joins the other processes (multi-host) and makes the mesh, optimiser and checkpoints."""
    workdir = pathlib.Path(workdir)
    check_config(config)  # bad values fail here, before any data work
    workdir.mkdir(parents=True, exist_ok=True)
    dist = distributed.settings(config)
    distributed.initialize(dist)
    is_main = jax.process_index() == 0
    mesh = step_lib.make_mesh(config.train.num_devices)
    if config.train.batch_size % mesh.devices.size:
        raise ValueError(f"train.batch_size={config.train.batch_size} does not split over {mesh.devices.size} devices")
    return _Run(
        config=config,
        workdir=workdir,
        dist=dist,
        mesh=mesh,
        tx=optim.make_optimizer(config.train),
        key=jax.random.PRNGKey(config.seed),
        is_main=is_main,
        tuning=tuning_lib.decide(config.runtime),
        manager=checkpoint.make_manager(workdir, keep=config.train.keep_checkpoints),
    )


class _WallTime:
    """Where a run's wall time goes: seconds per phase (`TrainResult.seconds`), each span counted once."""

    PHASES = ("inputs", "model", "first_step", "steps", "checkpoints")

    def __init__(self):
        self.seconds = dict.fromkeys(self.PHASES, 0.0)

    @contextlib.contextmanager
    def phase(self, name: str):
        clock = time.perf_counter()
        yield
        self.seconds[name] += time.perf_counter() - clock


class _InTurn(concurrent.futures.Executor):
    """An executor that runs each task when it is submitted, on the calling thread (`runtime.compile_ahead` off)."""

    def submit(self, fn, /, *args, **kwargs) -> concurrent.futures.Future:
        future = concurrent.futures.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as e:  # noqa: BLE001 - raised where the result is asked for, as a worker's would be
            future.set_exception(e)
        return future


class _CompileAhead:
    """The compiles set going before the inputs are ready (see the module docstring), as a context manager around
    the run's preparation: the planner's initialisation at `start()`, the first train step once the inputs report
    the train store (`on_train_store`). Leaving the block, after an error too, does not wait for a compile nobody
    needs."""

    def __init__(self, run: _Run):
        self._run = run
        self.seconds: dict[str, float] = {}  # each compile's own time on the worker thread, beside the inputs
        self._compiler = (
            concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="nsjax-compile")
            if run.tuning.compile_ahead
            else _InTurn()
        )
        self.initializer: model_lib.Initializer | None = None  # lowered at `start()`
        self._init: concurrent.futures.Future | None = None
        self._ahead: _Ahead | None = None

    def __enter__(self) -> _CompileAhead:
        return self

    def __exit__(self, *exc) -> None:
        self._compiler.shutdown(wait=False, cancel_futures=True)

    def start(self) -> None:
        """Lowers the planner's initialisation here and compiles it on the worker thread."""
        self.initializer = model_lib.lower_initialization(self._run.config)
        self._init = self._compiler.submit(_timed(self.initializer.compile, self.seconds, "initialisation"))

    def on_train_store(self, store_dir) -> None:
        run = self._run
        if run.is_main and run.tuning.compile_ahead:
            print(
                "nsjax train: compiling the planner's initialisation and first train step beside the input preparation"
            )
        self._ahead = _lower_ahead(
            run.config,
            store_dir,
            initializer=self.initializer,
            tx=run.tx,
            mesh=run.mesh,
            key=run.key,
            start=run.manager.latest_step() or 0,
            compiler=self._compiler,
            compiled=self.seconds,
            options=run.tuning.step_compiler_options(),
        )

    @property
    def ahead(self) -> _Ahead:
        """What was set going once the train store existed."""
        if self._ahead is None:
            raise RuntimeError("the inputs never reported their train store")
        return self._ahead

    def initialisation(self):
        """The compiled initialisation (waits for its compile)."""
        return self._init.result()

    def wait_for_first_step(self) -> None:
        """Before the first call: that call then finds the executable in jit's cache."""
        if self.ahead.first_step is not None:
            self.ahead.first_step.result()


@dataclasses.dataclass(frozen=True)
class _Ready:
    """A run ready for its first step (this call's: a resumed run starts at its checkpoint's step)."""

    graphdef: nnx.GraphDef
    state: state_lib.TrainState
    train_step: Callable
    rows: types.RowCapacity | None
    data_iter: object  # grain's iterator of this process's batches, positioned at `state.step`
    inputs: inputs_lib.Inputs
    abstract_model: nnx.Module


def _resume_or_start(run: _Run, state: state_lib.TrainState, data_iter) -> state_lib.TrainState:
    """The state to train from: the workdir's newest checkpoint that loads (the data iterator restored with it in
    place), else `train.init_from`'s parameters, else `state` as initialised."""
    config, manager = run.config, run.manager
    if manager.latest_step() is not None:
        checkpoint.check_matches_run(config, run.workdir)
        state = checkpoint.restore(manager, state, data_iter, move_damaged=True)
        print(f"nsjax train: resumed from {manager.directory} at step {int(state.step)}")
    elif config.train.init_from:
        state = checkpoint.restore_params_from(config.train.init_from, state)
        state = step_lib.replicate(state, run.mesh)
        print(f"nsjax train: initialised parameters from {config.train.init_from}")
    return state


def _build(run: _Run, prepared: inputs_lib.Inputs, compiles: _CompileAhead) -> _Ready:
    """The planner built from the compiled initialisation, resumed or started, and the run's record in the
    workdir (its config and anchors, which `checkpoint.load_planner` needs)."""
    ahead = compiles.ahead
    model = compiles.initializer.build(ahead.anchors, compiles.initialisation())
    graphdef, state = state_lib.init_state(model, run.tx)
    state = step_lib.replicate(state, run.mesh)
    data_iter = make_data_iterator(run.config, prepared, read_options=run.tuning.read_options())
    state = _resume_or_start(run, state, data_iter)
    if run.is_main:
        _save_config(run.config, run.workdir)
        np.save(run.workdir / "anchors.npy", np.asarray(ahead.anchors))
    compiles.wait_for_first_step()
    return _Ready(
        graphdef=graphdef,
        state=state,
        train_step=ahead.train_step,
        rows=ahead.rows,
        data_iter=data_iter,
        inputs=prepared,
        abstract_model=compiles.initializer.abstract_model(),
    )


@dataclasses.dataclass
class _LogWindow:
    """The steps since the last log line: their metrics (still on device) and the samples they took."""

    pending: list = dataclasses.field(default_factory=list)
    samples: int = 0
    since: float = dataclasses.field(default_factory=time.perf_counter)


def _log(done: int, window: _LogWindow, logger: logs.MetricsLogger, bar) -> dict[str, float]:
    """The window's mean scalars, checked finite and written at step `done`."""
    with distributed.peer_errors(f"step {done}"):
        pulled = jax.device_get(window.pending)  # the only host pull: every log_every steps
    last = {k: float(np.mean([m[k] for m in pulled])) for k in pulled[-1]}
    logs.check_finite(done, last)
    last["throughput/samples_per_s"] = window.samples / (time.perf_counter() - window.since)
    logger.write(done, last)
    bar.set_postfix(loss=f"{last['loss']:.3f}", sps=f"{last['throughput/samples_per_s']:.0f}")
    return last


def _train_steps(
    run: _Run, ready: _Ready, wall: _WallTime, *, progress: bool
) -> tuple[state_lib.TrainState, dict[str, float], pathlib.Path]:
    """Steps from the ready state to `train.num_steps`, logging and checkpointing on the way; the final state,
    the last logged scalars and the log's path."""
    config = run.config
    state, train_step, data_iter = ready.state, ready.train_step, ready.data_iter
    logger = logs.MetricsLogger(run.workdir, enabled=run.is_main, resume_step=int(state.step))
    start, total = int(state.step), config.train.num_steps
    bar = _progress(start, total, enabled=progress and run.is_main)
    window, last = _LogWindow(), {}
    buckets = _pack_buckets(config)
    shapes = set()  # the packed shapes (and row capacities) the step has been given
    try:
        for step in range(start, total):
            # the first step's compile and run apart from the steady steps (the one extra sync of a run)
            with wall.phase("first_step" if step == start else "steps"):
                host = _host_batch(next(data_iter), buckets, ready.rows)
                shapes.add((host.capacity,) + tuple(np.shape(x) for x in jax.tree.leaves(host)))
                batch = step_lib.shard_batch(host, run.mesh)
                with distributed.peer_errors(f"step {step + 1}"):
                    state, metrics = train_step(state, batch, run.key)
                    if step == start:
                        jax.block_until_ready(metrics)
            done = step + 1
            with wall.phase("steps"):
                window.pending.append(metrics)
                window.samples += config.train.batch_size
                if done % config.train.log_every == 0 or done == total:
                    last = _log(done, window, logger, bar)
                    window = _LogWindow()
            if done % config.train.checkpoint_every == 0 or done == total:
                with wall.phase("checkpoints"):
                    checkpoint.save(run.manager, state, data_iter)
            bar.update(1)
    finally:  # a failed step's error line then starts on a line of its own, not after the bar
        bar.close()
    logger.close()
    _check_one_trace_per_shape(train_step, shapes)
    return state, last, logger.path


def _check_one_trace_per_shape(train_step, shapes: set) -> None:
    """RuntimeError where the step was traced more often than it was given batch shapes: a retrace per step
    would compile every step."""
    if train_step.num_traces() > len(shapes):
        raise RuntimeError(
            f"train step traced {train_step.num_traces()} times for {len(shapes)} batch shape(s); "
            "dtypes or static arguments changed between steps"
        )


def train(config: ml_collections.ConfigDict, workdir, *, progress: bool = True) -> TrainResult:
    """Trains to `config.train.num_steps` in `workdir` (resuming its latest checkpoint): set up, prepare the
    inputs and the planner (compiling ahead beside them), step, report."""
    run = _set_up(config, workdir)
    wall = _WallTime()
    with _CompileAhead(run) as compiles:
        with wall.phase("inputs"):
            compiles.start()
            prepared = prepare_inputs(config, run.workdir, run.dist, on_train_store=compiles.on_train_store)
        with wall.phase("model"):
            ready = _build(run, prepared, compiles)
    start = int(ready.state.step)
    state, last, log = _train_steps(run, ready, wall, progress=progress)
    if run.is_main:
        print(f"nsjax train: checkpoints in {run.manager.directory} (step {int(state.step)}), logs in {log}")
    return TrainResult(
        step=int(state.step),
        steps_run=config.train.num_steps - start,
        metrics=last,
        checkpoint_dir=pathlib.Path(run.manager.directory),
        log=log,
        state=state,
        graphdef=ready.graphdef,
        abstract_model=ready.abstract_model,
        inputs=prepared,
        is_main=run.is_main,
        seconds=wall.seconds,
        compiled_ahead=compiles.seconds,
    )


def _progress(start: int, total: int, *, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=start, desc="train", disable=not enabled, unit="step", dynamic_ncols=True)


def local_model(graphdef: nnx.GraphDef, state: state_lib.TrainState) -> nnx.Module:
    """The planner of a replicated `state` from this process's own copy (no collective needed)."""
    local = jax.tree.map(lambda x: x.addressable_data(0), (state.params, state.rest))
    return nnx.merge(graphdef, *local)
