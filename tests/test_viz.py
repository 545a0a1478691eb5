"""nsjax.viz: BEV geometry and drawing convention, profile numbers, figures written atomically, ablation tables."""

from __future__ import annotations

import math

import jax
import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure

from nsjax import viz
from nsjax.viz import _bev
from test_viz_frames import (
    ACCEL,
    ARC_RADIUS,
    ARC_STEP,
    B_V,
    CHOSEN,
    DT,
    STEER,
    T,
    V0,
    WHEELBASE,
    make_plan,
    make_sample,
)


def _png_checks(path, size):
    img = mpimg.imread(path)
    assert img.shape[1] == size[0] and img.shape[0] == size[1], img.shape
    rgb = img[..., :3]
    nonwhite = (rgb < 0.95).any(axis=-1).mean()
    assert nonwhite > 0.03, f"figure is nearly blank: {nonwhite:.3%} non-white pixels"
    return rgb


def _has_color(rgb, color, tol=0.03) -> bool:
    return bool((np.abs(rgb - np.asarray(to_rgb(color))).max(axis=-1) < tol).any())


def test_box_corners_hand_values():
    # centre (1, 2), 4 m long, 2 m wide, facing +y: front-left corner = centre + R(90 deg)(2, 1) = (0, 4).
    c = viz.box_corners([1.0, 2.0], [4.0, 2.0], math.pi / 2)
    np.testing.assert_allclose(c, [[0.0, 4.0], [2.0, 4.0], [2.0, 0.0], [0.0, 0.0]], atol=1e-12)
    # Batched: (2, 4, 2).
    cb = viz.box_corners(np.zeros((2, 2)), np.array([[2.0, 1.0], [2.0, 1.0]]), np.array([0.0, math.pi]))
    np.testing.assert_allclose(cb[0], [[1, 0.5], [1, -0.5], [-1, -0.5], [-1, 0.5]], atol=1e-12)
    np.testing.assert_allclose(cb[1], -cb[0], atol=1e-12)


def test_bev_draws_forward_up_and_left_left():
    s, p = make_sample(), make_plan()
    fig = Figure(figsize=(6, 6), dpi=60)
    ax = fig.add_subplot()
    viz.plot_bev(ax, s, p, future_box_step=-1)
    lo, hi = ax.get_xlim()
    assert lo > hi, "the horizontal axis must be inverted so that +y (left) is on the left"
    assert "left" in ax.get_xlabel() and "forward" in ax.get_ylabel()
    to_disp = ax.transData.transform
    # The car at ego (x 20, y +3.5) is above and left of the pedestrian at (9, 0.2) on the page.
    car, ped = to_disp(viz.to_page([20.0, 3.5])), to_disp(viz.to_page([9.0, 0.2]))
    assert car[1] > ped[1] and car[0] < ped[0]
    # The GT future turns left: its last point is drawn left of the start.
    gt = next(l for l in ax.lines if l.get_label() == "GT future")
    page_y, page_x = np.asarray(gt.get_xdata()), np.asarray(gt.get_ydata())
    assert page_y[0] == 0.0 and page_x[0] == 0.0  # starts at the ego origin
    assert to_disp([page_y[5], page_x[5]])[0] < to_disp([0.0, 0.0])[0]
    assert np.isnan(page_y[-1])  # the invalid last GT step is not drawn
    plan_line = next(l for l in ax.lines if l.get_label() == f"plan (mode {CHOSEN})")
    np.testing.assert_allclose(plan_line.get_ydata()[1:], p.chosen[:, 0])
    np.testing.assert_allclose(plan_line.get_xdata()[1:], p.chosen[:, 1])
    labels = set(ax.get_legend_handles_labels()[1])
    assert {
        "pedestrian",
        "vehicle",
        "traffic_cone",
        "ego",
        "GT future",
        "other modes",
        "lane_centerline",
        "lane_divider",
        "road_boundary",
        f"GT boxes at t={T * DT:g} s",
    } <= labels
    assert "other" not in labels  # the invalid agent is not drawn
    # Agents (3 valid) + GT boxes at one step (3) + the ego: two patches each (fill, edge).
    assert len(ax.patches) == 2 * (3 + 3 + 1)
    # Without a plan: the scene and the GT only.
    ax2 = fig.add_subplot(2, 2, 4)
    viz.plot_bev(ax2, s, None, legend=False)
    assert not any(l.get_label().startswith(("plan", "other modes")) for l in ax2.lines)
    assert len(ax2.patches) == 2 * (3 + 1)


