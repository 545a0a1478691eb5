"""`nsjax data compare`: per-frame statistics by hand, the 1-D Wasserstein distance, and the command end to end."""

import json

import numpy as np
import pytest
import scipy.stats

from nsjax import cli, vocab
from nsjax.data import compare, convert, synthetic_sim
from nsjax.data import config as data_config

VEH, PED = vocab.code("category", "vehicle"), vocab.code("category", "pedestrian")


def _arrays():
    """Two frames at 2 Hz: one standing still, one at 4 m/s speeding up by 1 m/s^2 and drifting 3 m left."""
    t = 0.5 * np.arange(1, 7)
    hist_t = np.array([-2.0, -1.5, -1.0, -0.5])
    fut = np.zeros((2, 6, 2))
    # frame 1: x(t) = 4 t + t^2 / 2 (a = 1 m/s^2), y = 0.5 t (3 m at 3 s)
    fut[1, :, 0] = 4 * t + 0.5 * t**2
    fut[1, :, 1] = 0.5 * t
    hist = np.zeros((2, 4, 2))
    hist[1, :, 0] = 4 * hist_t + 0.5 * hist_t**2
    yaw = np.zeros((2, 6))
    yaw[1, 5] = 0.3
    valid = np.zeros((2, 5), bool)
    valid[0, :3] = True
    valid[1, :1] = True
    cat = np.zeros((2, 5), np.int32)
    cat[0, :3] = (VEH, VEH, PED)
    cat[1, 0] = PED
    return {"ego_history.xy": hist, "ego_history.time": np.tile(hist_t, (2, 1)), "ego_history.valid": np.ones((2, 4), bool),
            "future.xy": fut, "future.yaw": yaw, "future.time": np.tile(t, (2, 1)), "future.valid": np.ones((2, 6), bool),
            "agents.valid": valid, "agents.category": cat}  # fmt: skip


def test_frame_statistics_by_hand():
    s = compare.frame_statistics(_arrays())
    # Speed over the last history step [-0.5, 0]: (x(0) - x(-0.5)) / 0.5 = (2 - 0.125) / 0.5.
    np.testing.assert_allclose(s["speed"], [0.0, (2.0 - 0.125) / 0.5])
    np.testing.assert_allclose(s["standing"], [1.0, 0.0])
    # Step speeds are mean speeds over each 0.5 s step: x-speed 4 + (t0 + t1) / 2, y-speed 0.5; first step
    # [0, 0.5], last [2.5, 3]; their midpoints are 2.5 s apart.
    np.testing.assert_allclose(s["accel"], [0.0, (np.hypot(6.75, 0.5) - np.hypot(4.25, 0.5)) / 2.5])
    np.testing.assert_allclose(s["lateral"], [0.0, 1.5])
    np.testing.assert_allclose(s["turning"], [0.0, 0.0])  # 1.5 m is under the 2 m threshold
    np.testing.assert_allclose(s["yaw_rate"], [0.0, 0.1])
    np.testing.assert_allclose(s["agents_vehicle"], [2, 0])
    np.testing.assert_allclose(s["agents_pedestrian"], [1, 1])


def test_incomplete_frames_are_dropped_and_short_futures_refused():
    a = _arrays()
    a["future.valid"][0, 5] = False
    assert len(compare.frame_statistics(a)["speed"]) == 1
    short = {k: (v[:, :3] if k.startswith("future.") else v) for k, v in _arrays().items()}
    with pytest.raises(compare.DataError, match="pose at 3 s"):
        compare.frame_statistics(short)


def test_wasserstein_by_hand_and_against_scipy():
    assert compare.wasserstein_1d([0.0, 1.0], [1.0, 2.0]) == pytest.approx(1.0)  # a shift by 1
    assert compare.wasserstein_1d([0.0], [0.0, 2.0]) == pytest.approx(1.0)  # |F_a - F_b| = 1/2 on [0, 2)
    assert compare.wasserstein_1d([3.0, 1.0], [1.0, 3.0]) == 0.0
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=300), rng.gamma(2.0, size=170)
    assert compare.wasserstein_1d(a, b) == pytest.approx(scipy.stats.wasserstein_distance(a, b), rel=1e-9)
    with pytest.raises(ValueError):
        compare.wasserstein_1d([], [1.0])


