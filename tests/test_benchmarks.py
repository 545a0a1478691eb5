"""The benchmark suite cannot rot: one tiny case of every section of `benchmarks/run.py`.

`run.py --tiny` runs each section at tiny sizes (a 32-wide planner on 16
agents and polylines, a few steps and frames, a few hundred val frames for
the metrics) in one child process, exactly as `make bench` runs them at full
size: the same code paths, including the assertions each benchmark makes
before it times anything (the PyTorch port's parameter count and loss equal
the Flax planner's, `evaluate_planning` equals the Shapely loop, the scan
and unrolled rollouts agree). A failed assertion or exception becomes an
error row and a non-zero exit, which fails these tests. The tests then
check that every row is a well-formed figure comparing two named things,
with a finite, positive value, and spot-check values that follow from
the rows' own parts (a ratio is a_value / b_value, a headroom is the
budget over the p99).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from conftest import REPO_ROOT

SECTIONS = ("metrics", "train", "profile", "inference", "reasoning", "kbm", "sim", "memory")
# Rows measured at every size; the tiny run skips only what takes minutes by
# nature (torch.compile's first step; the LLM extractor at seconds per frame).
EXPECTED = {
    "metrics": {"metrics_vectorised_vs_shapely_loop"},
    "train": {"train_step_jax_vs_torch_eager", "train_step_jax_vs_torch_compile", "train_step_2_vs_1_devices", "train_step_packed_vs_padded",
              "train_step_rows_vs_padded",
              "train_step_sequential_vs_concurrent_scheduler", "train_step_huge_vs_small_host_pages",
              "train_step_flops_fraction", "ego_step_lean_vs_padded", "pipeline_vs_train_step"},
    "profile": {f"profile_{p}_torch_vs_jax" for p in ("ego_encoder", "agent_encoder", "polyline_encoder", "scene_attention",
                "decoder_attention", "heads", "bicycle_model", "losses", "optimizer", "host", "step")},
    "inference": {"inference_planner_headroom_10fps", "inference_planner_headroom_2hz",
                  "inference_decide_plan_headroom_10fps", "inference_decide_plan_headroom_2hz",
                  "inference_decide_plan_vs_planner", "inference_batched_loop_vs_planner"},
    "reasoning": {"reasoning_fixed_rules_vs_paper_5ms", "reasoning_template_every_frame_vs_paper_5ms",
                  "reasoning_template_rules_solve_vs_paper_5ms",
                  "precompute_template_vs_2hz"},
    "kbm": {"kbm_unrolled_vs_scan"},
    "sim": {"sim_planner_vs_realtime", "sim_10x20s_vs_60s_target", "sim_planner_10_mini_vs_10s_target",
            "sim_pdm_closed_10_mini_vs_30s_target", "sim_check_cost"},
    "memory": {"memory_train_peak_vs_floor", "memory_eval_peak_vs_floor"},
}  # fmt: skip
SKIPPED_WHEN_TINY = {"train_step_jax_vs_torch_compile"}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, shared_data):
    out = tmp_path_factory.mktemp("bench") / "results-tiny.json"
    proc = subprocess.run([sys.executable, str(REPO_ROOT / "benchmarks" / "run.py"), "--tiny", "--out", str(out)],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=900)  # fmt: skip
    if proc.returncode:
        pytest.fail(
            f"benchmarks/run.py --tiny failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
        )
    return json.loads(out.read_text())


def _rows(doc, section):
    return {r["name"]: r for r in doc["rows"] if r["section"] == section}


def test_tiny_run_covers_every_section(tiny_run):
    assert tiny_run["mode"] == "tiny"
    assert set(tiny_run["seconds"]) == set(SECTIONS)
    assert not [r for r in tiny_run["rows"] if "error" in r]
    for section in SECTIONS:
        assert set(_rows(tiny_run, section)) == EXPECTED[section], section


@pytest.mark.parametrize("section", SECTIONS)
def test_rows_are_well_formed_finite_and_positive(tiny_run, section):
    for name, r in _rows(tiny_run, section).items():
        for key in ("value", "unit", "a", "b", "machine"):
            assert key in r, (name, key)
        assert r["a"] and r["b"] and r["a"] != r["b"], name
        assert r["machine"] == tiny_run["rows"][0]["machine"] and "cores" in r["machine"]
        if name in SKIPPED_WHEN_TINY:
            assert r.get("skipped") and r["value"] is None, name  # NaN, written as JSON null
            continue
        if name == "profile_heads_torch_vs_jax" and r.get("skipped"):  # a difference of timings: <= 0 under noise
            assert r["value"] is None and r["b_value"] <= 0 and "below their noise" in r["skipped"], r
            continue
        assert math.isfinite(r["value"]) and r["value"] > 0, (name, r["value"])
        for key in ("a_value", "b_value", "p50_ms", "p99_ms"):
            if key in r:
                assert math.isfinite(r[key]) and r[key] > 0, (name, key, r[key])


def test_ratios_follow_from_their_parts(tiny_run):
    rows = {r["name"]: r for r in tiny_run["rows"]}
    for name, r in rows.items():
        if "a_value" in r and r["unit"] in ("x", "fraction") and "skipped" not in r:
            assert r["value"] == pytest.approx(r["a_value"] / r["b_value"], rel=1e-9), name
    for what in ("planner", "decide_plan"):
        p99 = rows[f"inference_{what}_headroom_10fps"]["p99_ms"]
        assert rows[f"inference_{what}_headroom_10fps"]["value"] == pytest.approx(100.0 / p99)
        assert rows[f"inference_{what}_headroom_2hz"]["value"] == pytest.approx(500.0 / p99)
        assert rows[f"inference_{what}_headroom_2hz"]["p50_ms"] <= p99
    # the benchmarks' own checks, recorded on the rows
    train = rows["train_step_jax_vs_torch_eager"]
    assert train["params"] > 0 and train["loss_torch"] == pytest.approx(train["loss_flax"], rel=1e-4, abs=1e-5)
    assert rows["metrics_vectorised_vs_shapely_loop"]["agreed_on"] >= 10
    assert rows["train_step_flops_fraction"]["value"] < 1.5  # a step cannot beat the measured matmul ceiling by much


class _FakeSection:
    """A section of one fixed figure: what is under test is run.py's handling of load, not a benchmark."""

    @staticmethod
    def run(quick, tiny):
        return [{"name": "fake_ratio", "value": 2.0, "unit": "x", "a": "a", "b": "b"}]


