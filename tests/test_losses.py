"""nsjax.losses: every term against hand-computed values under jax.jit, masks, and the combinator."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nsjax import losses, types, vocab

K = 2  # modes per command in these hand examples: M = 6, mode m belongs to command m // 2
M, T = 3 * K, 2
LEFT, RIGHT, STRAIGHT = (vocab.code("command", c) for c in ("left", "right", "straight"))

jit = jax.jit  # every term is checked compiled


def hand_modes():
    """(M, T, 2): modes 0, 1 (left) are perfect copies of the target, to prove they are ignored for 'right'."""
    target = np.array([[1.0, 0.0], [2.0, 0.0]])
    modes = np.zeros((M, T, 2))
    modes[0] = modes[1] = target
    modes[2] = [[1.0, 1.0], [2.0, 1.0]]  # right mode 0: 1 m off at both steps, ADE 1
    modes[3] = [[1.0, 0.0], [2.0, 0.5]]  # right mode 1: 0 and 0.5 m off, ADE 0.25 -> the winner
    modes[4] = modes[5] = target + 10.0
    return jnp.asarray(modes, jnp.float32), jnp.asarray(target, jnp.float32)


def test_winner_and_wta_regression_within_command_modes():
    modes, target = hand_modes()
    valid = jnp.array([True, True])
    cmd = jnp.array(RIGHT)
    assert int(jit(losses.winner_mode)(modes, target, valid, cmd)) == 1
    values, mask = jit(losses.trajectory_regression)(modes, target, valid, cmd)
    np.testing.assert_allclose(values, [0.0, 0.5])  # L1 of mode 3
    np.testing.assert_array_equal(mask, [True, True])
    values, _ = jit(lambda *a: losses.trajectory_regression(*a, norm="l2"))(modes, target, valid, cmd)
    np.testing.assert_allclose(values, [0.0, 0.5], atol=1e-5)
    # With command left the perfect modes win and the loss is 0.
    values, _ = jit(losses.trajectory_regression)(modes, target, valid, jnp.array(LEFT))
    np.testing.assert_allclose(values, [0.0, 0.0], atol=1e-6)
    # A masked step neither counts in the winner choice nor in the values.
    m2 = modes.at[3, 1].set(jnp.array([50.0, 50.0]))
    values, mask = jit(losses.trajectory_regression)(m2, target, jnp.array([True, False]), cmd)
    np.testing.assert_allclose(values, [0.0, 0.0])
    np.testing.assert_array_equal(mask, [True, False])
    with pytest.raises(ValueError, match="norm"):
        losses.trajectory_regression(modes, target, valid, cmd, norm="huber")
    with pytest.raises(ValueError, match="target shape"):
        losses.trajectory_regression(modes, target[:1], valid, cmd)


def test_wta_regression_batched_commands():
    modes, target = hand_modes()
    b_modes = jnp.stack([modes, modes])
    b_target = jnp.stack([target, target])
    values, mask = jit(losses.trajectory_regression)(
        b_modes, b_target, jnp.ones((2, T), bool), jnp.array([RIGHT, STRAIGHT])
    )
    # straight: modes 4, 5 are 10 m off in x and y at each step -> L1 20.
    np.testing.assert_allclose(values, [[0.0, 0.5], [20.0, 20.0]])


def test_all_modes_regression_where_flagged():
    # Flagged frames (no past pose) regress all K command modes: the mean of their per-step L1 errors.
    modes, target = hand_modes()
    b_modes, b_target = jnp.stack([modes, modes]), jnp.stack([target, target])
    cmd = jnp.array([RIGHT, RIGHT])
    values, mask = jit(lambda *a: losses.trajectory_regression(*a, all_modes=jnp.array([False, True])))(
        b_modes, b_target, jnp.ones((2, T), bool), cmd
    )
    # Frame 0: the WTA winner (mode 3): 0, 0.5. Frame 1: mean of mode 2 (1, 1) and mode 3 (0, 0.5).
    np.testing.assert_allclose(values, [[0.0, 0.5], [0.5, 0.75]])
    np.testing.assert_array_equal(mask, np.ones((2, T), bool))
    # The gradient reaches both command modes of the flagged frame and only the winner of the other.
    g = jax.grad(lambda m: losses.trajectory_regression(m, b_target, jnp.ones((2, T), bool), cmd,
                                                        all_modes=jnp.array([False, True]))[0].sum())(b_modes)  # fmt: skip
    touched = np.abs(np.asarray(g)).sum(axis=(-1, -2)) > 0
    np.testing.assert_array_equal(touched, [[0, 0, 0, 1, 0, 0], [0, 0, 1, 1, 0, 0]])


def test_focal_mode_classification_hand_value():
    modes, target = hand_modes()
    valid = jnp.array([True, True])
    logits = jnp.zeros(M).at[3].set(jnp.log(3.0))  # right modes: softmax (1/4, 3/4); the winner is mode 3
    f = jit(lambda lg, g: losses.focal_mode_classification(lg, modes, target, valid, jnp.array(RIGHT), gamma=g))
    value, mask = f(logits, 2.0)
    np.testing.assert_allclose(value, -(0.25**2) * np.log(0.75), rtol=1e-5)
    assert bool(mask)
    value, _ = f(logits, 0.0)  # gamma 0 is cross-entropy
    np.testing.assert_allclose(value, -np.log(0.75), rtol=1e-5)
    # Other commands' logits do not enter the softmax.
    value2, _ = f(logits.at[0].set(100.0), 2.0)
    np.testing.assert_allclose(value2, -(0.25**2) * np.log(0.75), rtol=1e-5)
    # No valid future step: masked out.
    value, mask = jit(
        lambda: losses.focal_mode_classification(logits, modes, target, jnp.zeros(T, bool), jnp.array(RIGHT))
    )()
    assert not bool(mask) and float(value) == 0.0


def test_anisotropic_residual_weights_lateral_10x():
    r = jnp.array([[[0.1, -0.2], [-0.3, 0.0]]])  # (M=1, T=2, 2)
    values, mask = jit(losses.anisotropic_residual)(r)
    np.testing.assert_allclose(values, [[0.1 + 10 * 0.2, 0.3]], rtol=1e-6)
    assert mask.shape == (1, 2) and bool(mask.all())
    values, _ = jit(lambda r: losses.anisotropic_residual(r, longitudinal_weight=2.0, lateral_weight=1.0))(r)
    np.testing.assert_allclose(values, [[0.2 + 0.2, 0.6]], rtol=1e-6)


def test_control_smoothness_hand_value():
    controls = jnp.array([[[1.0, 0.0], [3.0, 0.1], [2.0, 0.1]]])  # (M=1, T=3, (a, delta))
    values, mask = jit(lambda c: losses.control_smoothness(c, acceleration_weight=1.0, steering_weight=10.0))(controls)
    # da = (2, -1), ddelta = (0.1, 0): 4 + 10 * 0.01, 1 + 0.
    np.testing.assert_allclose(values, [[4.1, 1.0]], rtol=1e-5)
    assert mask.shape == (1, 2)


def test_action_classification_masked_where_decision_invalid():
    logits = jnp.zeros((3, vocab.NUM_ACTIONS)).at[1, 4].set(jnp.log(2.0))
    action = jnp.array([0, 4, 7])
    valid = jnp.array([True, True, False])
    values, mask = jit(losses.action_classification)(logits, action, valid)
    n = vocab.NUM_ACTIONS
    np.testing.assert_allclose(values, [np.log(n), -np.log(2.0 / (n + 1)), 0.0], rtol=1e-5)
    np.testing.assert_array_equal(mask, valid)


def test_masked_mean_and_its_gradient_when_nothing_is_valid():
    mm = jit(losses.masked_mean)
    assert float(mm(jnp.array([1.0, 2.0, 3.0]), jnp.array([True, False, True]))) == 2.0
    assert float(mm(jnp.array([1.0, jnp.nan]), jnp.array([True, False]))) == 1.0  # masked NaN ignored
    g = jax.grad(lambda v: losses.masked_mean(v, jnp.zeros(2, bool)))(jnp.array([1.0, 2.0]))
    np.testing.assert_array_equal(g, [0.0, 0.0])


def hand_plan_sample_decision():
    """A batch of one: the hand modes under command right, with controls, residual and logits."""
    modes, target = hand_modes()
    controls = jnp.zeros((M, T, 2)).at[:, 1, 0].set(1.0)  # da = 1 on every mode: smoothness 1
    residual = jnp.zeros((M, T, 2)).at[0, 0].set(jnp.array([0.6, -0.2]))  # mean over M*T: (0.6 + 10 * 0.2) / 12
    logits = jnp.zeros(M).at[3].set(jnp.log(3.0))
    plan = types.Plan(
        modes=modes[None],
        mode_logits=logits[None],
        controls=types.Controls.from_array(controls[None]),
        baseline=(modes - residual)[None],
        residual=residual[None],
        chosen=modes[3][None],
        chosen_mode=jnp.array([3]),
        action_logits=jnp.zeros((1, vocab.NUM_ACTIONS)),
        initial_speed=jnp.array([2.0]),
        velocity_bias=jnp.array([0.0]),
    )
    future = types.Trajectory(
        xy=target[None], yaw=jnp.zeros((1, T)), valid=jnp.ones((1, T), bool), time=0.5 * jnp.arange(1, T + 1)[None]
    )
    sample = types.Sample(
        index=jnp.zeros(1, jnp.int32),
        scene_index=jnp.zeros(1, jnp.int32),
        frame_index=jnp.zeros(1, jnp.int32),
        timestamp=jnp.zeros(1),
        ego_pose=jnp.zeros((1, 3)),
        ego_history=future,
        ego_state=types.EgoState(*(jnp.zeros(1),) * 3, valid=jnp.zeros(1, bool)),
        future=future,
        command=jnp.array([RIGHT]),
        agents=None,
        future_boxes=None,
        map=None,
    )
    decision = types.Decision(action=jnp.array([2]), speed=jnp.array([0]), tier=jnp.array([0]), valid=jnp.array([True]))
    return plan, sample, decision


def test_total_loss_is_the_weighted_sum_of_hand_values():
    plan, sample, decision = hand_plan_sample_decision()
    config = losses.get_section()
    config.smoothness_steering_weight = 1.0
    total, metrics = jit(lambda p, s, d: losses.total_loss(p, s, d, config))(plan, sample, decision)
    expect = {
        "trajectory": 0.25,  # mean of (0, 0.5)
        "mode_cls": -(0.25**2) * np.log(0.75),
        "residual": 2.6 / 12,
        "smoothness": 1.0,
        "action_cls": np.log(vocab.NUM_ACTIONS),
    }
    for name, value in expect.items():
        np.testing.assert_allclose(metrics[name], value, rtol=1e-5, err_msg=name)
    w = config.weights
    np.testing.assert_allclose(total, sum(w[n] * v for n, v in expect.items()), rtol=1e-5)
    np.testing.assert_allclose(metrics["total"], total)


def test_combinator_skips_zero_weights_and_rejects_unknown_names():
    plan, sample, decision = hand_plan_sample_decision()
    config = losses.get_section()
    config.weights = {"trajectory": 2.0, "action_cls": 0.0}
    total, metrics = jit(losses.combine(config))(plan, sample, None)  # action_cls off: no decision needed
    assert set(metrics) == {"trajectory", "total"}
    np.testing.assert_allclose(total, 0.5, rtol=1e-6)
    config.weights = {"trajectory": 1.0, "trajectroy": 1.0}
    with pytest.raises(losses.UnknownLossTermError, match="trajectroy"):
        losses.total_loss(plan, sample, decision, config)
    config.weights = {"action_cls": 1.0}
    with pytest.raises(ValueError, match="needs a Decision"):
        losses.total_loss(plan, sample, None, config)
    config.weights = {"trajectory": -1.0}
    with pytest.raises(ValueError, match=">= 0"):
        losses.total_loss(plan, sample, decision, config)
    with pytest.raises(ValueError, match="already registered"):
        losses.register("trajectory", losses.TERMS["trajectory"])


def test_total_loss_gradient_reaches_modes_logits_and_residual():
    plan, sample, decision = hand_plan_sample_decision()
    config = losses.get_section()

    def f(modes, logits, residual):
        p = plan.replace(modes=modes, mode_logits=logits, residual=residual)
        return losses.total_loss(p, sample, decision, config)[0]

    g_modes, g_logits, g_res = jit(jax.grad(f, argnums=(0, 1, 2)))(plan.modes, plan.mode_logits, plan.residual)
    # WTA: only the winner (mode 3) is pulled; its 0.5 m lateral error at step 1 by weight / 2 steps.
    g = np.asarray(g_modes)
    assert np.all(np.delete(g[0], 3, axis=0) == 0.0)
    np.testing.assert_allclose(g[0, 3, 1, 1], config.weights.trajectory / T, rtol=1e-6)
    # Focal: only the command's two logits move, the winner's up.
    assert float(g_logits[0, 3]) < 0 < float(g_logits[0, 2]) and np.all(np.asarray(g_logits[0, [0, 1, 4, 5]]) == 0)
    w = config.weights.residual / (M * T)
    np.testing.assert_allclose(g_res[0, 0, 0], [w, -10.0 * w], rtol=1e-5)
