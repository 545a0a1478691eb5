"""Faults and bad input: one-line user errors from the CLI, early checks, the workdir lock,
checkpoint fallback. The CLI runs in-process (`nsjax.cli.main`) with its output captured."""

from __future__ import annotations

import json
import os
import re
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from nsjax import cli
from nsjax import config as config_lib
from nsjax.cli import decide as commands_decide
from nsjax.reasoning import config as rconfig
from nsjax.workdir import checkpoint, lock
from tests.conftest import REPO_ROOT

SMOKE = REPO_ROOT / "experiments" / "smoke.py"
SCENE = {
    "ego": {"speed": 8.0, "command": "straight"},
    "objects": [{"category": "vehicle", "x": 25.0, "y": 0.0}],
    "map": {},
}


def _run(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def scene_file(tmp_path):
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(SCENE))
    return p


# --- decide: rules files and scenes ---------------------------------------------------------------------


def test_rule_clingo_cannot_parse_is_rejected_and_the_frame_decided(tmp_path, scene_file, capsys):
    rules = tmp_path / "r.lp"
    rules.write_text("suggestion(yield, zero, safety) :- ego_speed(X), X = not.\n")
    rc, out, err = _run(["decide", scene_file, "--rules", rules, "--extractor", "none"], capsys)
    assert rc == 0 and out.startswith("final_decision(")
    assert "Clingo cannot parse it" in _one_error_line(err)