@pytest.mark.parametrize("load, written", [(0.4, True), (3.2, False)])
def test_a_busy_machine_writes_no_ratio(monkeypatch, tmp_path, capsys, load, written):
    sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
    import run as bench_run  # benchmarks/run.py

    monkeypatch.setattr(bench_run, "SECTIONS", {"fake": "nsjax_fake_bench_section"})
    monkeypatch.setitem(sys.modules, "nsjax_fake_bench_section", _FakeSection)
    monkeypatch.setattr(bench_run, "RESULTS", tmp_path / "results.json")
    monkeypatch.setattr(bench_run, "REPORT", tmp_path / "BENCHMARKS.md")
    monkeypatch.setattr(bench_run.C, "REPO", tmp_path)
    monkeypatch.setattr(bench_run.C, "force_two_devices", lambda: None)
    monkeypatch.setattr(bench_run.os, "getloadavg", lambda: (load, load, load))
    monkeypatch.setattr(bench_run.C.os, "getloadavg", lambda: (load, load, load))
    assert bench_run.main(["--only", "fake"]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "BENCHMARKS.md").is_file() is written and (tmp_path / "results.json").is_file() is written
    assert ("MACHINE BUSY" in out) is (not written) and "| fake_ratio | 2 | x |" in out
    if written:
        doc = json.loads((tmp_path / "results.json").read_text())
        assert doc["busy"] is False and doc["rows"][0]["load_before"] == load == doc["rows"][0]["load_after"]


# --- benchmarks/bench_make_train.py: `make train` against an earlier commit -----------------------------------


def _bench_make_train():
    sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
    import bench_make_train

    return bench_make_train


