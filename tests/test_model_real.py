"""The planner and its v0 estimate on real nuScenes-mini samples (ScenarioNet scenes -> store)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx

from nsjax import losses, model, types, vocab
from nsjax.data import convert, store


@pytest.fixture(scope="module")
def real_samples(shared_data, tmp_path_factory) -> types.Sample:
    out = tmp_path_factory.mktemp("model_real") / "store"
    convert.convert_source("scenarionet", out, input_path=shared_data / "nuscenes-mini-scenarionet", progress=False)
    st = store.open_store(out)
    return st.samples(np.arange(len(st)))


def test_v0_from_history_matches_measured_speed(real_samples):
    s = real_samples
    ok = np.asarray(s.ego_history.valid).all(-1) & np.asarray(s.ego_state.valid)
    assert ok.sum() > 300
    measured = np.asarray(s.ego_state.speed)[ok]  # the logged velocity along the heading, not keyframe poses
    second = np.asarray(jax.jit(model.estimate_initial_speed)(s.ego_history))[ok]
    first = (
        -np.asarray(s.ego_history.xy)[ok, -1, 0] / -np.asarray(s.ego_history.time)[ok, -1]
    )  # last interval's mean speed
    err2, err1 = np.abs(second - measured), np.abs(first - measured)
    # Measured on these 364 keyframes: mean 0.26 / median 0.09 m/s (second order) vs 0.30 / 0.11 (first order).
    assert err2.mean() < 0.35 and np.median(err2) < 0.15
    assert err2.mean() < err1.mean()


def test_planner_and_losses_on_a_real_batch(real_samples):
    s = real_samples
    full = np.asarray(s.future.valid).all(-1)
    k = 6
    anchors = model.fit_mode_anchors(s.future.xy, s.future.valid, s.command, modes_per_command=k, seed=0)
    assert np.all(anchors[vocab.code("command", "left") * k :][:k, -1, 1] >= 2.0)
    config = model.get_section()
    config.d_model, config.num_heads, config.mlp_ratio, config.scene_layers, config.decoder_layers = 16, 2, 2, 1, 1
    m = model.Planner(config, anchors, rngs=nnx.Rngs(0))
    idx = np.flatnonzero(full)[:: max(1, full.sum() // 8)][:8]
    batch = jax.tree.map(lambda x: np.asarray(x)[idx], s)
    decision = types.Decision(
        action=np.zeros(8, np.int32),
        speed=np.full(8, vocab.code("speed", "slow"), np.int32),
        tier=np.zeros(8, np.int32),
        valid=np.ones(8, bool),
    )
    graphdef, params, rest = nnx.split(m, nnx.Param, ...)

    @jax.jit
    def run(params, sample, decision):
        plan = nnx.merge(graphdef, params, rest)(sample, decision, deterministic=True)
        return plan, losses.total_loss(plan, sample, decision, losses.get_section())

    plan, (total, terms) = run(params, batch, decision)
    plan.validate()
    assert plan.modes.shape == (8, 3 * k, config.horizon, 2)
    assert all(np.isfinite(float(v)) for v in terms.values())
    # "slow" (4 m/s) pulls a faster ego down and a slower one up.
    v0 = np.asarray(plan.initial_speed - plan.velocity_bias)
    b = np.asarray(plan.velocity_bias)
    assert np.all(np.sign(b[np.abs(v0 - 4.0) > 0.1]) == np.sign(4.0 - v0[np.abs(v0 - 4.0) > 0.1]))