def test_rules_file_not_utf8_or_over_the_cap_is_one_line(tmp_path, scene_file, capsys):
    latin = tmp_path / "latin1.lp"
    latin.write_bytes("suggestion(yield, zero, safety) :- command(gauche). % caf\xe9\n".encode("latin-1"))
    rc, _, err = _run(["decide", scene_file, "--rules", latin], capsys)
    assert rc == 2 and str(latin) in _one_error_line(err) and "not UTF-8" in err
    cap = int(rconfig.get_section().max_rule_text_chars)
    big = tmp_path / "big.lp"
    big.write_text("suggestion(fly, fast, comfort).\n" * (cap // 32 + 10))  # 8 MB in the issue; past the cap is enough
    rc, _, err = _run(["decide", scene_file, "--rules", big], capsys)
    assert rc == 2 and str(big) in _one_error_line(err) and "max_rule_text_chars" in err


def test_many_rejected_rules_are_summarised(tmp_path, scene_file, capsys):
    rules = tmp_path / "many.lp"
    rules.write_text("suggestion(fly, fast, comfort) :- lead(I).\n" * 500)  # 22 KB: under the size cap
    rc, _, err = _run(["decide", scene_file, "--rules", rules, "--extractor", "none"], capsys)
    lines = err.splitlines()
    assert rc == 0 and len(lines) == commands_decide.SHOW_REJECTED + 1
    assert (
        lines[-1]
        == f"... and {rconfig.get_section().max_statements + 1 - commands_decide.SHOW_REJECTED} more rejected rules (all of them: --json)"
    )


def test_block_comments_are_scanned_in_linear_time():
    from nsjax.reasoning import validate

    cfg = rconfig.get_section()
    v = validate.validate_rules("%* " * 40_000, cfg)  # 120 KB; it backtracked for 30 s with the old regex
    assert v.rules == [] and len(v.rejected) == 1  # refused whole by the size cap, without scanning
    cfg.max_rule_text_chars = 200_000
    v = validate.validate_rules("%* " * 40_000, cfg)  # now scanned: one unterminated comment
    assert [r["reason"] for r in v.rejected] == ["unterminated block comment: '%*' on line 1 has no '*%'"]
    text = "suggestion(yield, zero, safety). %* a *% suggestion(keep_lane, slow, safety) :- lead(I). % x\n" * 3
    assert [s for s in validate.split_statements(text)][:2] == [
        "suggestion(yield, zero, safety).",
        "suggestion(keep_lane, slow, safety) :- lead(I).",
    ]


@pytest.mark.parametrize(
    "scene, field",
    [
        ({"ego": {"speed": 1e308, "command": "straight"}}, "ego.speed"),
        (
            {
                "ego": {"speed": 5.0, "command": "straight"},
                "objects": [{"category": "vehicle", "x": 10.0, "y": 0.0, "vx": -1e300}],
            },
            "objects[0].vx",
        ),
        ({"ego": {"speed": 10**400, "command": "straight"}}, "ego.speed"),
    ],
)
def test_huge_numbers_in_a_scene_are_one_line(tmp_path, capsys, scene, field):
    p = tmp_path / "s.json"
    p.write_text(json.dumps(scene))
    rc, _, err = _run(["decide", p], capsys)
    assert rc == 2 and field in _one_error_line(err) and str(p) in err


def test_deeply_nested_json_is_one_line(tmp_path, capsys):
    p = tmp_path / "deep.json"
    p.write_text("[" * 100_000 + "]" * 100_000)
    rc, _, err = _run(["decide", p], capsys)
    assert rc == 2 and "nested too deeply" in _one_error_line(err)


def test_duplicate_keys_in_a_scene_are_refused_naming_the_key(tmp_path, capsys):
    # json keeps the last copy: a second, empty "objects" would hide the pedestrian 9 m ahead
    p = tmp_path / "dup.json"
    p.write_text(
        '{"ego": {"speed": 8.0, "command": "straight"}, "objects": [{"category": "pedestrian", "x": 11.5, '
        '"y": 0.0}], "objects": [], "map": {}}'
    )
    rc, _, err = _run(["decide", p], capsys)
    line = _one_error_line(err)
    assert rc == 2 and str(p) in line and "duplicate key 'objects'" in line
    p.write_text(p.read_text().replace(', "objects": []', ""))  # the same scene without the duplicate
    rc, out, _ = _run(["decide", p, "--json"], capsys)
    assert rc == 0 and json.loads(out)["action"] == "emergency_stop"
    nested = tmp_path / "nested.json"
    nested.write_text('{"ego": {"speed": 8.0, "speed": 0.0, "command": "straight"}, "objects": []}')
    rc, _, err = _run(["decide", nested], capsys)
    assert rc == 2 and "duplicate key 'speed'" in _one_error_line(err)


def test_duplicate_keys_in_results_and_rule_answers_are_refused(tmp_path):
    from nsjax.data import perception
    from nsjax.reasoning.extractors import llm_common as lc

    p = tmp_path / "results.json"
    p.write_text('{"meta": {}, "results": {"T": []}, "results": {}}')
    with pytest.raises(perception.PerceptionError, match=r"results\.json: duplicate key 'results'") as e:
        perception.load_results(p)
    assert "\n" not in str(e.value)
    table = lc.condition_table(lc.load_conditions())
    rule = '{"action": "keep_lane", "speed": "fast", "type": "efficiency", "conditions": ["pedestrian_in_path"]}'
    for answer, key in [
        ('{"rules": [' + rule + '], "rules": []}', "rules"),
        ('{"rules": [' + rule.replace('"speed": "fast"', '"speed": "slow", "speed": "fast"') + "]}", "speed"),
    ]:
        r = lc.parse_rules(answer, table)
        assert r.specs == [] and f"duplicate key '{key}'" in r.dropped[0]["reason"], r
    assert lc.parse_rules('{"rules": [' + rule + "]}", table).specs  # the same answer without the duplicate


def _pathological_answers(rng) -> list[str]:
    """Answers built to make a backtracking or recursive parser slow: long runs of what a rule pattern
    almost matches, deep nesting, repeated openers; random mixes of their pieces."""
    rule = "suggestion(keep_lane, fast, safety) :- "
    fixed = [
        rule + " " * 4000,
        rule + " " * 8000,
        rule * 300,
        "suggestion(" * 700,
        "suggestion(a," * 600,
        ":- " * 2700,
        " ." * 4000,
        "{" * 8000,
        '{"rules": [' * 2000,
        "[" * 8000,
        "<think>" * 1000,
        "```" * 2000,
        rule + "pedestrian_in_path, " * 400,
        "x" * 1_000_000,
    ]
    pieces = [rule, " ", ",", "pedestrian_in_path", ":-", "(", ")", "{", '"rules": [', "<think>", "\n", "."]
    mixes = ["".join(rng.choice(pieces, size=int(rng.integers(500, 3000)))) for _ in range(30)]
    return fixed + mixes


def test_rule_answers_parse_in_linear_time_and_never_raise():
    import time

    import numpy as np

    from nsjax.reasoning.extractors import llm_common as lc

    table = lc.condition_table(lc.load_conditions())
    worst = 0.0
    for answer in _pathological_answers(np.random.default_rng(3)):
        t0 = time.perf_counter()
        r = lc.parse_rules(answer, table)
        worst = max(worst, time.perf_counter() - t0)
        assert r.format in ("json", "dsl", "none")
        if len(answer) > lc.MAX_ANSWER_CHARS:
            assert any("parsed up to" in d["reason"] for d in r.dropped)
    # the old pattern took 17 s on the first (4 KB) answer and 125 s on the second (8 KB); linear is milliseconds
    assert worst < 1.0, worst
    # a valid rule after a long run of spaces on its line is still found
    ok = lc.parse_rules("suggestion(yield, slow, safety) :- " + " " * 3000 + "pedestrian_in_path.", table)
    assert [s.action for s in ok.specs] == ["yield"]


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (
            ["--perception-preset", "light", "--perception-set", "pos_std=nan"],
            "pos_std=nan'. value must be a finite number",
        ),
        (["--perception-preset", "light", "--perception-set", "pos_std=inf"], "value must be a finite number"),
        (
            ["--perception-preset", "light", "--perception-set", "fp_rate=1e12"],
            "at most 100 false positives per sample",
        ),
        (["--perception-preset", "light", "--perception-set", "miss_vehicle=2"], "a probability, at most 1"),
        (
            ["--perception-preset", "light", "--perception-score-threshold", "nan"],
            "threshold nan: expected a number in .0, 1.",
        ),
        (["--perception-preset", "light", "--perception-seed", "-1"], "--perception-seed -1: expected an integer >= 0"),
    ],
)
def test_sim_numbers_are_checked_where_they_enter(tmp_path, capsys, argv, pattern):
    rc, _, err = _run(
        ["sim", "--store", tmp_path / "none", "--policy", "log-replay", *argv, "--out", tmp_path / "o"], capsys
    )
    assert rc == 2 and re.search(pattern, _one_error_line(err)), err
    assert not (tmp_path / "o").exists()


