"""nsjax.model: shapes over batch dims, jit, flags, decision paths, KBM decoding and its gradients."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.test_util import check_grads

from nsjax import kbm, model, types, vocab
from nsjax.model import _layers

T, H, A, P, V, G, K = 6, 4, 5, 4, 3, 3, 6
M = 3 * K
B2 = (2, 2)  # the batch dims of most tests: one compiled forward serves them all


D = 16


def small_config(**overrides):
    """Tiny sizes: compile time, not width, dominates these tests."""
    c = model.get_section()
    c.d_model, c.num_heads, c.mlp_ratio = D, 2, 2
    c.scene_layers, c.decoder_layers = 1, 1
    c.dropout = 0.1  # exercised by the dropout test; off in deterministic calls
    for key, value in overrides.items():
        c[key] = value
    return c


def random_sample(seed: int, batch: tuple[int, ...], first_without_history: bool = False) -> types.Sample:
    """A random but physically shaped Sample: ego driving ~5 m/s along +x, agents and polylines partly valid.

    first_without_history: the first sample of the batch is a scene's first keyframe (no past pose)."""
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.normal(size=batch + s).astype(np.float32)  # noqa: E731
    b = lambda *s, p=0.8: rng.random(batch + s) < p  # noqa: E731
    speed = (3.0 + 4.0 * rng.random(batch)).astype(np.float32)
    times = -0.5 * np.arange(H, 0, -1, dtype=np.float32)  # -2.0 ... -0.5 s, oldest first
    hist = np.stack([speed[..., None] * times, 0.05 * f(H)], axis=-1)
    agent_valid = b(A)
    hist_valid = np.ones(batch + (H,), bool)
    if first_without_history:
        hist_valid.reshape(-1, H)[0] = False
    return types.Sample(
        index=np.zeros(batch, np.int32),
        scene_index=np.zeros(batch, np.int32),
        frame_index=np.zeros(batch, np.int32),
        timestamp=np.zeros(batch, np.float32),
        ego_pose=f(3),
        ego_history=types.Trajectory(
            xy=hist,
            yaw=0.02 * f(H),
            valid=hist_valid,
            time=np.where(hist_valid, np.broadcast_to(times, batch + (H,)), 0.0).astype(np.float32),
        ),
        ego_state=types.EgoState(speed=speed, acceleration=f(), yaw_rate=0.1 * f(), valid=b()),
        future=types.Trajectory(
            xy=np.cumsum(np.stack([np.abs(3 + f(T)), 0.3 * f(T)], -1), axis=-2),
            yaw=0.1 * f(T),
            valid=b(T, p=0.9),
            time=np.broadcast_to(0.5 * np.arange(1, T + 1, dtype=np.float32), batch + (T,)),
        ),
        command=rng.integers(0, vocab.NUM_COMMANDS, batch).astype(np.int32),
        agents=types.Agents(
            boxes=types.Boxes(center=20 * f(A, 2), size=np.abs(f(A, 2)) + 1, yaw=f(A), valid=agent_valid),
            velocity=3 * f(A, 2),
            category=rng.integers(0, vocab.NUM_CATEGORIES, batch + (A,)).astype(np.int32),
            valid=agent_valid,
        ),
        future_boxes=types.Boxes(center=10 * f(T, G, 2), size=np.abs(f(T, G, 2)) + 1, yaw=f(T, G), valid=b(T, G)),
        map=types.Polylines(
            points=30 * f(P, V, 2),
            kind=rng.integers(0, vocab.NUM_MAP_KINDS, batch + (P,)).astype(np.int32),
            valid=b(P, V),
        ),
    )


def random_decision(seed: int, batch: tuple[int, ...], valid_p: float = 1.0) -> types.Decision:
    rng = np.random.default_rng(seed)
    return types.Decision(
        action=rng.integers(0, vocab.NUM_ACTIONS, batch).astype(np.int32),
        speed=rng.integers(0, vocab.NUM_SPEEDS, batch).astype(np.int32),
        tier=rng.integers(0, vocab.NUM_RULE_TYPES, batch).astype(np.int32),
        valid=rng.random(batch) < valid_p,
    )


