"""Training: schedule, one end-to-end run on the smoke config, resume after a crash,
1-vs-2-device equality, and the evaluation it ends with."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
import threading
import time

import jax
import numpy as np
import pytest
from flax import nnx

from nsjax import config as config_lib, model as model_lib
from nsjax.cli.train import time_budget
from nsjax.data import decisions as decisions_store, pipeline, store as store_lib
from nsjax import optim
from nsjax.runtime import tuning
from nsjax.train import logs, loop, step as step_lib
from nsjax.workdir import checkpoint, inputs, state as state_lib
from tests.conftest import REPO_ROOT

SMOKE = REPO_ROOT / "experiments" / "smoke.py"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("smoke-data")


def smoke_config(data_dir, *overrides):
    return config_lib.load_config(SMOKE, [f"inputs.data_dir={str(data_dir)!r}", "train.log_every=1", *overrides])


def test_schedule_warms_up_then_decays_to_the_floor():
    c = config_lib.load_config(
        SMOKE, ["train.num_steps=100", "train.warmup_steps=10", "train.learning_rate=1e-3", "train.end_lr_factor=0.1"]
    )
    lr = optim.learning_rate_schedule(c.train)
    np.testing.assert_allclose([lr(0), lr(5), lr(10), lr(100)], [0.0, 5e-4, 1e-3, 1e-4], rtol=1e-5)
    # Cosine half-way through the decay: floor + (peak - floor) / 2.
    np.testing.assert_allclose(lr(55), 1e-4 + 0.5 * (1e-3 - 1e-4), rtol=1e-4)


def test_nan_guard_names_the_metric():
    with pytest.raises(logs.TrainingDiverged, match=r"step 7.*loss/trajectory"):
        logs.check_finite(7, {"loss": 1.0, "loss/trajectory": float("nan")})


class _Crash(RuntimeError):
    pass


def test_train_resume_after_crash_continues_the_same_run(tmp_path, data_dir, monkeypatch):
    overrides = ("train.num_steps=4", "train.checkpoint_every=2")
    straight = loop.train(smoke_config(data_dir, *overrides), tmp_path / "straight", progress=False)
    assert straight.step == 4

    # Every logged line has every loss term, finite, and the learning rate.
    lines = [json.loads(l) for l in open(straight.log)]
    assert [l["step"] for l in lines] == [1, 2, 3, 4]
    for term in ("trajectory", "mode_cls", "residual", "smoothness", "action_cls"):
        assert all(np.isfinite(l[f"loss/{term}"]) for l in lines), term
    assert lines[0]["learning_rate"] == 0.0 and lines[1]["learning_rate"] > 0.0
    assert os.listdir(tmp_path / "straight" / "tensorboard")

    real_save = checkpoint.save

    def save_then_crash(manager, state, it, **kw):
        real_save(manager, state, it, **kw)
        if int(state.step) == 2:
            raise _Crash("simulated kill after the step-2 checkpoint")

    monkeypatch.setattr(checkpoint, "save", save_then_crash)
    with pytest.raises(_Crash):
        loop.train(smoke_config(data_dir, *overrides), tmp_path / "crashed", progress=False)
    monkeypatch.setattr(checkpoint, "save", real_save)
    resumed = loop.train(smoke_config(data_dir, *overrides), tmp_path / "crashed", progress=False)
    assert resumed.step == 4
    # Same data order (grain iterator restored) and the same dropout (fold_in by step).
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=2e-6),
        straight.state.params,
        resumed.state.params,
    )
    np.testing.assert_allclose(resumed.metrics["loss"], straight.metrics["loss"], rtol=1e-5)


def test_evaluation_writes_metrics_and_table(tmp_path, data_dir, capsys):
    from nsjax.evaluate import run

    c = smoke_config(data_dir, "train.num_steps=2")
    loop.train(c, tmp_path, progress=False)
    result = run.evaluate(c, tmp_path)
    written = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    for key in ("l2_1s", "l2_avg", "col_3s", "tpc_avg", "tpc_scene_1s", "uniad_l2_3s", "feasibility", "provenance"):
        assert key in written, key
    assert written["provenance"]["checkpoint_step"] == 2
    assert written["provenance"]["stp3"]["protocol"] == "stp3"
    assert 0.0 <= written["l2_1s"] <= written["l2_3s"] < 50.0  # a trained-for-2-steps planner, still finite metres
    preds = np.load(tmp_path / "eval" / "predictions.npz")
    assert preds["chosen"].shape[0] == result["throughput"]["frames"]
    out = capsys.readouterr().out
    assert "L2 (m)" in out and "TPC (m)" in out and str(tmp_path / "eval" / "metrics.json") in out


def test_time_budget_line_by_hand():
    spent = {"inputs": 1.0, "model": 2.0, "first_step": 3.0, "steps": 4.0, "checkpoints": 0.5, "evaluation": 1.5}
    ahead = {"initialisation": 7.0, "first step": 16.5}  # overlapped with the inputs: not in the sum
    assert time_budget(spent, 5, ahead) == (
        "12.0 s: inputs 1.0 s, model 2.0 s, first step 3.0 s, 4 more steps 4.0 s, checkpoints 0.5 s, evaluation 1.5 s; "
        "compiled beside the inputs: initialisation 7.0 s, first step 16.5 s"
    )
    resumed = dict(spent, first_step=0.0, steps=0.0, evaluation=0.0)
    assert time_budget(resumed, 0) == "3.5 s: inputs 1.0 s, model 2.0 s, checkpoints 0.5 s, evaluation 0.0 s"


def test_first_step_runs_the_executable_compiled_ahead(tmp_path, data_dir):
    """The initialisation and the train step are compiled once each, on the worker thread, while the inputs are
    prepared: the loop's first call of the step finds its executable in jit's cache (no second compile)."""
    compiles = []

    def listen(event, duration, **info):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append((info.get("fun_name", ""), threading.current_thread().name))

    def run(steps: int) -> loop.TrainResult:
        compiles.clear()
        jax.monitoring.register_event_duration_secs_listener(listen)
        try:
            result = loop.train(
                smoke_config(data_dir, f"train.num_steps={steps}", "train.checkpoint_every=3"), tmp_path, progress=False
            )
        finally:
            jax.monitoring.unregister_event_duration_listener(listen)
        assert result.step == steps
        steps_compiled = [thread for name, thread in compiles if "train_step" in name]
        inits = [thread for name, thread in compiles if "initialize" in name]
        assert len(steps_compiled) == 1 and steps_compiled[0].startswith("nsjax-compile"), compiles
        assert len(inits) == 1 and inits[0].startswith("nsjax-compile"), compiles
        assert set(result.compiled_ahead) == {"initialisation", "first step"}
        assert min(result.compiled_ahead.values()) > 0
        return result

    run(3)
    # Resumed at step 3: lowered for batch 3 (the restored iterator's next), still one compile of the step.
    assert run(5).steps_run == 2


def test_prepare_calls_on_train_store_once_the_train_store_exists_before_the_rest(tmp_path):
    """The compile-ahead hook: called once, with a complete train store, before its decisions are made (so the
    step compiles beside them); a second prepare (everything complete) calls it again."""
    c = smoke_config(tmp_path / "data", "inputs.train_scenes=2", "data.synthetic_seconds=8.0")
    seen = []

    def on_train_store(store_dir):
        seen.append(
            (
                store_dir,
                len(store_lib.open_store(store_dir)),
                (tmp_path / "data" / "train" / "decisions" / decisions_store.DECISIONS_FILE).exists(),
            )
        )

    prepared = inputs.prepare(c, tmp_path, on_train_store=on_train_store)
    assert len(seen) == 1
    store_dir, samples, train_decided = seen[0]
    assert store_dir == prepared.train_store and samples == len(store_lib.open_store(prepared.train_store)) > 0
    assert not train_decided
    assert (prepared.train_decisions / decisions_store.DECISIONS_FILE).is_file() and prepared.val_store.is_dir()
    inputs.prepare(c, tmp_path, on_train_store=on_train_store)
    assert len(seen) == 2 and seen[1][0] == prepared.train_store and seen[1][2]


def test_the_validation_split_made_in_the_background_equals_the_one_made_here(tmp_path, capsys):
    """The background process (spawned, at the lowest CPU priority) writes the same validation store and decisions
    as preparing it after the train split does, and its printed lines reach this process's output."""
    made = {}
    for where in ("here", "background"):
        c = smoke_config(
            tmp_path / where / "data", "inputs.train_scenes=2", "inputs.val_scenes=1", "data.synthetic_seconds=8.0"
        )
        made[where] = inputs.prepare(c, tmp_path / where, background=where == "background")
        out = capsys.readouterr().out
        assert f"wrote store {made[where].val_store}: " in out and f"{made[where].val_decisions}" in out
    a, b = (store_lib.open_store(made[w].val_store) for w in ("here", "background"))
    assert len(a) == len(b) > 0
    for x, y in zip(
        jax.tree.leaves(a.samples(np.arange(len(a)))), jax.tree.leaves(b.samples(np.arange(len(b)))), strict=True
    ):
        np.testing.assert_array_equal(x, y)
    here, there = (np.load(made[w].val_decisions / decisions_store.DECISIONS_FILE) for w in ("here", "background"))
    assert sorted(here.files) == sorted(there.files)
    for k in here.files:
        np.testing.assert_array_equal(here[k], there[k])

    c = smoke_config(tmp_path / "again" / "data", "inputs.val_scenes=1", "data.synthetic_seconds=8.0")
    with inputs.BackgroundSplit(c, tmp_path / "again" / "data", "val") as split:
        done = split.result()
    assert done.pid != os.getpid() and done.niceness == min(os.nice(0) + tuning.BACKGROUND_NICENESS, 19)
    assert done.store == tmp_path / "again" / "data" / "val" / "store" and "wrote synthetic" in done.output