def test_label_and_perturb_numbers_are_checked(tmp_path):
    from nsjax.data import perception, perturb
    from nsjax.reasoning import score

    for bad in ("nan", "inf", "-0.1", "1.5"):
        with pytest.raises(perception.PerceptionError, match="--score-threshold .*: expected a number in"):
            perception.check_score_threshold(bad)

    with pytest.raises(score.ScoreError, match="stop_speed: 'nan' is not a finite number"):
        score.LabelConfig.from_overrides(["stop_speed=nan"])
    with pytest.raises(perturb.PerceptionError, match="pos_std=nan"):
        perturb.noise_model("medium", ["pos_std=nan"])


def test_a_refused_train_leaves_no_empty_workdir(tmp_path, capsys):
    workdir = tmp_path / "new-run"
    rc, _, err = _run(["train", "--config", SMOKE, "--workdir", workdir, "train.num_steps=-1"], capsys)
    assert rc == 2 and "num_steps" in _one_error_line(err)
    assert not workdir.exists()


def test_damaged_index_readme_as_config_and_deep_results_are_one_line(tmp_path, capsys):
    from nsjax.data import perception, store
    from tests.test_data import SMALL, _scenes

    out = tmp_path / "st"
    store.convert(out, _scenes(1), shapes=SMALL, source={"name": "a"}, progress=False)
    (out / "index.npz").write_bytes((out / "index.npz").read_bytes()[:100])  # truncated
    with pytest.raises(store.StoreError, match=r"index.npz: unreadable index"):
        store.open_store(out)
    rc, _, err = _run(["eval", "--config", REPO_ROOT / "README.md", "--workdir", tmp_path / "w"], capsys)
    assert rc == 2 and "README.md: not a Python config file" in _one_error_line(err)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(perception.PerceptionError, match="nested too deeply"):
        perception.load_results(deep)


def test_ctrl_c_is_one_line_and_status_130(monkeypatch, capsys, scene_file):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(commands_decide, "run", interrupted)
    rc, _, err = _run(["decide", scene_file], capsys)
    assert rc == 130 and _one_error_line(err) == "nsjax decide: interrupted"


def test_full_disk_in_sim_is_one_line_and_leaves_no_temp_file(tmp_path, capsys, monkeypatch, shared_data):
    import errno

    from nsjax import io
    from nsjax.data import convert

    store_dir = tmp_path / "st"
    convert.convert_source(
        "scenarionet", store_dir, input_path=shared_data / "nuscenes-mini-scenarionet", progress=False
    )
    out = tmp_path / "o"
    real = io.atomic_write

    def full(path, write):
        def failing(f):
            f.write(b"{")
            raise OSError(errno.ENOSPC, "No space left on device")  # as a write on a full disk: no file named

        return real(path, failing)

    monkeypatch.setattr(io, "atomic_write", full)
    rc, _, err = _run(["sim", "--store", store_dir, "--policy", "stand-still", "--scenes", "1", "--out", out], capsys)
    assert rc == 2 and _one_error_line(err).endswith(f"{out / 'metrics.json'}: No space left on device")
    assert sorted(p.name for p in out.iterdir()) == []  # no temporary file, no half-written metrics.json


def test_a_config_that_does_not_match_the_checkpoint_is_one_line(tmp_path_factory, capsys):
    from tests.test_eval import TINY, trained_run

    workdir = trained_run(tmp_path_factory)
    capsys.readouterr()  # the tiny run's own training output, when it trains here first
    d = json.loads((workdir / "config.json").read_text())["model"]["d_model"]
    args = [f"inputs.data_dir={str(workdir / 'data')!r}", *TINY, f"model.d_model={2 * d}"]
    rc, _, err = _run(["eval", "--config", SMOKE, "--workdir", workdir, *args], capsys)
    line = _one_error_line(err)  # not 2,500 lines of orbax and asyncio tracebacks
    assert rc == 2 and f"model.d_model {2 * d} here, {d} in the run" in line
    steps = sorted(p.name for p in (workdir / "checkpoints").iterdir())
    rc, _, err = _run(["train", "--config", SMOKE, "--workdir", workdir, *args], capsys)
    assert rc == 2 and "does not match the run" in _one_error_line(err)
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == steps  # none taken for damaged and moved
    assert not (workdir / "checkpoints_damaged").exists()