def anchors(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(np.abs(rng.normal(size=(M, T, 2))) * [3.0, 0.5], axis=1).astype(np.float32)


@functools.cache
def _planner(seed: int, overrides: tuple) -> model.Planner:
    return model.Planner(small_config(**dict(overrides)), anchors(), rngs=nnx.Rngs(seed))


def planner(seed: int = 0, **overrides) -> model.Planner:
    """Built once per configuration (initialisation compiles per shape); tests must not change it."""
    return _planner(seed, tuple(sorted(overrides.items())))


@functools.partial(jax.jit, static_argnums=0)
def _forward(graphdef, state, sample, decision):
    return nnx.merge(graphdef, state)(sample, decision, deterministic=True)


def forward(m, sample, decision):
    """Deterministic forward the way the train loop runs it: split at the jit boundary."""
    graphdef, state = nnx.split(m)
    return _forward(graphdef, state, sample, decision)


def test_default_planner_emits_q_plan_of_b_1_m_256():
    config = model.get_section()
    m = nnx.eval_shape(lambda: model.Planner(config, anchors(), rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(m)
    sample = random_sample(0, (2,))

    def encode(state, sample):
        return nnx.merge(graphdef, state).encoder(sample, deterministic=True)

    assert jax.eval_shape(encode, state, sample).shape == (2, 1, 18, 256)
    plan = jax.eval_shape(
        lambda st, s, d: nnx.merge(graphdef, st)(s, d, deterministic=True), state, sample, random_decision(0, (2,))
    )
    assert plan.modes.shape == (2, 18, 6, 2)


def test_plan_shapes_over_batch_dims_and_samples_are_independent():
    batch = B2
    m = planner()
    sample, decision = random_sample(1, batch), random_decision(1, batch)
    plan = forward(m, sample, decision)
    plan.validate()
    assert plan.modes.shape == batch + (M, T, 2)
    assert plan.action_logits.shape == batch + (vocab.NUM_ACTIONS,)
    assert plan.chosen_mode.dtype == jnp.int32
    # Batch dims () give the same plan as that sample inside the batch.
    for i, j in [(0, 0), (1, 1)]:
        one = forward(m, jax.tree.map(lambda x: x[i, j], sample), jax.tree.map(lambda x: x[i, j], decision))
        one.validate()
        assert one.chosen.shape == (T, 2)
        np.testing.assert_allclose(one.modes, plan.modes[i, j], rtol=2e-5, atol=2e-5)
        assert int(one.chosen_mode) == int(plan.chosen_mode[i, j])


def test_kbm_plan_is_rollout_of_bounded_controls_plus_bounded_residual():
    c = small_config()
    m = model.Planner(c, anchors(), rngs=nnx.Rngs(3))
    sample = random_sample(3, B2)
    plan = forward(m, sample, random_decision(3, B2))
    ctrl = plan.controls.as_array()
    assert np.all(np.abs(ctrl[..., 0]) <= c.a_max) and np.all(np.abs(ctrl[..., 1]) <= c.delta_max)
    assert np.all(np.abs(plan.residual) <= c.residual_scale)
    v0 = np.broadcast_to(np.asarray(plan.initial_speed)[..., None], B2 + (M,))
    state0 = np.stack([np.zeros_like(v0), np.zeros_like(v0), v0, np.zeros_like(v0)], -1)
    states = kbm.rollout(jnp.asarray(state0), ctrl, dt=c.dt, wheelbase=c.wheelbase, substeps=c.kbm_substeps)
    np.testing.assert_allclose(plan.baseline, states[..., :2], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(plan.modes, plan.baseline + plan.residual, rtol=1e-6, atol=1e-6)
    # Inference: the chosen mode is the command's highest-scoring mode.
    for i, j in np.ndindex(*B2):
        cmd = int(sample.command[i, j])
        own = np.asarray(plan.mode_logits[i, j, cmd * K : (cmd + 1) * K])
        assert int(plan.chosen_mode[i, j]) == cmd * K + int(np.argmax(own))
        np.testing.assert_array_equal(plan.chosen[i, j], plan.modes[i, j, int(plan.chosen_mode[i, j])])


def test_history_kinematics_use_the_real_uneven_gaps():
    # x(t) = v t + a t^2 / 2 with v = 6 m/s, a = -2 m/s^2 at uneven times (nuScenes gaps 0.40-0.65 s): the
    # quadratic through the last two poses and the origin is exact; a fixed 0.5 s gap would not be.
    v, a = 6.0, -2.0
    t = np.array([-1.95, -1.5, -1.05, -0.45], np.float32)
    xy = np.stack([v * t + 0.5 * a * t**2, np.zeros(H)], -1).astype(np.float32)
    yaw = np.array([-0.3, -0.2, -0.1, -0.045], np.float32)
    full = types.Trajectory(xy=xy, yaw=yaw, valid=np.ones(H, bool), time=t)
    kin = jax.jit(model.history_kinematics)
    k = kin(full)
    np.testing.assert_allclose([k.speed, k.acceleration, k.yaw_rate], [v, a, 0.045 / 0.45], rtol=1e-5)
    assert bool(k.valid) and bool(k.second_order)
    np.testing.assert_allclose(jax.jit(model.estimate_initial_speed)(full), v, rtol=1e-5)
    # Only the last pose valid: the mean speed of the last interval, (0 - x(-0.45)) / 0.45 = 6.45; no acceleration.
    last = full.replace(valid=np.array([False, False, False, True]))
    k1 = kin(last)
    np.testing.assert_allclose(k1.speed, -(v * -0.45 + 0.5 * a * 0.45**2) / 0.45, rtol=1e-5)
    assert float(k1.acceleration) == 0.0 and bool(k1.valid) and not bool(k1.second_order)
    none = kin(full.replace(valid=np.zeros(H, bool), time=np.zeros(H, np.float32)))
    assert float(none.speed) == 0.0 and not bool(none.valid)


def test_history_step_features_are_interval_velocities_over_real_gaps():
    t = np.array([-1.95, -1.5, -1.05, -0.45], np.float32)
    xy = np.stack([8.0 * t, np.zeros(H)], -1).astype(np.float32)
    hist = types.Trajectory(xy=xy, yaw=np.zeros(H, np.float32), valid=np.array([False, True, True, True]), time=t)
    f = np.asarray(jax.jit(lambda h: model.history_step_features(h, velocity_scale=10.0, time_scale=2.0))(hist))
    # Intervals 1-3 end at the next pose (the last at the origin): 8 m/s -> 0.8 each; times / 2 s; invalid rows 0.
    np.testing.assert_allclose(
        f[1:], [[0.8, 0, -0.75, 1], [0.8, 0, -0.525, 1], [0.8, 0, -0.225, 1]], rtol=1e-5, atol=1e-6
    )
    np.testing.assert_array_equal(f[0], 0.0)


def ctra_closed_form(v0, a, w, t):
    """Positions at times t of constant speed rate a and turn rate w from the origin heading +x (w != 0)."""
    v = v0 + a * t
    x = v * np.sin(w * t) / w + a * (np.cos(w * t) - 1.0) / w**2
    y = (v0 - v * np.cos(w * t)) / w + a * np.sin(w * t) / w**2
    return np.stack([x, y], -1)


def test_untrained_kbm_head_reproduces_ctra():
    # Zero raw controls on top of the CTRA prior, rolled out by the KBM under jit, against the closed form.
    c = small_config()
    v0, a, w = np.array([8.0, 3.0]), np.array([0.8, -0.4]), np.array([0.15, -0.3])
    prior = jax.jit(functools.partial(model.ctra_controls, horizon=T, dt=c.dt, wheelbase=c.wheelbase, a_max=c.a_max,
                                      delta_max=c.delta_max))(v0, a, w)  # fmt: skip
    decode = jax.jit(functools.partial(model.kbm_trajectories, a_max=c.a_max, delta_max=c.delta_max, residual_scale=1.0,
                                       dt=c.dt, wheelbase=c.wheelbase, substeps=c.kbm_substeps))  # fmt: skip
    zeros = jnp.zeros((2, 1, T, 2))
    controls, baseline, _ = decode(zeros, zeros, jnp.asarray(v0, jnp.float32), prior=prior)
    np.testing.assert_allclose(controls[:, 0], prior, rtol=1e-5, atol=1e-6)
    t = c.dt * np.arange(1, T + 1)
    want = np.stack([ctra_closed_form(v0[i], a[i], w[i], t) for i in range(2)])
    # Each step turns by w dt exactly (steering from the step's mean speed); within a step the yaw rate
    # follows the speed, a second-order error of a few cm over 3 s.
    np.testing.assert_allclose(baseline[:, 0], want, atol=0.03)
    # Braking to a stop: the prior stops at 0 m/s instead of reversing.
    stop = np.asarray(model.ctra_controls(np.array([2.0]), np.array([-2.0]), np.array([0.0]), horizon=T, dt=0.5,
                                          wheelbase=c.wheelbase, a_max=c.a_max, delta_max=c.delta_max))  # fmt: skip
    np.testing.assert_allclose(stop[0, :, 0], [-2.0, -2.0, 0, 0, 0, 0], atol=1e-6)


def test_untrained_planner_starts_from_the_measured_kinematics():
    # A fresh planner plans CTRA from the history's speed, acceleration and yaw rate, up to its small
    # initial raw outputs; a frame without history gets the learned (positive) speed.
    m = planner()
    sample = random_sample(11, (4,), first_without_history=True)
    plan = forward(m, sample, random_decision(11, (4,), valid_p=0.0))
    start = model.start_state(sample, use_ego_status=False)
    np.testing.assert_allclose(plan.initial_speed[1:], start.speed[1:], rtol=1e-5)
    assert float(plan.initial_speed[0]) > 0.0 and not bool(start.known[0])
    c = small_config()
    prior = model.ctra_controls(start.speed, 0.5 * start.acceleration, start.yaw_rate, horizon=T, dt=c.dt,
                                wheelbase=c.wheelbase, a_max=c.a_max, delta_max=c.delta_max)  # fmt: skip
    np.testing.assert_allclose(plan.controls.as_array()[1:], np.broadcast_to(prior[1:, None], (3, M, T, 2)), atol=0.02)


def test_no_history_start_speed_depends_on_the_command():
    # Frames without a past pose, identical but for the command: under jit the learned start speed differs
    # per command (the head reads the command), and frames with a measured speed keep it whatever the command.
    m = planner()
    sample = random_sample(12, (3,), first_without_history=True)
    blank = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x)[:1], np.shape(x)).copy(), sample)
    blank = blank.replace(command=np.arange(vocab.NUM_COMMANDS, dtype=np.int32))
    plan = forward(m, blank, random_decision(12, (3,), valid_p=0.0))
    v0 = np.asarray(plan.initial_speed)
    assert not bool(model.start_state(blank, use_ego_status=False).known.any())
    assert np.all(v0 > 0.0) and np.min(np.abs(v0[:, None] - v0[None, :]) + np.eye(3)) > 1e-4, v0
    graphdef, state = nnx.split(m)
    q = jax.jit(lambda st, s: nnx.merge(graphdef, st).encoder(s, deterministic=True))(state, blank)[:, 0]
    start = model.start_state(blank, use_ego_status=False)
    start_speed = jax.jit(lambda st, q, cmd: nnx.merge(graphdef, st).start_speed(jnp.mean(q, 1), start, cmd))
    np.testing.assert_allclose(start_speed(state, q, blank.command), v0, rtol=1e-5)
    known = start.replace(known=jnp.ones(3, bool), speed=jnp.array([3.0, 5.0, 7.0]))
    moved = jax.jit(lambda st, q, cmd: nnx.merge(graphdef, st).start_speed(jnp.mean(q, 1), known, cmd))(
        state, q, blank.command[::-1]
    )
    np.testing.assert_allclose(moved, [3.0, 5.0, 7.0])


def test_ego_status_flag_switches_v0_source():
    sample = random_sample(4, (5,))
    sample = sample.replace(ego_state=sample.ego_state.replace(valid=np.array([True, False, True, False, True])))
    from_history = model.initial_speed(sample, use_ego_status=False)
    with_status = model.initial_speed(sample, use_ego_status=True)
    np.testing.assert_allclose(from_history, sample.ego_state.speed, rtol=1e-4)  # history drawn at that speed
    expect = np.where(sample.ego_state.valid, sample.ego_state.speed, from_history)
    np.testing.assert_allclose(with_status, expect, rtol=1e-6)
    m = planner(use_ego_status=True)  # the encoder's ego-status features: traced only
    graphdef, state = nnx.split(m)
    shapes = jax.eval_shape(
        lambda st, s, d: nnx.merge(graphdef, st)(s, d, deterministic=True), state, sample, random_decision(4, (5,))
    )
    assert shapes.modes.shape == (5, M, T, 2)
    assert m.encoder.ego_mlp.layers[0].in_features == 9 * H + 4 + 4  # history steps, derived kinematics, ego status
    assert planner(use_history_kinematics=False).encoder.ego_mlp.layers[0].in_features == 9 * H  # the paper's setting


def test_velocity_bias_hand_values():
    targets = model.speed_target_table(model.SPEED_TARGETS)
    s = {name: vocab.code("speed", name) for name in vocab.SPEEDS}
    speed = jnp.array([s["zero"], s["creep"], s["current"], s["fast"], s["zero"]])
    v0 = jnp.array([6.0, 1.0, 5.0, 10.0, 6.0])
    valid = jnp.array([True, True, True, True, False])
    gate = jnp.zeros(5)  # sigmoid(0) = 1/2
    b = jax.jit(lambda g, sp, v, ok: model.velocity_bias(g, sp, v, ok, targets=targets, max_bias=4.0))(
        gate, speed, v0, valid
    )
    # zero: clip(0 - 6) = -4 -> -2; creep: (1.5 - 1) / 2; current: 0; fast: (12 - 10) / 2; invalid: 0.
    np.testing.assert_allclose(b, [-2.0, 0.25, 0.0, 1.0, 0.0], rtol=1e-6)
    with pytest.raises(ValueError, match="speed_targets"):
        model.speed_target_table({"zero": 0.0})


def test_use_asp_flag_conditions_both_paths():
    sample = random_sample(5, B2)
    d1, d2 = random_decision(5, B2), random_decision(6, B2)
    d2 = d2.replace(speed=np.full(B2, vocab.code("speed", "zero"), np.int32))
    with_asp = planner(use_asp=True)
    p1, p2 = forward(with_asp, sample, d1), forward(with_asp, sample, d2)
    assert not np.allclose(p1.modes, p2.modes)
    assert np.all(np.asarray(p2.velocity_bias) < 0)  # "zero" pulls v0 down for a moving ego
    np.testing.assert_allclose(
        p2.initial_speed, model.initial_speed(sample, use_ego_status=False) + p2.velocity_bias, rtol=1e-6
    )
    # Invalid decisions carry no information: the codes behind them do not matter.
    i1 = forward(with_asp, sample, d1.replace(valid=np.zeros(B2, bool)))
    i2 = forward(with_asp, sample, d2.replace(valid=np.zeros(B2, bool)))
    np.testing.assert_allclose(i1.modes, i2.modes, rtol=1e-6, atol=1e-6)
    assert np.all(np.asarray(i1.velocity_bias) == 0.0)
    # The auxiliary action head sees the scene only, never the decision.
    np.testing.assert_allclose(p1.action_logits, i1.action_logits, rtol=1e-6, atol=1e-6)
    without = planner(use_asp=False)
    assert not hasattr(without, "decision_embedder")
    n1, n2 = forward(without, sample, d1), forward(without, sample, d2)
    np.testing.assert_allclose(n1.modes, n2.modes, rtol=1e-6)
    assert np.all(np.asarray(n1.velocity_bias) == 0.0)
    graphdef, state = nnx.split(without)  # no decision at all: traced only
    shapes = jax.eval_shape(lambda st, s: nnx.merge(graphdef, st)(s, None, deterministic=True), state, sample)
    assert shapes.modes.shape == B2 + (M, T, 2)
    with pytest.raises(ValueError, match="no Decision"):
        graphdef, state = nnx.split(with_asp)
        jax.eval_shape(lambda st, s: nnx.merge(graphdef, st)(s, None, deterministic=True), state, sample)


def test_unknown_fusion_raises():
    with pytest.raises(ValueError, match="decision_fusion"):
        planner(decision_fusion="mul")


def test_use_kbm_false_is_displacement_regression_baseline():
    m = planner(use_kbm=False)
    plan = forward(m, random_sample(8, B2), random_decision(8, B2))
    assert not hasattr(m.heads, "controls") and hasattr(m.heads, "displacement")
    assert np.all(np.asarray(plan.controls.as_array()) == 0.0) and np.all(np.asarray(plan.residual) == 0.0)
    np.testing.assert_array_equal(plan.modes, plan.baseline)
    assert np.any(np.asarray(plan.velocity_bias) != 0)  # ASP still conditions the plan
    n_kbm = sum(x.size for x in jax.tree.leaves(nnx.state(planner(), nnx.Param)))
    n_base = sum(x.size for x in jax.tree.leaves(nnx.state(m, nnx.Param)))
    assert n_base < n_kbm  # one regression head instead of controls + residual heads


def test_dropout_only_when_not_deterministic():
    m = planner()
    sample, decision = random_sample(9, B2), random_decision(9, B2)
    train = nnx.jit(lambda m, s, d: m(s, d, deterministic=False))
    a, b = train(m, sample, decision), train(m, sample, decision)
    assert not np.allclose(a.modes, b.modes)  # the dropout stream advances
    c, d = forward(m, sample, decision), forward(m, sample, decision)
    np.testing.assert_array_equal(c.modes, d.modes)
    assert not np.allclose(a.modes, c.modes)


def test_anchors_are_state_not_params():
    m = planner()
    params = nnx.state(m, nnx.Param)
    anchor_state = nnx.state(m, model.ModeAnchors)
    np.testing.assert_array_equal(jax.tree.leaves(anchor_state)[0], anchors())
    assert all(x.shape != (M, T, 2) for x in jax.tree.leaves(params))


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="anchors shape"):
        model.Planner(small_config(), anchors()[:5], rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="num_heads"):
        model.Planner(small_config(num_heads=5), anchors(), rngs=nnx.Rngs(0))
    m = planner()
    s = random_sample(0, (2,))
    short = s.replace(ego_history=jax.tree.map(lambda x: x[:, 1:], s.ego_history))
    with pytest.raises(ValueError, match="ego_history has 3 steps"):
        m(short, random_decision(0, (2,)), deterministic=True)
    with pytest.raises(ValueError, match="Decision batch dims"):
        m(s, random_decision(0, (3,)), deterministic=True)


