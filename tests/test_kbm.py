"""nsjax.kbm against closed-form motion, convergence order, batching, jit and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from nsjax import kbm

L = 2.9


def circle_positions(v, delta, times, wheelbase=L):
    """Closed form for constant speed and steering from the origin heading +x:
    a circle of radius R = L / tan(delta) about (0, R)."""
    radius = wheelbase / np.tan(delta)
    omega = v / radius
    return np.stack([radius * np.sin(omega * times), radius * (1 - np.cos(omega * times))], axis=-1)


def test_straight_line_constant_acceleration_is_exact():
    v0, a, dt, T = 3.0, 1.5, 0.5, 12
    yaw = 0.3
    state0 = jnp.array([1.0, -2.0, v0, yaw])
    controls = jnp.tile(jnp.array([a, 0.0]), (T, 1))
    states = jax.jit(lambda s, c: kbm.rollout(s, c, dt=dt))(state0, controls)
    t = dt * np.arange(1, T + 1)
    s = v0 * t + 0.5 * a * t**2  # arc length, closed form
    np.testing.assert_allclose(states[:, 0], 1.0 + s * np.cos(yaw), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(states[:, 1], -2.0 + s * np.sin(yaw), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(states[:, 2], v0 + a * t, rtol=1e-6)
    np.testing.assert_allclose(states[:, 3], yaw, atol=1e-7)


def test_circle_matches_closed_form_and_converges_at_second_order():
    v, delta, T_total = 8.0, 0.2, 6.0

    def final_error(substeps):
        state0 = jnp.array([0.0, 0.0, v, 0.0], dtype=jnp.float64)
        dt = 0.5
        T = int(T_total / dt)
        controls = jnp.tile(jnp.array([0.0, delta], dtype=jnp.float64), (T, 1))
        states = jax.jit(lambda s, c: kbm.rollout(s, c, dt=dt, wheelbase=L, substeps=substeps))(state0, controls)
        exact = circle_positions(v, delta, dt * np.arange(1, T + 1))
        # The yaw integrates exactly (constant rate); position error is the RK2 error.
        np.testing.assert_allclose(states[:, 3], v * np.tan(delta) / L * dt * np.arange(1, T + 1), rtol=1e-10)
        return np.max(np.linalg.norm(np.asarray(states[:, :2]) - exact, axis=-1))

    with jax.enable_x64(True):
        errors = [final_error(n) for n in (1, 2, 4, 8)]
    assert errors[0] < 0.1, errors  # under 10 cm after 48 m of arc at dt = 0.5 s
    ratios = [errors[i] / errors[i + 1] for i in range(3)]
    for r in ratios:
        assert 3.8 < r < 4.2, ratios  # halving the step divides the error by 4


@pytest.mark.parametrize("batch", [(), (2, 1)])
def test_batch_dims_match_unbatched(batch):
    key = jax.random.PRNGKey(0)
    k1, k2 = jax.random.split(key)
    T = 6
    state0 = jnp.concatenate(
        [jax.random.normal(k1, batch + (2,)), 5 + jnp.zeros(batch + (1,)), jnp.zeros(batch + (1,))], -1
    )
    controls = kbm.bound_controls(jax.random.normal(k2, batch + (T, 2)))
    out = jax.jit(kbm.rollout)(state0, controls)
    assert out.shape == batch + (T, 4)
    flat_s, flat_c = state0.reshape(-1, 4), controls.reshape(-1, T, 2)
    for i in range(flat_s.shape[0]):
        np.testing.assert_allclose(out.reshape(-1, T, 4)[i], kbm.rollout(flat_s[i], flat_c[i]), rtol=1e-6, atol=1e-6)


def test_rollout_gradients_are_correct():
    def f(s, r):
        return kbm.rollout(s, kbm.bound_controls(r), dt=0.5, substeps=2)

    with jax.enable_x64(True):
        state0 = jnp.array([0.0, 0.0, 6.0, 0.1], dtype=jnp.float64)
        raw = jnp.array([[0.3, -0.2], [0.1, 0.4], [-0.5, 0.1], [0.2, 0.0]], dtype=jnp.float64)
        check_grads(f, (state0, raw), order=1, modes=["fwd", "rev"], atol=1e-5, rtol=1e-5)
        check_grads(jax.jit(f), (state0, raw), order=1, modes=["rev"], atol=1e-5, rtol=1e-5)


def test_bound_controls_limits_and_inverse():
    raw = jnp.array([[-100.0, 100.0], [0.0, 0.0], [0.5493061, -0.5493061]])  # atanh(0.5)
    bounded = jax.jit(lambda r: kbm.bound_controls(r, a_max=4.0, delta_max=0.5))(raw)
    np.testing.assert_allclose(bounded, [[-4.0, 0.5], [0.0, 0.0], [2.0, -0.25]], atol=1e-6)
    np.testing.assert_allclose(kbm.unbound_controls(bounded[2:], a_max=4.0, delta_max=0.5), raw[2:], atol=1e-5)


@pytest.mark.parametrize("batch", [(), (2, 1)])
def test_forward_of_inverse_reproduces_trajectory(batch):
    key = jax.random.PRNGKey(3)
    k1, k2 = jax.random.split(key)
    T = 8
    state0 = jnp.concatenate(
        [
            jnp.zeros(batch + (2,)),
            4 + 4 * jax.random.uniform(k1, batch + (1,)),
            0.2 * jax.random.normal(k1, batch + (1,)),
        ],
        -1,
    )
    controls = kbm.bound_controls(jax.random.normal(k2, batch + (T, 2)), a_max=2.0, delta_max=0.3)
    states = kbm.rollout(state0, controls)
    recovered, replayed = jax.jit(kbm.controls_from_trajectory)(state0, states[..., :2])
    np.testing.assert_allclose(recovered, controls, atol=2e-3)
    np.testing.assert_allclose(kbm.rollout(state0, recovered)[..., :2], states[..., :2], atol=1e-3)
    np.testing.assert_allclose(replayed, states, atol=1e-3)


def test_inverse_at_standstill_has_zero_steering_and_finite_gradient():
    state0 = jnp.zeros(4)
    positions = jnp.zeros((4, 2))
    controls, _ = kbm.controls_from_trajectory(state0, positions)
    np.testing.assert_allclose(controls, 0.0, atol=1e-5)
    grad = jax.grad(lambda p: kbm.controls_from_trajectory(state0, p)[0].sum())(positions + 1e-3)
    assert np.all(np.isfinite(grad))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="state0"):
        kbm.rollout(jnp.zeros(3), jnp.zeros((6, 2)))
    with pytest.raises(ValueError, match="controls"):
        kbm.rollout(jnp.zeros(4), jnp.zeros((6, 3)))
    with pytest.raises(ValueError, match="batch dims"):
        kbm.rollout(jnp.zeros((2, 4)), jnp.zeros((3, 6, 2)))