def test_full_disk_in_convert_is_one_line_naming_the_shard(tmp_path, capsys, monkeypatch, shared_data):
    from array_record.python import array_record_module

    class FullDisk:
        def __init__(self, path, options):
            self.path = path

        def write(self, data):
            raise RuntimeError("INTERNAL: No space left on device")

    monkeypatch.setattr(array_record_module, "ArrayRecordWriter", FullDisk)
    out = tmp_path / "st"
    rc, _, err = _run(
        [
            "data",
            "convert",
            "--source",
            "scenarionet",
            "--input",
            shared_data / "nuscenes-mini-scenarionet",
            "--out",
            out,
            "--no-progress",
        ],
        capsys,
    )
    line = _one_error_line(err)
    assert rc == 2 and "part-00000.array_record" in line and "No space left on device" in line
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary shard left


def test_full_disk_while_checkpointing_is_one_line(tmp_path, capsys, monkeypatch):
    import errno

    import orbax.checkpoint as ocp

    from tests.test_eval import TINY

    def full(self, *args, **kwargs):  # as orbax's write on a full disk: an OSError naming no file
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ocp.CheckpointManager, "save", full)
    workdir = tmp_path / "w"
    rc, _, err = _run(
        ["train", "--config", SMOKE, "--workdir", workdir, f"inputs.data_dir={str(workdir / 'data')!r}", *TINY], capsys
    )
    errors = [line for line in err.replace("\r", "\n").splitlines() if "error" in line.lower() or "Traceback" in line]
    assert rc == 2 and len(errors) == 1, err[-2000:]
    assert errors[0].endswith("no space left on device writing checkpoint step 2"), errors  # the step, and where
    assert f"nsjax train: error: {workdir.resolve() / 'checkpoints' / '2'}: " in errors[0], errors


def test_full_disk_in_eval_and_precompute_is_one_line(tmp_path_factory, tmp_path, capsys, monkeypatch):
    import errno

    from nsjax import io
    from nsjax.data import store
    from tests.test_data import SMALL, _scenes
    from tests.test_eval import TINY, trained_run

    workdir = trained_run(tmp_path_factory)
    store.convert(tmp_path / "a", _scenes(1), shapes=SMALL, source={"name": "a"}, progress=False)
    capsys.readouterr()
    real = io.atomic_write

    def full(path, write):
        def failing(f):
            raise OSError(errno.ENOSPC, "No space left on device")

        return real(path, failing)

    monkeypatch.setattr(io, "atomic_write", full)
    rc, _, err = _run(
        ["eval", "--config", SMOKE, "--workdir", workdir, f"inputs.data_dir={str(workdir / 'data')!r}", *TINY], capsys
    )
    assert rc == 2 and _one_error_line(err).endswith("No space left on device") and "eval" in err
    assert not list((workdir / "eval").glob(".*.tmp-*"))
    rc, _, err = _run(
        ["reason", "precompute", "--store", tmp_path / "a", "--out", tmp_path / "dec", "--no-progress"], capsys
    )
    assert rc == 2 and _one_error_line(err).endswith("No space left on device")
    assert not (tmp_path / "dec" / "manifest.json").exists()


# --- configuration errors, caught early ------------------------------------------------------------------


@pytest.mark.parametrize(
    "setting, key", [("max_objects=-1", "max_objects"), ("llm_every=0", "llm_every"), ("no_such_key=1", "no_such_key")]
)
def test_precompute_bad_set_is_one_line(tmp_path, capsys, setting, key):
    rc, _, err = _run(
        ["reason", "precompute", "--store", tmp_path / "none", "--out", tmp_path / "out", "--set", setting], capsys
    )
    assert rc == 2 and key in _one_error_line(err) and "UnboundLocalError" not in err
    assert not (tmp_path / "out").exists()


def test_config_whose_get_config_raises_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad_config.py"
    bad.write_text("def get_config():\n    raise KeyError('model')\n")
    rc, _, err = _run(["train", "--config", bad, "--workdir", tmp_path / "w"], capsys)
    assert rc == 2 and str(bad) in _one_error_line(err) and "KeyError" in err


@pytest.mark.parametrize(
    "override, key",
    [
        ("train.num_steps=-5", "train.num_steps"),
        ("train.log_every=0", "train.log_every"),
        ("train.checkpoint_every=0", "train.checkpoint_every"),
        ("train.batch_size=0", "train.batch_size"),
        ("reasoning.max_objects=-1", "reasoning.max_objects"),
    ],
)
def test_bad_training_values_fail_before_any_data_work(tmp_path, capsys, override, key):
    data = tmp_path / "data"
    rc, out, err = _run(
        ["train", "--config", SMOKE, "--workdir", tmp_path / "w", f"inputs.data_dir={str(data)!r}", override], capsys
    )
    assert rc == 2 and key in _one_error_line(err)
    assert not data.exists() and "checkpoint" not in out  # no data generated, nothing "trained"