def test_camera_style_encoder_can_be_swapped_in():
    class ConstantQuery(nnx.Module):
        """Stands in for a camera backbone: any module emitting (B, 1, M, D)."""

        def __init__(self, *, rngs):
            self.q = nnx.Param(jax.random.normal(rngs.params(), (M, D)))

        def __call__(self, sample, *, deterministic):
            return jnp.broadcast_to(self.q[...], (sample.command.shape[0], 1, M, D))

    m = model.Planner(small_config(), anchors(), rngs=nnx.Rngs(0), encoder=ConstantQuery(rngs=nnx.Rngs(1)))
    plan = forward(m, random_sample(0, B2), random_decision(0, B2))
    plan.validate()
    assert not hasattr(m.encoder, "scene_blocks")

    class WrongShape(ConstantQuery):
        def __call__(self, sample, *, deterministic):
            return jnp.zeros((sample.command.shape[0], M, D))

    bad = model.Planner(small_config(), anchors(), rngs=nnx.Rngs(0), encoder=WrongShape(rngs=nnx.Rngs(1)))
    with pytest.raises(ValueError, match=r"expected \(B, 1, M, D\)"):
        bad(random_sample(0, (2,)), random_decision(0, (2,)), deterministic=True)


def test_gradients_through_whole_decoder_are_correct():
    """check_grads (float64) on decision embedding -> fusion -> heads -> KBM -> residual, w.r.t.
    Q_plan, v0 and every decoder parameter."""

    class NoEncoder(nnx.Module):  # the check starts from Q_plan
        def __call__(self, sample, *, deterministic):
            raise AssertionError("not used")

    c = small_config(d_model=8, modes_per_command=1, horizon=4, decision_fusion="concat")
    m = model.Planner(c, np.cumsum(np.ones((3, 4, 2)), axis=1), rngs=nnx.Rngs(0), encoder=NoEncoder())
    with jax.enable_x64(True):
        graphdef, params, rest = nnx.split(m, nnx.Param, ...)
        params = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
        decoder_params = {k: params[k] for k in ("action_head", "unknown_speed", "decision_embedder", "fuse", "heads")}
        rng = np.random.default_rng(0)
        q = jnp.asarray(rng.normal(size=(2, 1, 3, 8)))
        v0 = jnp.array([4.0, 7.5])
        command = jnp.array([0, 2])
        decision = types.Decision(
            action=jnp.array([3, 5]),
            speed=jnp.array([vocab.code("speed", "slow"), vocab.code("speed", "fast")]),
            tier=jnp.zeros(2, jnp.int32),
            valid=jnp.array([True, True]),
        )

        def decode(q, v0, dp):
            p = nnx.merge(graphdef, nnx.merge_state(params, nnx.State(dp)), rest)
            # The second frame has no measured speed: the learned one (and its head) is checked too.
            start = model.StartState(
                speed=v0, acceleration=0.3 * v0 - 1.0, yaw_rate=0.02 * v0, known=jnp.array([True, False])
            )
            plan = p.decode(q, start, command, decision)
            return plan.modes, plan.action_logits, plan.mode_logits

        decode = jax.jit(decode)
        assert decode(q, v0, decoder_params)[0].dtype == jnp.float64
        check_grads(decode, (q, v0, decoder_params), order=1, modes=["rev"], atol=1e-6, rtol=1e-6, eps=1e-6)


