"""experiments/ego_references.py: its CTRA rollout, ridge fit and L2 table against hand-derived values."""

from __future__ import annotations

import importlib.util
import pathlib

import numpy as np

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "ego_references.py"
spec = importlib.util.spec_from_file_location("ego_references", SCRIPT)
refs = importlib.util.module_from_spec(spec)
spec.loader.exec_module(refs)


def test_ctra_rollout_matches_the_closed_form_and_stops_at_zero():
    v0, a, w = np.array([8.0, 5.0]), np.array([0.8, -0.5]), np.array([0.15, -0.2])
    t = 0.5 * np.arange(1, 7)
    got = refs.rollout_ctra(v0, a, w)
    for i in range(2):  # x = v sin(wt)/w + a (cos(wt) - 1)/w^2, y = (v0 - v cos(wt))/w + a sin(wt)/w^2, v = v0 + a t
        v = v0[i] + a[i] * t
        x = v * np.sin(w[i] * t) / w[i] + a[i] * (np.cos(w[i] * t) - 1) / w[i] ** 2
        y = (v0[i] - v * np.cos(w[i] * t)) / w[i] + a[i] * np.sin(w[i] * t) / w[i] ** 2
        np.testing.assert_allclose(got[i], np.stack([x, y], -1), atol=1e-4)
    # 2 m/s braking at 2 m/s^2, straight: stops after 1 s at 1 m and stays there.
    stop = refs.rollout_ctra(np.array([2.0]), np.array([-2.0]), np.array([0.0]))
    np.testing.assert_allclose(stop[0, :, 0], [0.75, 1.0, 1.0, 1.0, 1.0, 1.0], atol=1e-6)


def test_ridge_recovers_a_linear_map_and_shrinks_with_lambda():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 3)) * [1.0, 5.0, 0.1] + [2.0, -1.0, 0.0]
    w = np.array([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]])
    y = x @ w + [0.3, -0.7]
    model = refs.fit_ridge(x, y, lam=1e-9)
    np.testing.assert_allclose(refs.predict_ridge(model, x), y, atol=1e-6)
    shrunk = refs.fit_ridge(x, y, lam=1e6)  # huge lambda: only the (unshrunk) intercept is left, the mean of y
    np.testing.assert_allclose(refs.predict_ridge(shrunk, x), np.broadcast_to(y.mean(0), y.shape), atol=0.05)


def test_l2_table_by_hand():
    future = np.zeros((3, 6, 2))
    pred = np.zeros((3, 6, 2))
    pred[0, :, 0] = np.arange(1, 7)  # errors 1..6 m on frame 0
    d = {"future": future, "full": np.array([True, True, False])}
    t = refs.l2_table(pred, d)
    # @1s: mean over 2 frames x 2 steps of (1, 2, 0, 0) = 0.75; @2s (1+2+3+4)/8; @3s 21/12.
    assert (t["l2_1s"], t["l2_2s"], t["l2_3s"], t["frames"]) == (0.75, 1.25, 1.75, 2)
    assert t["l2_avg"] == 1.25
    assert refs.l2_table(pred, d, np.array([False, True, True]))["l2_avg"] == 0.0