def test_a_failing_background_split_fails_prepare_naming_its_input(tmp_path):
    """An error in the background process (here: no validation scenes to generate) is raised by prepare, as it
    would be were the split made here."""
    c = smoke_config(tmp_path / "data", "inputs.train_scenes=2", "inputs.val_scenes=0", "data.synthetic_seconds=8.0")
    with pytest.raises(ValueError, match="num_scenes must be >= 1, got 0"):
        inputs.prepare(c, tmp_path)


def test_initialization_lowered_ahead_builds_the_planner_nnx_jit_builds(data_dir):
    """The initialisation lowered for the anchors' shape (anchors an argument, not a constant) draws every leaf
    exactly as one `nnx.jit` of the Planner with the anchors as a constant does, compiled with XLA's defaults and
    with the cheaper LLVM level `Initializer.compile` uses on CPU; other anchors fail, named."""
    c = smoke_config(data_dir)
    anchors = np.random.default_rng(0).normal(size=(3 * c.model.modes_per_command, c.model.horizon, 2))
    initializer = model_lib.lower_initialization(c)
    assert initializer.anchors_shape == anchors.shape
    assert jax.default_backend() == "cpu" and initializer.compiler_options == {"xla_backend_optimization_level": 1}
    reference = nnx.jit(lambda: model_lib.Planner(c.model, anchors, rngs=nnx.Rngs(params=c.seed, dropout=c.seed + 1)))()
    for built in (initializer.build(anchors, initializer.lowered.compile()), initializer.build(anchors)):
        assert nnx.graphdef(built) == nnx.graphdef(reference)
        for a, b in zip(_leaf_values(nnx.state(built)), _leaf_values(nnx.state(reference)), strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
    abstract = initializer.abstract_model()
    assert [(x.shape, x.dtype) for x in jax.tree.leaves(nnx.state(abstract))] == [
        (x.shape, x.dtype) for x in jax.tree.leaves(nnx.state(built))
    ]
    with pytest.raises(ValueError, match=r"anchors shape \(3, 6, 2\) != \(18, 6, 2\)"):
        initializer.build(anchors[:3])


def _leaf_values(tree) -> list[np.ndarray]:
    """Every leaf as numpy (typed PRNG keys as their key data), in tree order."""

    def value(x):
        return np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x)

    return [value(x) for x in jax.tree.leaves(tree)]