def test_every_parameter_learns_from_the_total_loss():
    from nsjax import losses

    m = planner()
    sample, decision = random_sample(10, B2, first_without_history=True), random_decision(10, B2)
    graphdef, params, rest = nnx.split(m, nnx.Param, ...)

    @jax.jit
    def loss(params, sample, decision):
        plan = nnx.merge(graphdef, params, rest)(sample, decision, deterministic=True)
        return losses.total_loss(plan, sample, decision, losses.get_section())

    (total, terms), grads = jax.value_and_grad(loss, has_aux=True)(params, sample, decision)
    assert np.isfinite(float(total)) and set(terms) == {
        "trajectory",
        "mode_cls",
        "residual",
        "smoothness",
        "action_cls",
        "total",
    }
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    dead = [jax.tree_util.keystr(path) for path, g in flat if not np.any(np.asarray(g) != 0)]
    assert not dead, f"parameters without gradient: {dead}"


def test_ego_only_sample_skips_absent_inputs_with_the_same_plan():
    # A store without agents or map (A = G = P = 0) encodes only the ego token. Masked padding tokens
    # contribute nothing to attention, so the lean plan equals the plan of the same frames padded with
    # invalid agents and polylines.
    m = planner()
    padded = random_sample(12, (3,))
    padded = padded.replace(
        agents=jax.tree.map(lambda x: np.zeros_like(x), padded.agents),
        map=jax.tree.map(lambda x: np.zeros_like(x), padded.map),
        future_boxes=jax.tree.map(lambda x: np.zeros_like(x), padded.future_boxes),
    )
    lean = padded.replace(
        agents=jax.tree.map(lambda x: x[:, :0], padded.agents),
        map=jax.tree.map(lambda x: x[:, :0], padded.map),
        future_boxes=jax.tree.map(lambda x: x[:, :, :0], padded.future_boxes),
    )
    decision = random_decision(12, (3,))
    p_lean, p_padded = forward(m, lean, decision), forward(m, padded, decision)
    np.testing.assert_allclose(p_lean.modes, p_padded.modes, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(p_lean.mode_logits, p_padded.mode_logits, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("deterministic", [True, False])
def test_attention_computes_what_flax_multi_head_attention_does(deterministic):
    """The heads-major, 2-D-projection attention against Flax's own MultiHeadAttention call on the same
    parameters and dropout stream (its select-masked, positions-major weights): the same numbers, dropout mask
    included, under jit."""
    rng = np.random.default_rng(0)
    attention = _layers.Attention(16, 4, 0.3, cross=True, rngs=nnx.Rngs(0, dropout=5))
    q = jnp.asarray(rng.normal(size=(3, 7, 16)), jnp.float32)
    kv = jnp.asarray(rng.normal(size=(3, 9, 16)), jnp.float32)
    key_valid = jnp.asarray(rng.random((3, 9)) < 0.5).at[:, 0].set(True)
    graphdef, state = nnx.split(attention)

    @jax.jit
    def ours(state):
        return nnx.merge(graphdef, state)(q, kv, key_valid, deterministic=deterministic)

    @jax.jit
    def flax_reference(state):
        a = nnx.merge(graphdef, state)
        mask = nnx.make_attention_mask(jnp.ones(q.shape[:-1], bool), key_valid)
        mha = nnx.MultiHeadAttention(4, 16, dropout_rate=0.3, decode=False, rngs=nnx.Rngs(0))  # Flax's attention_fn
        nnx.update(mha, nnx.state(a.attn))  # the same parameters and dropout stream
        return q + mha(a.norm_q(q), a.norm_kv(kv), mask=mask, deterministic=deterministic)

    out, ref = ours(state), flax_reference(state)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(out - q))) > 0.1  # the attention did something