def test_compare_command_on_two_synthetic_stores(tmp_path, capsys):
    cfg = data_config.get_section()
    a = convert.synthetic_store(tmp_path / "a", num_scenes=2, seed=0, seconds=8.0, config=cfg, progress=False)
    b = convert.synthetic_store(tmp_path / "b", num_scenes=2, seed=5, seconds=8.0, config=cfg, progress=False)
    out = tmp_path / "cmp"
    assert cli.main(["data", "compare", "--store", str(a), "--store", str(b), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out / 'compare.md'}" in printed and "| frames standing still" in printed
    result = json.loads((out / "compare.json").read_text())
    sa, sb = compare.store_statistics(a), compare.store_statistics(b)
    assert result["wasserstein_to_reference"]["b"]["speed"] == pytest.approx(
        compare.wasserstein_1d(sa.values["speed"], sb.values["speed"])
    )
    assert result["stores"]["a"]["statistics"]["speed"]["q50"] == pytest.approx(float(np.median(sa.values["speed"])))
    assert (out / "histograms.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli.main(["data", "compare", "--store", str(a)]) == 2  # one store: a one-line error, exit 2
    assert "at least two --store" in capsys.readouterr().err


def test_signal_stop_and_departure():
    """A queued start at a red light: the ego stands until the light turns green, then drives off gently."""
    for j in range(40):
        sim = synthetic_sim.Scene("cruise", np.random.default_rng([3, j]), 12.0)
        if sim.queued:
            break
    else:
        pytest.fail("no queued start in 40 draws")
    sim.run()
    v = np.array([h[3] for h in sim.ego.history])
    t = synthetic_sim.SIM_DT * np.arange(len(v))
    assert (v[t < sim.red_until] < 0.5).all()  # waits on red (it may creep up to the line: under 0.5 m/s)
    assert v[-1] > 2.0  # departs after green
    assert np.diff(v).max() / synthetic_sim.SIM_DT <= synthetic_sim.DRIVER_ACCEL + 1e-6


@pytest.mark.parametrize("family", ["turn_right", "stopped_nudge"])
def test_drivers_may_skip_the_clutter(family):
    """Skipping the kerb / sidewalk clutter in the drivers' checks changes nothing: the same histories as checking it."""
    fast = synthetic_sim.Scene(family, np.random.default_rng([1, 2]), 10.0)
    full = synthetic_sim.Scene(family, np.random.default_rng([1, 2]), 10.0)
    assert sum(a.clutter for a in full.actors) > 10
    for a in full.actors:
        a.clutter = False
    fast.run()
    full.run()
    assert [a.history for a in fast.actors] == [a.history for a in full.actors]


def test_kerb_clutter_stays_on_its_kerb_segment():
    """Barrier rows and cone groups end with their kerb segment: none reaches into the intersection box or its
    crosswalks (|x| and |y| both under BOX + 8), nor onto either road's carriageway (|x| or |y| under ROAD_HALF).

    Held-out synthetic scene 12 of data seed 7 drew a 20-barrier row (47.5 m) 4 m before the box, which ran on
    across the cross road and touched the ego at its start."""
    free = synthetic_sim.BOX + 8.0
    seen = 0
    for seed, j, family in [
        (7, 12, "cruise"),
        *((0, j, "turn_right") for j in range(6)),
        *((1, j, "turn_left") for j in range(6)),
    ]:
        sim = synthetic_sim.Scene(family, np.random.default_rng([seed, j]), 20.0)
        for a in sim.actors:
            if a.category in ("movable_object.barrier", "movable_object.trafficcone"):
                x, y = np.abs(a.xy)
                seen += 1
                assert max(x, y) >= free - 1e-9, (seed, j, a.category, a.xy)
                assert min(x, y) > synthetic_sim.ROAD_HALF, (seed, j, a.category, a.xy)
    assert seen > 50  # the draws do place rows near the box


def test_a_row_is_cut_at_its_segment_end():
    """By hand: 20 barriers 2.5 m apart from x0 = -24 fit 2 centres up to hi = -20 (-24, -21.5); a row far from
    the end keeps all of its objects; a row that starts at the end keeps its first."""
    assert synthetic_sim._within(20, -24.0, -20.0, 2.5) == 2
    assert synthetic_sim._within(8, -100.0, -20.0, 2.5) == 8
    assert synthetic_sim._within(8, -20.0, -20.0, 2.5) == 1