def test_make_train_runs_in_a_fresh_shells_environment():
    bench = _bench_make_train()
    env = {"HOME": "/h", "XLA_FLAGS": "--xla_dump_to=/d --xla_force_host_platform_device_count=2",
           "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1:glibc.malloc.arena_max=2", "NSJAX_SYSTEM_MALLOC": "1"}  # fmt: skip
    assert bench.fresh_env(env) == {
        "HOME": "/h",
        "XLA_FLAGS": "--xla_dump_to=/d",
        "GLIBC_TUNABLES": "glibc.malloc.arena_max=2",
    }
    assert (
        bench.fresh_env(
            {"XLA_FLAGS": "--xla_force_host_platform_device_count=2", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
        )
        == {}
    )


def test_make_train_alternates_which_contender_runs_first():
    assert _bench_make_train().schedule(3) == [(0, "checkout"), (0, "base"), (1, "base"), (1, "checkout"),
                                               (2, "checkout"), (2, "base")]  # fmt: skip


def test_make_train_reads_the_eval_table_and_wall_time_line():
    text = ("train:  99%|#########9| 792/800 [02:31<00:01, 5.3step/s]\rtrain: 100%|##########| 800/800\n"
            "nsjax eval: 246 val frames, checkpoint step 800 (stp3 protocol)\n"
            "                1s      2s      3s    Avg.\n"
            "L2 (m)         0.191   0.472   0.900   0.521\n"
            "Col. (%)       0.000   0.357   0.873   0.410\n"
            "TPC (m)        0.366   0.640   0.937   0.648\n"
            "nsjax train: wall time 216.3 s: inputs 46.9 s, model 2.3 s\n")  # fmt: skip
    assert _bench_make_train().read_output(text) == {
        "l2_avg_m": 0.521,
        "collision_avg_pct": 0.410,
        "wall_time_line": "wall time 216.3 s: inputs 46.9 s, model 2.3 s",
    }
    assert _bench_make_train().read_output("no table\n") == {
        "l2_avg_m": None,
        "collision_avg_pct": None,
        "wall_time_line": None,
    }


# A stand-in `nsjax` package for a throwaway repository: its CLI prints an eval table whose L2 names the commit's
# code, and the environment it was given.
_FAKE_CLI = """import os, sys
assert sys.argv[1:4] == ["train", "--config", "experiments/default.py"] and sys.argv[4] == "--workdir", sys.argv
assert os.path.isdir(sys.argv[5])
sum(range(3_000_000))  # some CPU time for the CPU row to divide by
print("L2 (m)  0.1  0.2  0.3  {l2}")
print("Col. (%)  0  0  0  {col}")
print("nsjax train: wall time 0.1 s: GLIBC_TUNABLES=" + os.environ.get("GLIBC_TUNABLES", "-")
      + " XLA_FLAGS=" + os.environ.get("XLA_FLAGS", "-") + " cwd=" + os.path.basename(os.getcwd()))
"""


def test_make_train_runs_each_commits_own_code_from_its_own_tree(tmp_path, monkeypatch):
    bench = _bench_make_train()
    repo = tmp_path / "repo"
    (repo / "nsjax" / "cli").mkdir(parents=True)
    (repo / "nsjax" / "__init__.py").write_text("")
    git = lambda *a: subprocess.run(["git", "-C", str(repo), *a], check=True, capture_output=True, text=True).stdout
    git("init", "-q")
    git("config", "user.email", "t@example.invalid")
    git("config", "user.name", "t")
    for l2, col in (("0.900", "1.5"), ("0.500", "0.25")):  # the base commit, then this checkout's
        (repo / "nsjax" / "cli" / "__main__.py").write_text(_FAKE_CLI.format(l2=l2, col=col))
        git("add", "-A")
        git("commit", "-q", "-m", f"l2 {l2}")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=1")
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    result = bench.measure(base="HEAD~1", rounds=2, repo=repo)

    assert [(r["round"], r["contender"]) for r in result["runs"]] == bench.schedule(2)
    for r in result["runs"]:
        want = (0.9, 1.5) if r["contender"] == "base" else (0.5, 0.25)
        assert (r["l2_avg_m"], r["collision_avg_pct"]) == want, r  # each ran its own commit's code
        assert r["wall_time_line"].startswith("wall time 0.1 s: GLIBC_TUNABLES=- XLA_FLAGS=- cwd="), r
        assert r["wall_s"] > 0 and r["cpu_s"] >= 0
    assert result["runs"][0]["wall_time_line"].endswith("cwd=repo")  # the checkout runs from the repository itself
    assert result["base"] == git("rev-parse", "--short", "HEAD~1").strip()
    assert result["checkout"] == git("rev-parse", "--short", "HEAD").strip()
    (repo / "nsjax" / "__init__.py").write_text("# edited\n")
    assert bench.checkout_label(repo) == result["checkout"] + " with uncommitted changes"
    wall = {(r["round"], r["contender"]): r["wall_s"] for r in result["runs"]}
    assert result["ratios"] == [round(wall[k, "base"] / wall[k, "checkout"], 4) for k in range(2)]
    assert git("worktree", "list").count("\n") == 1  # the base's worktree is gone again
    speedup, cpu = bench.rows_of(result)
    k = result["ratios"].index(min(result["ratios"]))  # the lower middle of two rounds
    assert speedup["value"] == pytest.approx(speedup["a_value"] / speedup["b_value"], rel=1e-3)
    assert (speedup["a_value"], speedup["b_value"]) == (wall[k, "base"], wall[k, "checkout"])
    assert speedup["spread"] == [min(result["ratios"]), max(result["ratios"])]
    assert cpu["b_value"] > 0 and cpu["value"] == pytest.approx(cpu["a_value"] / cpu["b_value"])


def test_make_train_names_the_failing_contender(tmp_path):
    bench = _bench_make_train()
    repo = tmp_path / "repo"
    (repo / "nsjax" / "cli").mkdir(parents=True)
    (repo / "nsjax" / "__init__.py").write_text("")
    (repo / "nsjax" / "cli" / "__main__.py").write_text("import sys; print('no data'); sys.exit(3)")
    git = lambda *a: subprocess.run(["git", "-C", str(repo), *a], check=True, capture_output=True, text=True)
    git("init", "-q")
    git("-c", "user.email=t@example.invalid", "-c", "user.name=t", "commit", "-q", "--allow-empty", "-m", "empty")
    git("add", "-A")
    git("-c", "user.email=t@example.invalid", "-c", "user.name=t", "commit", "-q", "-m", "fails")
    with pytest.raises(RuntimeError, match=r"checkout .*exited 3:\nno data"):
        bench.measure(base="HEAD", rounds=1, repo=repo)
    assert git("worktree", "list").stdout.count("\n") == 1
