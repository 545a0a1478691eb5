"""Every config leaf is read by something: a key nothing reads is an override that silently does nothing.

The smoke experiment is trained and evaluated in-process with every
ConfigDict read recorded (by the key set of the section it was read from, so
copies of a section count). Leaves that only another mode reads (another data
source, the LLM extractors, the explanation figure, a CLI default) are listed
with the module that reads them, and that module must name them.
"""

from __future__ import annotations

import ast
import pathlib

import pytest
from ml_collections.config_dict import config_dict as cd

from nsjax import config as config_lib
from nsjax.evaluate import run as run_lib
from nsjax.train import loop
from tests import python_source
from tests.conftest import REPO_ROOT

# leaf (or section prefix) -> the module that reads it in the mode the smoke run does not exercise
OTHER_MODES = {
    "data.dataroot": "nsjax/data/convert.py",  # the nuscenes / synthetic sources of `nsjax data convert`
    "data.version": "nsjax/data/convert.py",
    "data.synthetic_seed": "nsjax/data/convert.py",  # synthetic_store without an explicit seed (`nsjax data convert`)
    "reasoning.extractor": "nsjax/cli/reason.py",  # `nsjax reason precompute` / `nsjax decide` without --extractor
    "reasoning.llm.": "nsjax/reasoning/extractors/llm_base.py",  # the LLM extractors' shared settings
    "reasoning.llm.openai.": "nsjax/reasoning/extractors/openai.py",
    "reasoning.llm.llamacpp.": "nsjax/reasoning/extractors/llamacpp.py",
    "inputs.ego_dir": "nsjax/workdir/inputs.py",  # inputs.source = "ego-trajectories"
    "inputs.train_store": "nsjax/workdir/inputs.py",  # inputs.source = "store"
    "inputs.val_store": "nsjax/workdir/inputs.py",
    "inputs.train_decisions": "nsjax/workdir/inputs.py",
    "inputs.val_decisions": "nsjax/workdir/inputs.py",
    "viz.": "nsjax/viz/_figure.py",  # the explanation figure (`nsjax explain`)
}


def _reader(leaf: str) -> str | None:
    hits = [k for k in OTHER_MODES if leaf == k or (k.endswith(".") and leaf.startswith(k))]
    return OTHER_MODES[max(hits, key=len)] if hits else None


def _names(path: pathlib.Path) -> set[str]:
    """Attribute names, string constants and keyword names a module uses (how config leaves are read)."""
    out = set()
    for node in ast.walk(python_source.parse(path)):
        if isinstance(node, ast.Attribute):
            out.add(node.attr)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            out.add(node.value)
        elif isinstance(node, ast.keyword) and node.arg:
            out.add(node.arg)
    return out


def _leaves(node: cd.ConfigDict, prefix: str = ""):
    for key, value in node._fields.items():
        if isinstance(value, cd.ConfigDict):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", frozenset(node._fields), key


@pytest.fixture(scope="module")
def smoke_reads(tmp_path_factory):
    """(config, recorded reads) of a smoke train + eval."""
    reads: set = set()

    def record(node, keys):
        sig = frozenset(node._fields)
        reads.update((sig, k) for k in keys)

    getitem, items, to_dict = cd.ConfigDict.__getitem__, cd.ConfigDict.items, cd.ConfigDict.to_dict

    def traced_getitem(self, key):
        if isinstance(key, str) and "." not in key:
            record(self, [key])
        return getitem(self, key)

    def traced_items(self, *a, **k):
        record(self, list(self._fields))
        return items(self, *a, **k)

    def traced_to_dict(self, *a, **k):
        record(self, list(self._fields))
        return to_dict(self, *a, **k)

    tmp = tmp_path_factory.mktemp("reads")
    config = config_lib.load_config(REPO_ROOT / "experiments" / "smoke.py", [f"inputs.data_dir={str(tmp / 'data')!r}"])
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cd.ConfigDict, "__getitem__", traced_getitem)
        mp.setattr(cd.ConfigDict, "items", traced_items)
        mp.setattr(cd.ConfigDict, "to_dict", traced_to_dict)
        loop.train(config, tmp / "run", progress=False)
        run_lib.evaluate(config, tmp / "run")
    return config, reads


def test_every_config_leaf_is_read(smoke_reads):
    config, reads = smoke_reads
    unread = [path for path, sig, key in _leaves(config) if (sig, key) not in reads]
    unexplained = [p for p in unread if _reader(p) is None]
    assert not unexplained, (
        f"config leaves nothing reads (delete them, or name their reader in OTHER_MODES): {unexplained}"
    )
    for path in unread:  # the named reader really names the key
        module = REPO_ROOT / _reader(path)
        assert path.rsplit(".", 1)[-1] in _names(module), f"{path}: {module.relative_to(REPO_ROOT)} does not read it"


def test_the_check_sees_a_dead_key(smoke_reads):
    """The check can fail: a key added to a section and read by nothing is reported."""
    config, reads = smoke_reads
    dead = config.copy_and_resolve_references()
    with dead.unlocked():
        dead.model.dead_knob = 1.0
    unread = [path for path, sig, key in _leaves(dead) if (sig, key) not in reads]
    assert "model.dead_knob" in unread and _reader("model.dead_knob") is None