@pytest.mark.parametrize("command", ["eval", "explain"])
def test_eval_and_explain_on_an_untrained_workdir_stop_at_once(tmp_path, capsys, command):
    data = tmp_path / "data"
    extra = ["--sample", "0", "--out", tmp_path / "x"] if command == "explain" else []
    rc, _, err = _run(
        [command, "--config", SMOKE, "--workdir", tmp_path / "w", *extra, f"inputs.data_dir={str(data)!r}"], capsys
    )
    assert rc == 2 and "not trained" in _one_error_line(err)
    assert not data.exists()  # the synthetic data set was not generated first


def test_eval_out_that_is_a_file_fails_before_planning(tmp_path, capsys):
    out = tmp_path / "out.txt"
    out.write_text("mine")
    rc, _, err = _run(
        [
            "eval",
            "--config",
            SMOKE,
            "--workdir",
            tmp_path / "w",
            "--store",
            tmp_path / "s",
            "--decisions",
            tmp_path / "d",
            "--out",
            out,
        ],
        capsys,
    )
    assert rc == 2 and str(out) in _one_error_line(err) and "not writable" in err
    assert out.read_text() == "mine"


def test_internal_bugs_keep_their_traceback(monkeypatch, scene_file):
    def broken(args):
        raise KeyError("an internal bug")

    monkeypatch.setattr(commands_decide, "run", broken)
    with pytest.raises(KeyError, match="an internal bug"):
        cli.main(["decide", str(scene_file)])


# --- workdir lock --------------------------------------------------------------------------------------

HOLDER = (
    "import sys; from nsjax.workdir import lock\n"
    "with lock.hold(sys.argv[1], 'nsjax train'):\n"
    "    print('held', flush=True); sys.stdin.read()\n"
)


def test_second_run_on_a_workdir_refuses_naming_the_first(tmp_path, capsys):
    workdir = tmp_path / "w"
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(workdir)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        for command in ("train", "eval"):
            rc, _, err = _run([command, "--config", SMOKE, "--workdir", workdir, "train.num_steps=1"], capsys)
            line = _one_error_line(err)
            assert rc == 2 and f"pid {holder.pid}" in line and "nsjax train" in line, line
    finally:
        holder.send_signal(signal.SIGKILL)  # a crash: the kernel releases the flock
        holder.wait()
    with lock.hold(workdir, "nsjax eval") as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()


def test_two_precomputes_into_one_out_refuse_the_second(tmp_path, capsys):
    from nsjax.data import store
    from tests.test_data import SMALL, _scenes

    store.convert(tmp_path / "a", _scenes(1), shapes=SMALL, source={"name": "a"}, progress=False)
    out = tmp_path / "dec"
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER.replace("nsjax train", "nsjax reason precompute"), str(out)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        rc, _, err = _run(["reason", "precompute", "--store", tmp_path / "a", "--out", out, "--no-progress"], capsys)
        line = _one_error_line(err)
        assert rc == 2 and f"--out {out} is in use by pid {holder.pid}" in line and "nsjax reason precompute" in line
        assert not (out / "decisions.npz").exists()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    rc, _, _ = _run(["reason", "precompute", "--store", tmp_path / "a", "--out", out, "--no-progress"], capsys)
    assert rc == 0 and (out / "decisions.npz").is_file()


# --- checkpoint fallback and resume ---------------------------------------------------------------------


def _largest_file(directory: pathlib.Path) -> pathlib.Path:
    return max((p for p in directory.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def test_damaged_newest_checkpoint_falls_back_to_the_previous(tmp_path, capsys):
    from nsjax.train import loop

    workdir = tmp_path / "w"
    c = config_lib.load_config(
        SMOKE,
        [
            f"inputs.data_dir={str(tmp_path / 'data')!r}",
            "train.num_steps=2",
            "train.log_every=1",
            "train.checkpoint_every=1",
        ],
    )
    loop.train(c, workdir, progress=False)
    assert checkpoint.saved_steps(workdir) == [1, 2]
    victim = _largest_file(workdir / "checkpoints" / "2")
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 3])  # truncated, as by a full disk
    capsys.readouterr()

    _, step = checkpoint.load_planner(c, workdir)  # what eval and explain restore
    err = capsys.readouterr().err
    assert step == 1
    assert str(workdir / "checkpoints" / "2") in err and "does not load" in err
    assert checkpoint.saved_steps(workdir) == [1, 2]  # eval only reads: the damaged one stays

    resumed = loop.train(c, workdir, progress=False)
    err = capsys.readouterr().err
    assert resumed.step == 2 and "using checkpoint" in err and "(step 1)" in err
    assert checkpoint.saved_steps(workdir) == [1, 2]  # step 2 written again
    assert len(list((workdir / checkpoint.DAMAGED_DIR).iterdir())) == 1  # the damaged one kept aside
    steps = [json.loads(line)["step"] for line in open(resumed.log)]
    assert steps == [1, 2]  # no repeated steps after the resume