def test_load_planner_restores_the_trained_state_into_an_abstract_model(tmp_path, data_dir):
    c = smoke_config(data_dir, "train.num_steps=2")
    t0 = time.perf_counter()
    result = loop.train(c, tmp_path, progress=False)
    wall = time.perf_counter() - t0
    # where the wall time went: each phase once, nothing counted twice
    spent = result.seconds
    assert set(spent) == {"inputs", "model", "first_step", "steps", "checkpoints"} and min(spent.values()) >= 0
    assert result.steps_run == 2 and spent["first_step"] > 0 and spent["steps"] > 0
    with pytest.raises(dataclasses.FrozenInstanceError):  # a result, not a scratch pad
        result.step = 0
    assert sum(spent.values()) <= wall
    trained = loop.local_model(result.graphdef, result.state)
    restored, step = checkpoint.load_planner(c, tmp_path)
    assert step == 2
    want, got = nnx.state(trained), nnx.state(restored)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(_leaf_values(got), _leaf_values(want), strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)  # the checkpoint's values, not a fresh initialisation's
    # Restored into the run's own abstract planner (what `nsjax train` evaluates): the same planner, leaf for leaf.
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(nnx.state(result.abstract_model)))
    again, step = checkpoint.load_planner(c, tmp_path, abstract_model=result.abstract_model)
    assert step == 2 and nnx.graphdef(again) == nnx.graphdef(restored)
    for a, b in zip(_leaf_values(nnx.state(again)), _leaf_values(want), strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    # The abstract planner is build_model's structure without values: same graph, same leaf shapes and dtypes.
    anchors = np.load(tmp_path / "anchors.npy")
    built, abstract = model_lib.build_model(c, anchors), model_lib.abstract_model(c, anchors)
    assert nnx.graphdef(abstract) == nnx.graphdef(built)
    leaves = jax.tree.leaves(nnx.state(abstract))
    assert leaves and all(isinstance(x, jax.ShapeDtypeStruct) for x in leaves)
    assert [(x.shape, x.dtype) for x in leaves] == [(x.shape, x.dtype) for x in jax.tree.leaves(nnx.state(built))]


TWO_DEVICE_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    from nsjax import config as config_lib, model as model_lib, optim
    from nsjax.data import pipeline
    from nsjax.train import loop, step as step_lib
    from nsjax.workdir import inputs, state as state_lib

    assert jax.device_count() == 2, jax.devices()
    config = config_lib.load_config(sys.argv[1], [f"inputs.data_dir={sys.argv[2]!r}"])
    prepared = inputs.prepare(config, sys.argv[2])
    anchors = model_lib.fit_anchors(config, prepared.train_store)
    it = iter(pipeline.make_dataset(prepared.train_store, decisions_dir=prepared.train_decisions,
                                    batch_size=config.train.batch_size, seed=0))
    batches = [next(it) for _ in range(2)]
    tx = optim.make_optimizer(config.train)
    out = {}
    for n in (1, 2):
        mesh = step_lib.make_mesh(n)
        graphdef, state = state_lib.init_state(model_lib.build_model(config, anchors), tx)
        state = jax.device_put(state, step_lib.replicated(mesh))
        train_step = step_lib.make_train_step(graphdef, tx, loop.make_loss_fn(config), mesh)
        losses = []
        for b in batches:
            state, m = train_step(state, step_lib.shard_batch(b, mesh), jax.random.PRNGKey(0))
            losses.append({k: float(v) for k, v in m.items()})
        out[n] = {"losses": losses, "compiles": train_step.num_traces(),
                  "params": [float(np.sum(np.abs(np.asarray(x)))) for x in jax.tree.leaves(state.params)]}
    print("RESULT " + json.dumps(out))
    """
)


def test_one_and_two_devices_give_the_same_losses(data_dir, tmp_path):
    script = tmp_path / "two_devices.py"
    script.write_text(TWO_DEVICE_SCRIPT)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, str(script), str(SMOKE), str(data_dir)], capture_output=True, text=True,
                          cwd=REPO_ROOT, env=env, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.split("RESULT ", 1)[1])
    one, two = result["1"], result["2"]
    assert one["compiles"] == 1 and two["compiles"] == 1  # compiled once, never retraced
    for a, b in zip(one["losses"], two["losses"]):
        for k in a:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-5, err_msg=k)
    # Per-leaf sums of |param| run from 1e-6 to 2e2. A leaf with (almost) no gradient moves only by Adam's
    # normalised float noise, which the 2-device all-reduce order changes (one such leaf: 3.4e-6 vs 1.5e-5 on
    # one CPU, equal on another); a real divergence (a wrong gradient mean) shifts sums by far more than 1e-4.
    np.testing.assert_allclose(one["params"], two["params"], rtol=1e-4, atol=1e-4)


def test_train_step_counts_a_retrace_when_shapes_change(data_dir):
    config = smoke_config(data_dir)
    prepared = inputs.prepare(config, data_dir)
    anchors = model_lib.fit_anchors(config, prepared.train_store)
    tx = optim.make_optimizer(config.train)
    mesh = step_lib.make_mesh(1)
    graphdef, state = state_lib.init_state(model_lib.build_model(config, anchors), tx)
    state = jax.device_put(state, step_lib.replicated(mesh))
    train_step = step_lib.make_train_step(graphdef, tx, loop.make_loss_fn(config), mesh)
    it = iter(
        pipeline.make_dataset(
            prepared.train_store, decisions_dir=prepared.train_decisions, batch_size=config.train.batch_size, seed=0
        )
    )
    batch = next(it)
    key = jax.random.PRNGKey(0)
    for _ in range(2):
        state, _ = train_step(state, step_lib.shard_batch(batch, mesh), key)
    assert train_step.num_traces() == 1
    half = jax.tree.map(lambda x: np.asarray(x)[: config.train.batch_size // 2], batch)
    train_step(state, step_lib.shard_batch(half, mesh), key)
    assert train_step.num_traces() == 2


def test_sequential_scheduler_option_is_known_and_changes_no_number(data_dir):
    mesh = step_lib.make_mesh(1)
    on = tuning.decide(None, "cpu")
    assert on.step_compiler_options() == tuning.SEQUENTIAL_SCHEDULER  # this XLA:CPU knows the option
    assert not tuning.xla_knows((("xla_cpu_no_such_option", True),))  # unknown: refused, no abort
    config = smoke_config(data_dir)
    prepared = inputs.prepare(config, data_dir)
    anchors = model_lib.fit_anchors(config, prepared.train_store)
    tx = optim.make_optimizer(config.train)
    batch = next(
        iter(
            pipeline.make_dataset(
                prepared.train_store, decisions_dir=prepared.train_decisions, batch_size=config.train.batch_size, seed=0
            )
        )
    )
    metrics = []
    for options in (on.step_compiler_options(), None):
        graphdef, state = state_lib.init_state(model_lib.build_model(config, anchors), tx)
        train_step = step_lib.make_train_step(graphdef, tx, loop.make_loss_fn(config), mesh, compiler_options=options)
        _, m = train_step(
            jax.device_put(state, step_lib.replicated(mesh)), step_lib.shard_batch(batch, mesh), jax.random.PRNGKey(0)
        )
        metrics.append({k: float(v) for k, v in m.items()})
    for k in metrics[0]:  # scheduling orders the same ops: the same numbers up to float reassociation
        np.testing.assert_allclose(metrics[0][k], metrics[1][k], rtol=1e-5, atol=1e-7, err_msg=k)


def test_stage2_starts_from_stage1_parameters(tmp_path, data_dir):
    stage1 = loop.train(
        smoke_config(data_dir, "train.num_steps=2", "model.use_asp=False"), tmp_path / "s1", progress=False
    )
    c2 = smoke_config(
        data_dir, "train.num_steps=1", "train.learning_rate=0.0", f"train.init_from={str(tmp_path / 's1')!r}"
    )
    stage2 = loop.train(c2, tmp_path / "s2", progress=False)
    assert "decision_embedder" in stage2.state.params and "decision_embedder" not in stage1.state.params
    # With a zero learning rate the shared parameters are exactly stage 1's.
    shared = stage1.state.params["heads"]
    jax.tree.map(
        lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), shared, stage2.state.params["heads"]
    )


def test_a_quantity_set_in_one_section_reaches_the_others():
    """model.horizon is data.num_future (configs.SHARED): a 12-step model gets 12-step data, not a mismatch."""
    c = config_lib.load_config(SMOKE, ["model.horizon=12"])
    assert c.data.num_future == 12 and c.model.horizon == 12
    c = config_lib.load_config(SMOKE, ["data.num_history=2"])
    assert c.model.history_steps == 2