def test_bev_rejects_batches_and_bad_step():
    s, p = make_sample(), make_plan()
    batch = jax.tree.map(lambda x: np.asarray(x)[None], s)
    ax = Figure().add_subplot()
    with pytest.raises(viz.VizInputError, match="sample.command has shape"):
        viz.plot_bev(ax, batch, p)
    with pytest.raises(viz.VizInputError, match="future_box_step=6"):
        viz.plot_bev(ax, s, p, future_box_step=6)


def test_profiles_hand_values():
    s, p = make_sample(), make_plan()
    prof = viz.profiles(p, s, dt=DT, wheelbase=WHEELBASE)
    v0p = V0 + B_V
    # KBM speed: v0' + cumulative a dt, a = 1, 1, 0, 0, -1, -1 m/s^2.
    np.testing.assert_allclose(prof["kbm_speed"], v0p + np.array([0, 0.5, 1.0, 1.0, 1.0, 0.5, 0.0]))
    np.testing.assert_allclose(prof["acceleration"], ACCEL)
    np.testing.assert_allclose(prof["steering"], STEER)
    np.testing.assert_allclose(prof["t_mid"], DT * (np.arange(T) + 0.5))
    # Chosen = (4 (k+1), 0.1 (k+1)): every step moves sqrt(16 + 0.01) m in 0.5 s; no acceleration.
    np.testing.assert_allclose(prof["plan_speed"], np.full(T, math.hypot(4.0, 0.1) / DT))
    np.testing.assert_allclose(prof["plan_acceleration"], np.zeros(T - 1), atol=1e-9)
    np.testing.assert_allclose(prof["baseline_speed"], np.full(T, 8.0))
    # GT on a circle: chord 2 R sin(dtheta / 2) per step; implied steering atan(L dtheta / chord).
    dtheta = ARC_STEP / ARC_RADIUS
    chord = 2 * ARC_RADIUS * math.sin(dtheta / 2)
    np.testing.assert_allclose(prof["gt_speed"][:5], chord / DT)
    np.testing.assert_allclose(prof["gt_steering"][:5], math.atan(WHEELBASE * dtheta / chord))
    assert np.isnan(prof["gt_speed"][5]) and np.isnan(prof["gt_steering"][5])  # last GT step invalid
    assert prof["has_kbm"] and prof["mode"] == CHOSEN
    # Without the KBM (zero controls and residual) the profiles say so.
    no_kbm = p.replace(controls=jax.tree.map(np.zeros_like, p.controls), residual=np.zeros_like(p.residual))
    assert not viz.profiles(no_kbm, None, dt=DT)["has_kbm"]


def test_implied_steering_standstill_is_nan():
    xy = np.zeros((3, 2))
    out = viz.implied_steering(xy, np.zeros(3), np.ones(3, bool), dt=DT)
    assert np.isnan(out).all()


def test_explanation_figure_png(tmp_path):
    from nsjax.evaluate import explain
    from nsjax.reasoning import Reasoner, scene_from_sample

    s, p = make_sample(), make_plan()
    trace = Reasoner().decide(scene_from_sample(s)).trace
    ex = explain.build_explanation(s, trace, p, token="tok-7", extras={"dt": DT, "use_asp": True})
    cfg = viz.get_section()
    cfg.dpi = 50  # small and fast; the layout is the default one
    fig = viz.explanation_figure(ex, s, p, chain=explain.describe(ex), config=cfg)
    path = viz.save_figure(fig, tmp_path / "sub" / "explain.png")
    want = (int(cfg.explanation_size[0] * 50), int(cfg.explanation_size[1] * 50))
    assert viz.figure_pixels(fig) == want
    rgb = _png_checks(path, want)
    # The bold plan, and the vehicle's fill: alpha 0.35 of its category colour over white.
    car_fill = 1.0 - 0.35 * (1.0 - np.asarray(to_rgb(_bev.CATEGORY_COLORS["vehicle"])))
    assert _has_color(rgb, _bev.PLAN_COLOR) and _has_color(rgb, car_fill, tol=0.02)
    assert not list(path.parent.glob(".*tmp*"))
    text = viz.chain_text(explain.describe(ex))
    assert "FIRED AXIOMS" in text and "WINNER" in text and f"b_v = {B_V:+.2f} m/s" in text
    assert max(len(line) for line in text.splitlines()) <= 78