# --- own files only -------------------------------------------------------------------------------------


def test_convert_removes_only_its_own_stale_units(tmp_path):
    from nsjax.data import store
    from tests.test_data import SMALL, _scenes

    out = tmp_path / "st"
    store.convert(out, _scenes(3), shapes=SMALL, source={"name": "test"}, scenes_per_shard=1, progress=False)
    assert (out / "part-00002.json").is_file()
    mine = {"part-00099.bak": "backup", "part-notes.txt": "notes", "part-00007.json": '{"mine": 1}'}
    for name, text in mine.items():
        (out / name).write_text(text)
    store.convert(
        out, _scenes(2), shapes=SMALL, source={"name": "test"}, scenes_per_shard=1, overwrite=True, progress=False
    )
    assert not (out / "part-00002.json").exists() and not (out / "part-00002.array_record").exists()
    assert {n: (out / n).read_text() for n in mine} == mine  # the user's files are untouched
    assert len(store.open_store(out)) == 24  # and the store is complete (2 scenes of 12 samples)


def test_failed_overwrite_leaves_the_old_store_complete(tmp_path, monkeypatch):
    import errno

    from nsjax.data import store
    from tests.test_data import SMALL, _scenes

    out = tmp_path / "st"
    store.convert(out, _scenes(2), shapes=SMALL, source={"name": "old"}, scenes_per_shard=1, progress=False)
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    real = store._write_unit
    calls = []

    def full_disk(o, u, *args, **kwargs):  # the disk fills up while the second unit is written
        calls.append(u)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(store._part(o, u, "array_record")))
        return real(o, u, *args, **kwargs)

    monkeypatch.setattr(store, "_write_unit", full_disk)
    with pytest.raises(OSError, match="No space left"):
        store.convert(
            out, _scenes(3), shapes=SMALL, source={"name": "new"}, scenes_per_shard=1, overwrite=True, progress=False
        )
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before  # not a byte of the old store changed
    assert len(store.open_store(out)) == 24
    monkeypatch.setattr(store, "_write_unit", real)  # space again: the rerun resumes beside it and swaps at the end
    manifest = store.convert(
        out, _scenes(3), shapes=SMALL, source={"name": "new"}, scenes_per_shard=1, overwrite=True, progress=False
    )
    assert manifest["source"]["name"] == "new" and len(store.open_store(out)) == 36
    assert sorted(p.name for p in tmp_path.iterdir()) == ["st"]  # no staging or old directory left behind


def test_convert_refuses_to_overwrite_a_directory_of_another_kind(tmp_path, capsys):
    from nsjax.data import store
    from nsjax.reasoning.precompute import precompute
    from tests.test_data import SMALL, _scenes

    store.convert(tmp_path / "a", _scenes(1), shapes=SMALL, source={"name": "a"}, progress=False)
    precompute(tmp_path / "a", tmp_path / "dec", config=rconfig.get_section(), progress=False)
    before = {f.name: f.read_bytes() for f in (tmp_path / "dec").iterdir() if f.is_file()}
    with pytest.raises(store.StoreError, match=r"dec is not a sample store"):
        store.convert(tmp_path / "dec", _scenes(1), shapes=SMALL, source={"name": "a"}, overwrite=True, progress=False)
    assert {f.name: f.read_bytes() for f in (tmp_path / "dec").iterdir() if f.is_file()} == before


def test_decisions_of_another_store_are_refused_even_when_tokens_coincide(tmp_path, capsys):
    from nsjax.data import store
    from nsjax.reasoning.precompute import precompute
    from tests.test_data import SMALL, _scenes

    # two stores of the same scenes (so the same sample tokens) from different settings
    store.convert(tmp_path / "a", _scenes(1), shapes=SMALL, source={"name": "a"}, progress=False)
    store.convert(tmp_path / "b", _scenes(1), shapes=SMALL, source={"name": "b"}, progress=False)
    assert list(store.open_store(tmp_path / "a").tokens) == list(store.open_store(tmp_path / "b").tokens)
    precompute(tmp_path / "a", tmp_path / "dec", config=rconfig.get_section(), progress=False)
    rc, _, err = _run(["reason", "score", "--store", tmp_path / "b", "--decisions", tmp_path / "dec"], capsys)
    line = _one_error_line(err)
    assert rc == 2 and "decided on another store" in line and str(tmp_path / "a") in line
    rc, out, _ = _run(["reason", "score", "--store", tmp_path / "a", "--decisions", tmp_path / "dec"], capsys)
    assert rc == 0 and (tmp_path / "dec" / "score.json").is_file()


