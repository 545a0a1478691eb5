"""nsjax.runtime: every host-tuning knob is "auto" (on for the CPU backend, off on GPU/TPU), "on" or "off", and a
key or value the section does not know fails naming it."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from nsjax import cli, config as config_lib, configs
from nsjax.config import ConfigError
from nsjax.runtime import config as runtime_config, host_memory, tuning
from nsjax.train import loop
from nsjax.workdir.config import check_config


@pytest.mark.parametrize(
    "backend, on", [("cpu", True), ("gpu", False), ("cuda", False), ("rocm", False), ("tpu", False)]
)
def test_auto_is_on_for_the_cpu_and_off_on_accelerators(backend, on):
    assert runtime_config.resolve("auto", backend) is on


@pytest.mark.parametrize("backend", ["cpu", "gpu", "tpu"])
def test_on_and_off_override_the_backend(backend):
    assert runtime_config.resolve("on", backend) is True
    assert runtime_config.resolve("off", backend) is False


def test_every_knob_defaults_to_auto_and_is_a_field_of_the_decision():
    assert dict(runtime_config.get_section()) == dict.fromkeys(runtime_config.KNOBS, "auto")
    assert [f.name for f in dataclasses.fields(tuning.Tuning)] == list(runtime_config.KNOBS)
    assert configs.default().runtime.to_dict() == runtime_config.get_section().to_dict()


def test_the_decision_on_cpu_is_the_tuned_one_and_on_gpu_xla_and_grain_defaults():
    cpu, gpu = tuning.decide(None, "cpu"), tuning.decide(None, "gpu")
    assert all(dataclasses.asdict(cpu).values()) and not any(dataclasses.asdict(gpu).values())
    assert cpu.init_compiler_options() == tuning.INIT_LEVEL_1 and gpu.init_compiler_options() is None
    assert cpu.read_options() == tuning.SMALL_READ_AHEAD and gpu.read_options() == {}
    assert cpu.background_niceness() == tuning.BACKGROUND_NICENESS and gpu.background_niceness() == 0
    assert gpu.step_compiler_options() is None


def test_a_command_line_override_turns_one_knob_off_and_leaves_the_others():
    config = config_lib.apply_overrides(configs.default(), ["runtime.compile_ahead=off", "runtime.small_read_ahead=on"])
    on_cpu, on_gpu = tuning.decide(config.runtime, "cpu"), tuning.decide(config.runtime, "gpu")
    assert not on_cpu.compile_ahead and on_cpu.sequential_scheduler
    assert on_gpu.small_read_ahead and not on_gpu.sequential_scheduler


def test_an_unknown_runtime_key_fails_naming_it():
    with pytest.raises(ConfigError, match=r"unknown key 'runtime.hugepages'.*huge_pages"):
        config_lib.apply_overrides(configs.default(), ["runtime.hugepages=off"])
    config = configs.default()
    config.runtime.compile_ahaed = "off"  # a config file's typo: the section is not locked while it is written
    with pytest.raises(ConfigError, match=r"runtime.compile_ahaed: unknown key \(known: huge_pages, "):
        check_config(config)
    with pytest.raises(ConfigError, match="runtime.compile_ahaed: unknown key"):
        tuning.decide(config.runtime, "cpu")


def test_a_setting_other_than_auto_on_off_fails_naming_the_key():
    config = config_lib.apply_overrides(configs.default(), ["runtime.huge_pages=yes"])
    with pytest.raises(ConfigError, match=r"runtime.huge_pages='yes': expected one of auto, on, off"):
        check_config(config)
    with pytest.raises(ConfigError, match="runtime.huge_pages expects str, got bool"):
        config_lib.apply_overrides(configs.default(), ["runtime.huge_pages=True"])  # a bool, not a setting


@pytest.mark.parametrize(
    "environ, plugins, backend",
    [
        ({}, [], "cpu"),
        ({"JAX_PLATFORMS": "cpu"}, ["xla_cuda12"], "cpu"),  # JAX_PLATFORMS wins over what is installed
        ({"JAX_PLATFORMS": "cuda,cpu"}, [], "cuda"),
        ({}, ["xla_cuda12"], "gpu"),
        ({}, ["xla_rocm"], "gpu"),
        ({}, ["libtpu"], "tpu"),
    ],
)
def test_huge_pages_read_the_backend_before_jax_starts(environ, plugins, backend):
    assert host_memory.backend_before_start(environ, plugins) == backend


@pytest.mark.parametrize(
    "argv, setting",
    [
        (["train", "--config", "c.py", "train.num_steps=2"], "auto"),
        (["train", "runtime.huge_pages=off"], "off"),
        (["train", "--config.runtime.huge_pages=on"], "on"),
        (["train", "runtime.huge_pages=maybe"], "auto"),  # not a setting: the config check names it later
    ],
)
def test_the_cli_reads_huge_pages_from_the_command_line(argv, setting):
    assert cli.huge_pages_setting(argv) == setting


def test_huge_pages_set_in_a_config_file_fail_at_the_cli_as_too_late():
    config = configs.default()
    config.runtime.huge_pages = "off"  # as a config file would set it, the command line saying nothing
    with pytest.raises(ConfigError, match=r"runtime.huge_pages='off' in the config file comes too late"):
        cli.check_huge_pages(config, argparse.Namespace(huge_pages="auto"))
    cli.check_huge_pages(config, argparse.Namespace(huge_pages="off"))  # given on the command line: consistent


def test_huge_pages_off_leave_the_environment_and_say_so(monkeypatch):
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    monkeypatch.delenv(host_memory.OPT_OUT_ENV, raising=False)
    assert not host_memory.wanted("off") and host_memory.wanted("on")
    assert host_memory.status("off") == "host memory: glibc's default pages (runtime.huge_pages=off on this backend)"


def test_compiling_in_turn_runs_each_task_when_submitted():
    """`runtime.compile_ahead` off: the compiles run on the calling thread, their errors raised where asked for."""
    in_turn = loop._InTurn()
    assert in_turn.submit(lambda: 3).result() == 3
    failed = in_turn.submit(lambda: 1 / 0)
    assert failed.done()
    with pytest.raises(ZeroDivisionError):
        failed.result()
