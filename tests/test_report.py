"""The report pages (nsjax.report) as a reader sees them: rendered by headless Chromium from the file system.

Each page is built by the real command (`nsjax sim`, `nsjax eval`) on small inputs: two real mini scenes
for the closed loop, the tiny trained run of tests/test_eval.py for the evaluation, and a hand-built scene
whose ego drives into a parked car for an animated GIF and a marked contact. In the browser: every image
and animation loaded (naturalWidth > 0), one table row per scene / frame, no console error.
"""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from nsjax import cli
from nsjax.data import convert
from nsjax.report import html as H
from nsjax.report import eval as report_eval
from nsjax.report import sim as report_sim
from nsjax.sim import animate, loop, metrics, policies, results
from tests import browser


@pytest.fixture(scope="module")
def driver():
    try:
        browser.executables()
    except browser.BrowserMissing as e:
        pytest.fail(str(e))  # a machine that runs the tests can run the browser: never a skip
    with browser.chromium() as d:
        yield d


@pytest.fixture(scope="module")
def mini_store(shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "store"
    convert.convert_source("scenarionet", out, input_path=shared_data / "nuscenes-mini-scenarionet", progress=False)
    return out


def run_cli(argv) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(argv)
    assert rc == 0, buf.getvalue()
    return buf.getvalue()


def assert_renders(state: dict, *, images: int) -> None:
    assert not browser.errors(state), browser.errors(state)
    assert len(state["images"]) == images, state["images"]
    broken = [i["src"] for i in state["images"] if not i["complete"] or i["width"] == 0]
    assert not broken, f"images that did not load: {broken}"


def test_sim_page_beside_a_reference_run(mini_store, tmp_path, driver):
    """stand-still beside log-replay on 2 real scenes: both in the mean table, stills per scene, EP flagged."""
    store = str(mini_store)
    run_cli(["sim", "--store", store, "--policy", "log-replay", "--scenes", "2", "--out", str(tmp_path / "log-replay")])
    out = run_cli(
        ["sim", "--store", store, "--policy", "stand-still", "--scenes", "2", "--out", str(tmp_path / "still")]
    )
    page = tmp_path / "still" / "index.html"
    assert f"wrote {page}" in out
    state = browser.load(driver, page)
    assert_renders(state, images=2)
    assert state["tables"]["scenes"] == 2 and state["tables"]["aggregate"] == 2
    text = page.read_text()
    assert "log-replay (log-replay/)" in text
    assert driver.find_element("css selector", "#aggregate tr.this").text.startswith("stand-still (this run)")
    m = json.loads((tmp_path / "still" / "metrics.json").read_text())
    headers = [th.text for th in driver.find_elements("css selector", "#scenes th")]
    flagged = []
    for row, entry in zip(driver.find_elements("css selector", "#scenes tbody tr"), m["per_scene"]):
        cells = row.find_elements("css selector", "td")
        fail = [headers[j] for j, c in enumerate(cells) if "fail" in (c.get_attribute("class") or "")]
        assert fail == [cells[-1].text] and entry["score"] < 1  # one highlighted sub-score, named in the last column
        exit_s = entry["first_drivable_area_exit_s"]
        assert cells[headers.index("first drivable-area exit")].text == ("-" if exit_s is None else f"{exit_s:.1f} s")
        flagged += fail
    assert "EP" in flagged  # standing still makes no progress


def test_sim_page_of_the_planner_has_its_decision_timeline(mini_store, tmp_path, tmp_path_factory, driver):
    """The planner's label of every replanning step is a timeline cell; sorting by score reorders the rows."""
    from tests.test_eval import tiny_args, trained_run

    workdir = trained_run(tmp_path_factory)
    argv = tiny_args(workdir)
    out = tmp_path / "planner"
    run_cli(
        [
            "sim",
            "--store",
            str(mini_store),
            "--policy",
            "planner",
            "--scenes",
            "1",
            *argv[:4],
            "--out",
            str(out),
            *argv[4:],
        ]
    )
    state = browser.load(driver, out / "index.html")
    assert_renders(state, images=1)
    m = json.loads((out / "metrics.json").read_text())
    decisions = m["per_scene"][0]["decisions"]
    assert decisions and all(report_sim.parse_decision(d)["tier"] for d in decisions)
    cells = driver.find_elements("css selector", ".timeline .step")
    assert len(cells) == len(decisions)
    assert cells[0].get_attribute("title").startswith(f"t = 0.0 s: {decisions[0]}")


def test_sim_page_animates_a_collision_and_marks_it(tmp_path, driver):
    """A hand-built ego driving into a parked car: its GIF is shown, the contact outlined on the timeline."""
    from tests.test_sim import straight_scene

    scene = straight_scene(keyframes=8, parked_at=30.0)
    policy = policies.make_policy("constant-velocity")
    (rollout,) = loop.simulate([scene], policy)
    rollout.decisions = ["keep_lane/normal (efficiency: axiom:cruise) [learned]"] * len(rollout.plans)
    entry = metrics.score_scene(scene, rollout)
    assert entry["first_at_fault_collision_s"] is not None
    report = results.sim_report(
        [scene],
        [rollout],
        policy="constant-velocity",
        store="hand-built <scene>",
        reactive=False,
        polygons_given=False,
        perception=None,
        wall_seconds=1.0,
    ).to_json()
    animate.save_gif(scene, rollout, tmp_path / "gifs" / f"{scene.scene_token}.gif", dpi=30)
    page = report_sim.write_sim_report(tmp_path, report, scenes=[scene], rollouts=[rollout])
    state = browser.load(driver, page)
    assert_renders(state, images=1)
    assert state["images"][0]["src"] == f"gifs/{scene.scene_token}.gif"
    assert "hand-built &lt;scene&gt;" in page.read_text()  # the settings are escaped
    marked = driver.find_elements("css selector", ".timeline .step.event")
    k = int(entry["first_at_fault_collision_s"] // report_sim.REPLAN_S)
    assert len(marked) == 1 and "first at-fault contact" in marked[0].get_attribute("title")
    assert marked[0].get_attribute("title").startswith(f"t = {k * report_sim.REPLAN_S:.1f} s")
    ths = driver.find_elements("css selector", "#scenes th")
    ths[1].click()  # sorting must not raise in the page's script
    assert not browser.errors({"console": driver.get_log("browser")})


def test_eval_page_shows_the_worst_and_colliding_frames(tmp_path_factory, driver):
    """`nsjax eval` on the tiny run: metric table, per-step plot, a thumbnail per shown frame linking to its
    explanation (figure and JSON written), the rule report."""
    from tests.test_eval import tiny_args, trained_run

    workdir = trained_run(tmp_path_factory)
    out = run_cli(["eval", *tiny_args(workdir)])
    page = workdir / "eval" / "index.html"
    assert f"nsjax eval: wrote {page}" in out
    pred = np.load(workdir / "eval" / "predictions.npz")
    shown = report_eval.select_frames(pred["l2"], pred["collided"])
    indices = {i for i, _ in shown}
    assert len(indices) == len(shown) >= min(report_eval.WORST, len(pred["token"]))
    assert set(np.flatnonzero(pred["collided"].any(axis=1))) <= indices
    state = browser.load(driver, page)
    assert_renders(state, images=1 + len(shown))  # the per-step plot and one thumbnail per frame
    assert state["tables"]["frames"] == len(shown) and state["tables"]["metrics"] >= 3
    assert state["tables"]["axioms"] > 0
    for link in driver.find_elements("css selector", "#frames a"):
        target = link.get_attribute("href")
        assert target.startswith("file://") and (page.parent / link.get_attribute("href").split("/eval/")[-1]).is_file()
    chains = list((workdir / "eval" / "explain").glob("explain_*.json"))
    assert len(chains) == len(shown)


def test_escaping_and_bad_input_name_the_file_and_field(tmp_path):
    assert H.esc('<script>"x"</script>') == "&lt;script&gt;&quot;x&quot;&lt;/script&gt;"
    assert H.href("gifs/a b#<c>.gif") == "gifs/a%20b%23%3Cc%3E.gif"
    good = {
        "policy": "p",
        "store": "s",
        "reactive": False,
        "scenes": 1,
        "score": 1.0,
        **{k: 1.0 for k in report_sim.SUBSCORES},
        "per_scene": [
            {
                "scene_token": "<t>",
                "score": 1.0,
                **{k: 1.0 for k in report_sim.SUBSCORES},
                "simulated_seconds": 1.0,
                "first_at_fault_collision_s": None,
            }
        ],
    }
    page = report_sim.sim_page(good, references=[], media={}, where="m.json")
    assert "<t>" not in page and "&lt;t&gt;" in page
    bad = {**good, "per_scene": [{k: v for k, v in good["per_scene"][0].items() if k != "ego_progress"}]}
    with pytest.raises(H.ReportInputError, match=r"m\.json: per_scene\[0\]: field 'ego_progress' missing"):
        report_sim.sim_page(bad, references=[], media={}, where="m.json")
    # a reference run beside this one lacking a sub-score is named, not silently left out
    (tmp_path / "ref").mkdir()
    (tmp_path / "ref" / "metrics.json").write_text(json.dumps(good))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "metrics.json").write_text(json.dumps({k: v for k, v in good.items() if k != "score"}))
    with pytest.raises(H.ReportInputError, match=r"broken/metrics\.json: field 'score' missing"):
        report_sim.reference_runs(tmp_path / "this")
    with pytest.raises(H.ReportInputError, match=r"m\.json: per_step: field 'tpc' missing"):
        report_eval.check_metrics(
            {
                **{f"{k}_{h}": 0.0 for k in ("l2", "col", "tpc") for h in report_eval.HORIZONS},
                "per_step": {"time_s": [], "l2": [], "col": []},
                "provenance": {},
            },
            "m.json",
        )


def test_failing_subscore_and_frame_selection():
    base = {k: 1.0 for k in report_sim.SUBSCORES}
    assert report_sim.failing_subscore(base) is None
    assert report_sim.failing_subscore({**base, "ego_progress": 0.5, "comfort": 0.0}) == "ego_progress"  # 2.5 > 2
    assert (
        report_sim.failing_subscore({**base, "drivable_area_compliance": 0.0, "ego_progress": 0.0})
        == "drivable_area_compliance"
    )
    assert report_sim.failing_subscore({**base, "drivable_area_compliance": None}) is None
    assert report_sim.parse_decision("stop/zero (safety: axiom:a1) [pdm 3]") == {
        "action": "stop",
        "speed": "zero",
        "tier": "safety",
        "source": "axiom:a1",
        "plan": "pdm 3",
    }
    assert report_sim.parse_decision("keep_lane/current (comfort) [learned]")["source"] is None
    l2 = np.array([[1.0, 2.0], [5.0, np.nan], [np.nan, np.nan], [0.1, 0.1]])
    collided = np.array([[False, False], [False, False], [False, False], [False, True]])
    assert report_eval.select_frames(l2, collided, worst=1) == [(1, ["L2 rank 1"]), (3, ["collision"])]
    assert report_eval.select_frames(l2, collided, worst=9)[-1] == (3, ["L2 rank 3", "collision"])


def test_a_missing_browser_fails_with_the_way_to_install_it(monkeypatch):
    monkeypatch.setattr(browser.shutil, "which", lambda name: None)
    with pytest.raises(browser.BrowserMissing, match=r"chromium and chromedriver not found.*make setup"):
        browser.executables()