def test_training_inputs_decide_again_on_a_store_written_anew(tmp_path):
    """A workdir's dataset written again (a new generator format, say) leaves decisions of the old store
    beside the new one: the inputs replace them rather than stopping at "decided on another store"."""
    from nsjax.data import decisions as dstore
    from nsjax.data import store
    from nsjax.reasoning.precompute import precompute
    from nsjax.workdir import inputs
    from tests.test_data import SMALL, _scenes

    config = config_lib.load_config(str(REPO_ROOT / "experiments" / "default.py"))
    store.convert(tmp_path / "s", _scenes(1), shapes=SMALL, source={"name": "old"}, progress=False)
    precompute(tmp_path / "s", tmp_path / "dec", config=config.reasoning, progress=False)
    assert dstore.decided_on(tmp_path / "dec", store.open_store(tmp_path / "s"))
    store.convert(tmp_path / "s", _scenes(1), shapes=SMALL, source={"name": "new"}, overwrite=True, progress=False)
    new = store.open_store(tmp_path / "s")
    assert not dstore.decided_on(tmp_path / "dec", new)  # the old decisions, another store's
    assert inputs._decisions(config, tmp_path / "s", tmp_path / "dec", progress=False) == tmp_path / "dec"
    dstore.check_decided_on(tmp_path / "dec", new)  # decided again, on the new store
    assert not dstore.decided_on(tmp_path / "absent", new)


def test_precompute_refuses_to_replace_other_decisions(tmp_path, capsys):
    from nsjax.data import store
    from nsjax.reasoning.precompute import PrecomputeError, precompute
    from tests.test_data import SMALL, _scenes

    cfg = rconfig.get_section()
    a = store.convert(tmp_path / "a", _scenes(1), shapes=SMALL, source={"name": "a"}, progress=False)
    b = store.convert(tmp_path / "b", _scenes(2), shapes=SMALL, source={"name": "b"}, progress=False)
    assert a and b
    out = tmp_path / "dec"
    precompute(tmp_path / "a", out, config=cfg, progress=False)
    before = (out / "decisions.npz").read_bytes()
    with pytest.raises(PrecomputeError, match="holds other decisions.*--overwrite"):
        precompute(tmp_path / "b", out, config=cfg, progress=False)
    assert (out / "decisions.npz").read_bytes() == before
    assert precompute(tmp_path / "a", out, config=cfg, progress=False)["count"] == 12  # the same decisions: fine
    assert precompute(tmp_path / "b", out, config=cfg, progress=False, overwrite=True)["count"] == 24
    rc, _, err = _run(
        ["reason", "precompute", "--store", tmp_path / "a", "--out", tmp_path / "b", "--no-progress"], capsys
    )
    assert rc == 2 and "is a sample store" in _one_error_line(err)
    assert len(store.open_store(tmp_path / "b")) == 24


# --- LLM extractor time per frame -----------------------------------------------------------------------


class _SlowModel:
    """Stands in for a loaded llama_cpp.Llama that takes `seconds` to answer (a small model under load took 380 s)."""

    def __init__(self, seconds):
        self.seconds = seconds

    def create_chat_completion(self, **_):
        time.sleep(self.seconds)
        return {"choices": [{"message": {"content": "no rules"}}]}


