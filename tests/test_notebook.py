"""notebooks/ablations.ipynb runs top to bottom at NSJAX_BUDGET=tiny, and what it shows is what it wrote."""

from __future__ import annotations

import json

import nbformat
import pytest
from nbclient import NotebookClient

from tests.conftest import REPO_ROOT

NOTEBOOK = REPO_ROOT / "notebooks" / "ablations.ipynb"
FLAGS = {"baseline": (False, False), "KBM only": (True, False), "KBM + ASP": (True, True)}


def test_committed_notebook_shows_a_small_run():
    """The page a reader opens carries the tables and plots of a `small` run (`make notebook`), every cell run in order."""
    nb = nbformat.read(NOTEBOOK, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    counts = [c.execution_count for c in code]
    assert all(counts) and counts == sorted(counts), (
        f"cells not run top to bottom in one kernel: {counts} (make notebook)"
    )
    outputs = [o for c in code for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    summary = json.loads(next(x for x in text.splitlines() if x.startswith("SUMMARY "))[len("SUMMARY ") :])
    assert summary["budget"] == "small" and set(summary["status"]) == set(FLAGS)
    assert {n: summary["flags"][n] for n in FLAGS} == {n: {"use_kbm": k, "use_asp": a} for n, (k, a) in FLAGS.items()}
    table = next(
        o
        for o in outputs
        if o.output_type == "display_data" and "text/markdown" in o.data and "L2 (m) Avg." in o.data["text/markdown"]
    ).data["text/markdown"]
    for name in FLAGS:  # the table on the page shows the run's numbers
        row = next(r for r in table.splitlines() if r.startswith(f"| {name} (n="))
        assert f"{summary['metrics'][name]['l2_avg']:.3f}" in row
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 6
    assert str(REPO_ROOT) not in NOTEBOOK.read_text()  # the page names no path of the machine it ran on


def test_notebook_runs_at_the_tiny_budget(tmp_path, monkeypatch):
    monkeypatch.setenv("NSJAX_BUDGET", "tiny")
    monkeypatch.setenv("NSJAX_NOTEBOOK_WORKDIR", str(tmp_path / "runs"))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(
        nb, timeout=240, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    ).execute()

    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    summary = json.loads(next(x for x in text.splitlines() if x.startswith("SUMMARY "))[len("SUMMARY ") :])
    assert summary["budget"] == "tiny" and summary["workdir"] == str(tmp_path / "runs")
    assert set(summary["status"]) == set(FLAGS) and all(s.startswith("trained") for s in summary["status"].values())
    slug = {"baseline": "baseline", "KBM only": "kbm", "KBM + ASP": "kbm_asp"}
    for name, (use_kbm, use_asp) in FLAGS.items():
        written = json.loads((tmp_path / "runs" / slug[name] / "eval" / "metrics.json").read_text())
        assert written["provenance"]["model"] == summary["flags"][name] == {"use_kbm": use_kbm, "use_asp": use_asp}
        assert written["provenance"]["checkpoint_step"] == 2
        for k, v in summary["metrics"][name].items():
            assert v == pytest.approx(written[k]), (name, k)
    # The table shows the written numbers (3 decimals), one row per variant.
    table = next(
        o
        for o in outputs
        if o.output_type == "display_data" and "text/markdown" in o.data and "L2 (m) Avg." in o.data["text/markdown"]
    ).data["text/markdown"]
    for name in FLAGS:
        row = next(r for r in table.splitlines() if r.startswith(f"| {name} (n=1)"))
        assert f"{summary['metrics'][name]['l2_avg']:.3f}" in row
    # One explained frame, a figure per variant, the variants' different initial speeds reported.
    assert len(summary["explained_frames"]) == 1 and summary["max_gap_m"][0] >= 0
    pngs = [o for o in outputs if o.output_type in ("display_data", "execute_result") and "image/png" in o.data]
    assert len(pngs) >= 3 + 3  # metrics, per-step curves, 3 explanations, overlay, rule report
    assert set(summary["explained_initial_speed"]) == set(FLAGS)
    # Without the ASP path there is no velocity bias: both KBM-free-of-ASP variants start at the same v0.
    v = summary["explained_initial_speed"]
    assert v["baseline"] == pytest.approx(v["KBM only"], abs=1e-5)