def test_save_figure_is_atomic(tmp_path, capsys):
    fig = Figure(figsize=(2, 1), dpi=40)
    fig.add_subplot().plot([0, 1], [1, 0])
    path = tmp_path / "f.png"
    viz.save_figure(fig, path)
    assert f"wrote {path} (80 x 40 px" in capsys.readouterr().out
    before = path.read_bytes()
    bad = tmp_path / "f.notaformat"
    bad.write_bytes(b"keep me")
    with pytest.raises(ValueError):
        viz.save_figure(fig, bad)
    assert bad.read_bytes() == b"keep me"  # a failed save leaves the old file untouched
    assert sorted(x.name for x in tmp_path.iterdir()) == ["f.notaformat", "f.png"]  # no temporary left
    assert path.read_bytes() == before
    with pytest.raises(ValueError, match="no suffix"):
        viz.save_figure(fig, tmp_path / "nosuffix")


def _metrics(l2, col, tpc):
    out = {}
    for name, base in (("l2", l2), ("col", col), ("tpc", tpc)):
        vals = [base, 2 * base, 3 * base]
        out.update({f"{name}_{h}s": v for h, v in zip((1, 2, 3), vals)})
        out[f"{name}_avg"] = float(np.mean(vals))
    return out


def test_metrics_summary_and_table():
    results = {"baseline": [_metrics(0.3, 0.1, 0.2), _metrics(0.5, 0.3, 0.4)], "kbm+asp": _metrics(0.2, 0.0, 0.1)}
    summary = viz.summarize_seeds(results)
    e = summary["baseline"]["l2_2s"]
    assert e["n"] == 2 and e["mean"] == pytest.approx(0.8) and e["std"] == pytest.approx(math.sqrt(0.08))
    assert summary["kbm+asp"]["tpc_avg"] == {"mean": pytest.approx(0.2), "std": 0.0, "n": 1}
    header, rows = viz.metrics_table_rows(results)
    assert header[:2] == ["variant", "L2 (m) 1s"] and header[-1] == "TPC (m) Avg." and len(header) == 13
    assert rows[0][0] == "baseline (n=2)" and rows[0][1] == "0.40\u00b10.14"
    assert rows[1][1] == "0.20"  # one seed: no spread shown
    text = viz.format_metrics_table(results)
    assert text.splitlines()[0].startswith("variant") and "0.40\u00b10.14" in text
    with pytest.raises(viz.MetricsTableError, match=r"variant 'bad', seed 0: metrics lack key 'l2_1s'"):
        viz.summarize_seeds({"bad": [{"l2_2s": 1.0}]})


def test_metric_bars_and_figure(tmp_path):
    results = {"baseline": [_metrics(0.3, 0.1, 0.2), _metrics(0.5, 0.3, 0.4)], "kbm": [_metrics(0.2, 0.0, 0.1)] * 2}
    fig = Figure(figsize=(9, 3), dpi=40)
    axes = [fig.add_subplot(1, 3, i + 1) for i in range(3)]
    drawn = viz.plot_metric_bars(axes, results)
    heights = [b.get_height() for b in drawn["col"][0]]
    np.testing.assert_allclose(heights, [0.2, 0.4, 0.6, 0.4])
    path = viz.save_figure(viz.metrics_figure(results, dpi=40), tmp_path / "ablation.png", quiet=True)
    _png_checks(path, (int(14 * 40), int(7.5 * 40)))


def test_plot_rule_report():
    report = {
        "frames": 4,
        "axioms": {
            "default": {"fired": 4, "suggested": 4, "won": 1, "overridden": 3},
            "emergency_brake": {"fired": 1, "suggested": 1, "won": 1, "overridden": 0},
        },
    }
    ax = Figure().add_subplot()
    drawn = viz.plot_rule_report(ax, report)
    assert [b.get_width() for b in drawn["fired"]] == [100.0, 25.0]
    assert [b.get_width() for b in drawn["overridden"]] == [75.0, 0.0]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["default", "emergency_brake"]
    with pytest.raises(viz.MetricsTableError, match="lacks field 'axioms'"):
        viz.plot_rule_report(ax, {"frames": 1})
