"""Vocabulary, config loading and the command line."""

import ast
import functools
import gc
import subprocess
import sys

import numpy as np
import pytest

from nsjax import cli, config as config_lib, configs, types, vocab
from tests import python_source
from tests.conftest import REPO_ROOT


def test_vocabulary_codes_follow_design_order():
    assert vocab.ACTIONS[0] == "keep_lane" and vocab.ACTIONS[-1] == "emergency_stop" and vocab.NUM_ACTIONS == 9
    assert vocab.SPEEDS == ("current", "zero", "creep", "slow", "normal", "fast")
    assert vocab.COMMANDS == ("left", "right", "straight")
    assert vocab.RULE_TYPES == ("emergency", "safety", "legal", "efficiency", "comfort")
    assert vocab.code("action", "yield") == 7
    assert vocab.name("speed", 3) == "slow"
    with pytest.raises(ValueError, match="unknown action 'fly'"):
        vocab.code("action", "fly")
    with pytest.raises(ValueError, match="out of range"):
        vocab.name("command", 3)


def test_command_rule_thresholds():
    y = np.array([2.0, 1.99, -2.0, -1.99, 0.0, 7.5])
    np.testing.assert_array_equal(vocab.command_from_lateral_offset(y), [0, 2, 1, 2, 2, 0])


def test_config_overrides_are_typo_safe(tmp_path):
    path = REPO_ROOT / "experiments" / "default.py"
    c = config_lib.load_config(path, ["model.kbm_substeps=3", "model.a_max=5", "seed=3"])
    assert c.model.kbm_substeps == 3 and c.model.a_max == 5.0 and isinstance(c.model.a_max, float) and c.seed == 3
    with pytest.raises(config_lib.ConfigError, match="unknown key 'model.a_maxx'"):
        config_lib.load_config(path, ["model.a_maxx=5"])
    with pytest.raises(config_lib.ConfigError, match="expects int"):
        config_lib.load_config(path, ["model.kbm_substeps=two"])
    with pytest.raises(config_lib.ConfigError, match="not of the form"):
        config_lib.load_config(path, ["seed"])
    with pytest.raises(config_lib.ConfigError, match="config file not found"):
        config_lib.load_config(tmp_path / "nope.py")
    bad = tmp_path / "bad.py"
    bad.write_text("x = 1\n")
    with pytest.raises(config_lib.ConfigError, match="defines no get_config"):
        config_lib.load_config(bad)


def test_default_config_has_every_section():
    c = configs.default()
    for key in configs.SECTIONS:
        assert key in c


@pytest.mark.parametrize("key, owner", sorted(configs.SHARED.items()))
def test_a_shared_quantity_has_one_owner(key, owner):
    """Overriding either name of a shared quantity sets both (they are one FieldReference)."""
    path = REPO_ROOT / "experiments" / "default.py"
    leaf = lambda c, dotted: functools.reduce(lambda node, part: node[part], dotted.split("."), c)  # noqa: E731
    c = config_lib.load_config(path)
    assert leaf(c, key) == leaf(c, owner)
    for name, value in ((key, 7), (owner, 9)):
        if isinstance(leaf(c, owner), float):
            value = value / 4
        c = config_lib.load_config(path, [f"{name}={value}"])
        assert leaf(c, key) == leaf(c, owner) == value, name


def test_the_time_grid_is_declared_once():
    """No module declares its own keyframe interval: each takes vocab.KEYFRAME_DT (or data.dt)."""
    found = []
    for path in sorted((REPO_ROOT / "nsjax").rglob("*.py")):
        for node in ast.walk(python_source.parse(path)):
            if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant) and node.value.value == 0.5:
                names = [t.id for t in node.targets if isinstance(t, ast.Name)]
                if any("DT" in n.upper() for n in names):
                    found.append(f"{path.relative_to(REPO_ROOT)}:{node.lineno} {names}")
    assert len(found) == 1 and found[0].startswith("nsjax/vocab.py:") and "KEYFRAME_DT" in found[0], found


def test_cli_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "nsjax.cli", "--help"], capture_output=True, text=True, cwd=REPO_ROOT)
    assert out.returncode == 0, out.stderr
    for name in cli._available():
        assert name in out.stdout


def test_types_validate_names_the_bad_field():
    traj = types.Trajectory(xy=np.zeros((6, 2)), yaw=np.zeros(5), valid=np.ones(6, bool), time=np.zeros(6))
    with pytest.raises(ValueError, match="Trajectory: yaw shape"):
        traj.validate()
    boxes = types.Boxes.from_array(np.arange(10.0).reshape(2, 5), np.ones(2, bool))
    np.testing.assert_array_equal(boxes.as_array(), np.arange(10.0).reshape(2, 5))


def test_a_config_file_takes_an_argument_after_a_colon(tmp_path):
    """`file.py:key=value,...` calls get_config(arg); the ablation variants are one such file."""
    spec = REPO_ROOT / "experiments" / "ablation_config.py"
    c = config_lib.load_config(f"{spec}:variant=baseline,budget=tiny", ["seed=2"])
    assert (c.model.use_kbm, c.model.use_asp, c.model.d_model, c.train.num_steps, c.seed) == (False, False, 16, 2, 2)
    for name, want in (("baseline", (False, False)), ("kbm_only", (True, False)), ("kbm_asp", (True, True))):
        short = config_lib.load_config(REPO_ROOT / "experiments" / f"{name}.py")
        assert (short.model.use_kbm, short.model.use_asp) == want and short.model.d_model == 128  # the default budget
    a = config_lib.parse_arg("n=3, name=7", n=1, name="x", scale=0.5)
    assert (a.n, a.name, a.scale) == (3, "7", 0.5)  # typed like the defaults; a string stays the text given
    with pytest.raises(config_lib.ConfigError, match=r"ablation_config.py:variant=kbmm: variant='kbmm'"):
        config_lib.load_config(f"{spec}:variant=kbmm")
    with pytest.raises(config_lib.ConfigError, match="unknown key 'varian'"):
        config_lib.load_config(f"{spec}:varian=kbm")
    with pytest.raises(config_lib.ConfigError, match="n expects int"):
        config_lib.parse_arg("n=two", n=1)
    with pytest.raises(config_lib.ConfigError, match="config file not found"):
        config_lib.load_config(f"{tmp_path / 'nope.py'}:variant=kbm")


class _ParsesWhenFinalised:
    """Cyclic garbage whose finaliser parses Python, as asyncio's report of an unretrieved task does on 3.11."""

    parsed = 0

    def __init__(self):
        self.cycle = self

    def __del__(self):
        ast.parse("x = (1 +\n     2)")
        type(self).parsed += 1


def test_source_parse_holds_collections_that_would_reenter_the_parser():
    """Parsing with the collector paused: a collection that re-enters the parser waits until the parse is done."""
    path = REPO_ROOT / "nsjax" / "train" / "loop.py"
    expected = ast.dump(ast.parse(path.read_text()))
    gc.collect()
    thresholds = gc.get_threshold()
    _ParsesWhenFinalised.parsed = 0
    gc.set_threshold(50)  # a collection every few dozen allocations: several would fall inside the parse
    gc.disable()  # the garbage waits for the parse
    try:
        for _ in range(200):
            _ParsesWhenFinalised()
        gc.enable()
        tree = python_source.parse(path)
        assert _ParsesWhenFinalised.parsed == 0 and gc.isenabled()
    finally:
        gc.enable()
        gc.set_threshold(*thresholds)
    gc.collect()
    assert ast.dump(tree) == expected
    assert _ParsesWhenFinalised.parsed == 200
