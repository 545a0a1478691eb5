"""The package layers import downward only, and only at module level.

Layers, bottom to top (README's layout table):
    vocab, types, errors, io -> config, configs -> runtime -> kbm -> metrics -> data -> reasoning
    -> model, losses, optim -> workdir -> train -> viz -> evaluate -> sim -> report -> cli
A module may import its own package and any lower layer. `workdir` (inputs, checkpoints and the planner
restored from them, the lock) sits below `train`, so the parts that only read a workdir (`WORKDIR_READERS`)
import nothing of training although the table would let them. viz draws the
datatypes (it takes an explanation's text as an argument), so evaluate's
explanations draw through it; `configs` assembles the sections by name at run
time (importlib), which this check does not follow. Function-level
imports of nsjax modules hide cycles from this check, so they are allowed in
the CLI only (it imports the part it drives when the subcommand runs, which
keeps `nsjax --help` instant).
"""

from __future__ import annotations

import ast
import pathlib

import pytest

from tests import python_source
from tests.conftest import REPO_ROOT

PACKAGE = REPO_ROOT / "nsjax"
LAYERS = [
    {"vocab", "types", "errors", "io"},
    {"config", "configs"},
    {"runtime"},
    {"kbm"},
    {"metrics"},
    {"data"},
    {"reasoning"},
    {"model", "losses", "optim"},
    {"workdir"},
    {"train"},
    {"viz"},
    {"evaluate"},
    {"sim"},
    {"report"},
    {"cli"},
]
RANK = {part: rank for rank, parts in enumerate(LAYERS) for part in parts}
# Parts above train that restore a planner from a workdir (`nsjax.workdir.checkpoint`) and must not import train.
WORKDIR_READERS = {"evaluate", "sim", "report"}


def _part(module: str) -> str:
    """`nsjax.data.store` -> "data"; `nsjax` itself -> "" (the package root imports nothing of ours)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imports(path: pathlib.Path):
    """(line, imported nsjax module, at module level?) for every nsjax import in `path`."""
    tree = python_source.parse(path)
    package = ".".join(path.relative_to(REPO_ROOT).with_suffix("").parts[:-1])
    in_function = set()
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            in_function.update(id(n) for n in ast.walk(fn) if n is not fn)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            # `from nsjax import model` imports the module nsjax.model: resolve the names at the root
            modules = [f"{base}.{a.name}" for a in node.names] if base == "nsjax" else [base]
        else:
            continue
        for module in modules:
            if module == "nsjax" or module.startswith("nsjax."):
                yield node.lineno, module, id(node) not in in_function


def _sources():
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def test_the_layer_table_names_every_part_of_the_package():
    parts = {p.stem if p.parent == PACKAGE else p.relative_to(PACKAGE).parts[0] for p in _sources()} - {"__init__"}
    assert parts == set(RANK), (
        f"parts without a layer: {sorted(parts - set(RANK))}; layers naming nothing: {sorted(set(RANK) - parts)}"
    )


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(REPO_ROOT)))
def test_imports_go_downward_and_live_at_module_level(path):
    own = _part(".".join(path.relative_to(REPO_ROOT).with_suffix("").parts))
    where = path.relative_to(REPO_ROOT)
    upward, local = [], []
    for line, module, top in _imports(path):
        target = _part(module)
        if not target:
            continue
        if target != own and RANK[target] >= RANK.get(own, -1):
            upward.append(
                f"{where}:{line} imports {module} ({own} is layer {RANK.get(own)}, {target} is {RANK[target]})"
            )
        if own in WORKDIR_READERS and target == "train":
            upward.append(f"{where}:{line} imports {module} ({own} reads a workdir: nsjax.workdir, not nsjax.train)")
        if not top and own != "cli":
            local.append(f"{where}:{line} imports {module} inside a function")
    assert not upward, "imports that go up or across the layers: " + "; ".join(upward)
    assert not local, "function-level imports of nsjax modules (allowed in nsjax/cli only): " + "; ".join(local)


def test_the_check_sees_an_upward_and_a_hidden_import(tmp_path, monkeypatch):
    """The check can fail: a data module importing train, once at the top and once inside a function."""
    fake = PACKAGE / "data" / "_architecture_probe.py"
    source = "from nsjax.train import loop\n\ndef f():\n    from nsjax.evaluate import run\n    return run\n"
    monkeypatch.setattr(
        pathlib.Path, "read_text", lambda self, *a, **k: source if self == fake else _read(self, *a, **k)
    )
    found = list(_imports(fake))
    assert [(line, module, top) for line, module, top in found] == [
        (1, "nsjax.train", True),
        (4, "nsjax.evaluate", False),
    ]
    with pytest.raises(AssertionError, match="imports that go up"):
        test_imports_go_downward_and_live_at_module_level(fake)


def test_the_check_sees_a_workdir_reader_importing_train(monkeypatch):
    """An evaluate module importing train goes down the table, yet fails: evaluation restores through the workdir."""
    fake = PACKAGE / "evaluate" / "_architecture_probe.py"
    source = "from nsjax.workdir import checkpoint\nfrom nsjax.train import loop\n"
    monkeypatch.setattr(
        pathlib.Path, "read_text", lambda self, *a, **k: source if self == fake else _read(self, *a, **k)
    )
    with pytest.raises(AssertionError, match=r"_architecture_probe.py:2 imports nsjax.train .*reads a workdir"):
        test_imports_go_downward_and_live_at_module_level(fake)


_read = pathlib.Path.read_text


def test_no_test_skips_on_the_project_itself():
    """`importorskip` of an nsjax module would turn a broken import into a quiet skip."""
    found = []
    for path in sorted((REPO_ROOT / "tests").glob("*.py")):
        for node in ast.walk(python_source.parse(path)):
            if (
                isinstance(node, ast.Call)
                and getattr(node.func, "attr", None) == "importorskip"
                and node.args
                and isinstance(node.args[0], ast.Constant)
                and str(node.args[0].value).startswith("nsjax")
            ):
                found.append(f"{path.name}:{node.lineno}")
    assert not found, f"importorskip on nsjax modules: {found}"