def test_llamacpp_frame_times_out_and_falls_back(monkeypatch):
    pytest.importorskip("llama_cpp", reason="the llamacpp extractor needs llama-cpp-python (the llm extra)")
    from nsjax.reasoning.api import extract_with_fallback
    from nsjax.reasoning.extractors import llamacpp
    from nsjax.reasoning.extractors.base import Extraction

    class Fixed:
        name = "fixed"

        def extract(self, scene, facts):
            return Extraction(rules=["suggestion(yield, zero, safety)."], source="fixed")

    model = _SlowModel(1.5)
    monkeypatch.setattr(llamacpp.LlamaCppExtractor, "llm", lambda self: model)
    ex = llamacpp.LlamaCppExtractor(model_path=__file__, timeout_s=0.3)  # the model is never loaded
    t0 = time.perf_counter()
    out = extract_with_fallback(ex, Fixed(), SCENE, "ego_speed(8).")
    first = time.perf_counter() - t0
    assert out.source == "fixed" and "timeout after 0.3 s (reasoning.llm.llamacpp.timeout_s)" in out.fallback
    assert out.meta["failed_source"].startswith("llamacpp:")
    out = extract_with_fallback(ex, Fixed(), SCENE, "ego_speed(8).")  # the abandoned generation still holds the model
    assert out.source == "fixed" and "busy" in out.fallback
    assert first < model.seconds  # returned before the generation would have ended
    model.seconds = 0.0
    time.sleep(1.6)  # the abandoned generation has ended and released the model
    out = ex.extract(SCENE, "ego_speed(8).")
    assert "timeout" not in (out.fallback or "") and "busy" not in (out.fallback or "")


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage"])
def test_damaged_array_record_shard_is_one_line_naming_it(tmp_path, capsys, damage):
    from nsjax.data import store
    from tests.test_data import SMALL, _scenes

    out = tmp_path / "st"
    store.convert(out, _scenes(2), shapes=SMALL, source={"name": "test"}, scenes_per_shard=1, progress=False)
    shard = out / "part-00001.array_record"
    data = shard.read_bytes()
    shard.write_bytes({"truncated": data[: len(data) // 2], "empty": b"", "garbage": b"x" * len(data)}[damage])
    rc, _, err = _run(["reason", "precompute", "--store", out, "--out", tmp_path / "dec", "--no-progress"], capsys)
    assert rc == 2 and f"{shard}: damaged shard" in _one_error_line(err)


def test_out_that_is_a_file_is_one_line_for_convert_and_precompute(tmp_path, capsys):
    target = tmp_path / "taken.txt"
    target.write_text("mine")
    rc, _, err = _run(
        [
            "data",
            "convert",
            "--source",
            "synthetic",
            "--num-scenes",
            "1",
            "--seconds",
            "8",
            "--dataroot",
            tmp_path / "raw",
            "--out",
            target,
            "--no-progress",
        ],
        capsys,
    )
    assert rc == 2 and str(target) in _one_error_line(err)
    rc, _, err = _run(["reason", "precompute", "--store", tmp_path / "none", "--out", target], capsys)
    assert rc == 2 and str(target) in _one_error_line(err)
    assert target.read_text() == "mine"


# Run as root, a fresh interpreter gives up root's powers to write and search past file modes
# (CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH) from its bounding set, then execs the command, which so meets
# file modes as any user does. (Done in a fresh process, not between fork and exec of this multithreaded one.)
_AS_PLAIN_USER = """
import ctypes, os, sys
libc = ctypes.CDLL(None, use_errno=True)
for cap in (1, 2):
    if libc.prctl(24, cap, 0, 0, 0):  # PR_CAPBSET_DROP
        sys.exit(97)
os.execv(sys.executable, [sys.executable, *sys.argv[1:]])
"""


def _run_as_plain_user(argv):
    """`nsjax ARGV` in a child that file modes bind: root writes into a read-only directory, so the refusal
    under test would not happen in this process."""
    wrap = ["-c", _AS_PLAIN_USER] if os.geteuid() == 0 else []
    proc = subprocess.run(
        [sys.executable, *wrap, "-m", "nsjax.cli", *map(str, argv)],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        timeout=300,
    )
    if proc.returncode == 97:
        pytest.fail("could not drop CAP_DAC_OVERRIDE from the child's bounding set (PR_CAPBSET_DROP refused)")
    return proc.returncode, proc.stdout, proc.stderr


def test_read_only_workdir_fails_at_once(tmp_path):
    workdir = tmp_path / "w"
    workdir.mkdir()
    workdir.chmod(0o555)
    try:
        rc, _, err = _run_as_plain_user(["eval", "--config", SMOKE, "--workdir", workdir])
        assert rc == 2 and str(workdir) in _one_error_line(err) and "lock file" in err
        assert not list(workdir.iterdir())
    finally:
        workdir.chmod(0o755)


def test_malformed_scenarionet_contents_are_one_line(tmp_path, capsys):
    import pickle

    import numpy as np

    short = {
        "tracks": {
            "ego": {
                "type": "VEHICLE",
                "state": {
                    "position": np.zeros((2, 3)),
                    "heading": np.zeros(2),
                    "velocity": np.zeros((2, 2)),
                    "valid": np.ones(2),
                },
            }
        },
        "metadata": {"sdc_id": "ego"},
        "length": 10,
        "map_features": {},
    }  # 10 steps claimed, 2 given
    path = tmp_path / "sn" / "scene-0001.pkl"
    path.parent.mkdir()
    path.write_bytes(pickle.dumps(short))
    rc, _, err = _run(
        [
            "data",
            "convert",
            "--source",
            "scenarionet",
            "--input",
            path.parent,
            "--out",
            tmp_path / "st",
            "--no-progress",
        ],
        capsys,
    )
    line = _one_error_line(err)
    assert rc == 2 and "scene-0001" in line and "malformed contents (IndexError" in line


@pytest.mark.parametrize(
    "contents, expected",
    [
        ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
        (json.dumps({"scenes": {"boston": [1, 2]}}), "scenes['boston'] must be a list of scene objects"),
        (
            json.dumps(
                {
                    "scenes": {
                        "boston": [
                            {
                                "scene_token": "t",
                                "scene_name": "scene-1",
                                "timestamps": [0, 1],
                                "trajectory": [[0, "a"], [1, 2]],
                            }
                        ]
                    }
                }
            ),
            "malformed contents (ValueError",
        ),
    ],
)
def test_malformed_ego_trajectories_are_one_line(tmp_path, capsys, contents, expected):
    path = tmp_path / "ego.json"
    path.write_text(contents)
    rc, _, err = _run(
        ["data", "convert", "--source", "ego-trajectories", "--input", path, "--out", tmp_path / "st", "--no-progress"],
        capsys,
    )
    assert rc == 2 and expected in _one_error_line(err) and path.name in err
