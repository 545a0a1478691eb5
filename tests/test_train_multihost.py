"""Multi-process training on loopback: 2 processes x 1 device train exactly as 1 process x 2 devices,
the checkpoint evaluates the same in a single process, and a lost peer ends the run with one line."""

import json
import os
import re
import subprocess
import sys
import time

import ml_collections
import numpy as np
import pytest

from nsjax.train import distributed, launch
from tests.conftest import REPO_ROOT

SMOKE = REPO_ROOT / "experiments" / "smoke.py"
CPU = dict(os.environ, JAX_PLATFORMS="cpu")
CPU.pop("XLA_FLAGS", None)


def _train_cmd(workdir, data_dir, *extra):
    return [
        "--config",
        str(SMOKE),
        "--workdir",
        str(workdir),
        f"inputs.data_dir={str(data_dir)!r}",
        "train.log_every=1",
        *extra,
    ]


def _losses(workdir):
    rows = [json.loads(line) for line in (workdir / "logs" / "metrics.jsonl").read_text().splitlines()]
    return [r["step"] for r in rows], [r["loss"] for r in rows], rows


def _error_lines(stderr: str) -> list[str]:
    # the progress bar redraws with carriage returns and no newline: an error may follow its text directly
    return re.findall(r"nsjax train: error: [^\r\n]*", stderr)


def _nsjax(args, env, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "nsjax.cli", *args],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        env=env,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("multihost")
    data = root / "data"
    one = _nsjax(
        ["train", *_train_cmd(root / "one", data)], dict(CPU, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    )
    assert one.returncode == 0, one.stderr[-3000:]
    codes = launch.launch(_train_cmd(root / "two", data), 2, environ=CPU)
    assert codes == [0, 0]
    return root


def test_two_processes_train_exactly_as_one_process_with_two_devices(runs):
    steps_one, loss_one, rows_one = _losses(runs / "one")
    steps_two, loss_two, rows_two = _losses(runs / "two")
    assert steps_one == steps_two == list(range(1, 21))  # process 0 alone writes the log: no step twice
    np.testing.assert_allclose(loss_two, loss_one, rtol=1e-4, atol=1e-5)
    for key in ("norm/grad", "norm/param"):
        np.testing.assert_allclose([r[key] for r in rows_two], [r[key] for r in rows_one], rtol=1e-4, err_msg=key)
    one = json.loads((runs / "one" / "eval" / "metrics.json").read_text())
    two = json.loads((runs / "two" / "eval" / "metrics.json").read_text())
    assert two["provenance"]["checkpoint_step"] == one["provenance"]["checkpoint_step"] == 20
    np.testing.assert_allclose(two["l2_avg"], one["l2_avg"], rtol=1e-4)
    assert (
        sorted(p.name for p in (runs / "two" / "tensorboard").iterdir()).__len__() == 1
    )  # one event file: process 0's


def test_two_process_checkpoint_evaluates_the_same_in_one_process(runs):
    two = json.loads((runs / "two" / "eval" / "metrics.json").read_text())
    proc = _nsjax(["eval", "--config", str(SMOKE), "--workdir", str(runs / "two"),
                   f"inputs.data_dir={str(runs / 'data')!r}"], CPU)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    again = json.loads((runs / "two" / "eval" / "metrics.json").read_text())
    assert again["provenance"]["checkpoint_step"] == 20
    for key in ("l2_1s", "l2_avg", "col_avg", "tpc_avg"):
        np.testing.assert_allclose(again[key], two[key], rtol=1e-5, atol=1e-7, err_msg=key)


def test_a_peer_that_dies_ends_the_other_with_one_line(runs, tmp_path):
    env = {
        pid: dict(
            CPU,
            NSJAX_COORDINATOR_ADDRESS=f"127.0.0.1:{launch.free_port()}",
            NSJAX_NUM_PROCESSES="2",
            NSJAX_PROCESS_ID=str(pid),
        )
        for pid in (0, 1)
    }
    env[1]["NSJAX_COORDINATOR_ADDRESS"] = env[0]["NSJAX_COORDINATOR_ADDRESS"]
    args = ["train", *_train_cmd(tmp_path, runs / "data", "train.num_steps=400", "train.peer_timeout_s=10")]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "nsjax.cli", *args],
            env=env[pid],
            cwd=REPO_ROOT,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for pid in (0, 1)
    ]
    log = tmp_path / "logs" / "metrics.jsonl"
    deadline = time.monotonic() + 400
    while not (log.is_file() and len(log.read_text().splitlines()) >= 2):
        assert time.monotonic() < deadline and procs[0].poll() is None, "training did not start"
        time.sleep(0.2)
    procs[1].kill()
    killed = time.monotonic()
    _, err = procs[0].communicate(timeout=120)
    assert procs[0].returncode == 1
    assert time.monotonic() - killed < 60
    errors = _error_lines(err)
    assert len(errors) == 1 and "process 1 stopped during step" in errors[0], err[-2000:]
    assert "restart all processes" in errors[0]


def test_a_peer_that_never_joins_ends_the_run(tmp_path):
    env = dict(
        CPU, NSJAX_COORDINATOR_ADDRESS=f"127.0.0.1:{launch.free_port()}", NSJAX_NUM_PROCESSES="2", NSJAX_PROCESS_ID="0"
    )
    t0 = time.monotonic()
    proc = _nsjax(["train", *_train_cmd(tmp_path, tmp_path / "data", "train.peer_timeout_s=3")], env, timeout=120)
    assert proc.returncode == 1 and time.monotonic() - t0 < 90
    errors = _error_lines(proc.stderr)
    assert (
        len(errors) == 1
        and "process 0: the other 1 process(es) did not join" in errors[0]
        and "within 3 s" in errors[0]
    ), proc.stderr[-2000:]
    assert not (tmp_path / "data").exists()  # failed before any data work


def _train_section(**kw):
    t = ml_collections.ConfigDict(
        {"coordinator_address": "", "num_processes": 1, "process_id": 0, "peer_timeout_s": 60}
    )
    t.update(kw)
    return ml_collections.ConfigDict({"train": t})


def test_settings_come_from_the_config_else_the_environment():
    env = {"NSJAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "NSJAX_NUM_PROCESSES": "4", "NSJAX_PROCESS_ID": "3"}
    assert distributed.settings(_train_section(), env) == distributed.Settings("10.0.0.1:1234", 4, 3, 60)
    assert distributed.settings(_train_section(), {}) == distributed.Settings("", 1, 0, 60)
    cfg = _train_section(coordinator_address="h:1", num_processes=2, process_id=1)
    assert distributed.settings(cfg, env) == distributed.Settings("h:1", 2, 1, 60)  # the config wins, as a whole
    with pytest.raises(ValueError, match=r"process_id=2 must lie in \[0, train.num_processes=2\)"):
        distributed.settings(_train_section(coordinator_address="h:1", num_processes=2, process_id=2), {})
    with pytest.raises(ValueError, match="NSJAX_NUM_PROCESSES='two' is not an integer"):
        distributed.settings(_train_section(), {"NSJAX_NUM_PROCESSES": "two"})
