"""nsjax.io: atomic writes leave the old file or the new one, never a partial one, and no temporary file."""

import json
import pathlib
import re

import numpy as np
import pytest

from nsjax import io


def test_writes_text_json_and_npz(tmp_path):
    io.write_text(tmp_path / "a.txt", "héllo\n")
    assert (tmp_path / "a.txt").read_text() == "héllo\n"
    io.write_json(tmp_path / "b.json", {"x": [1, 2]}, indent=None)
    assert (tmp_path / "b.json").read_text() == '{"x":[1,2]}'
    io.savez(tmp_path / "c.npz", a=np.arange(3))
    np.testing.assert_array_equal(np.load(tmp_path / "c.npz")["a"], [0, 1, 2])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.json", "c.npz"]


def test_a_failed_write_keeps_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "m.json"
    io.write_json(path, {"old": True})

    def broken(f):
        f.write(b'{"new": ')
        raise RuntimeError("disk gone")

    with pytest.raises(RuntimeError, match="disk gone"):
        io.atomic_write(path, broken)
    assert json.loads(path.read_text()) == {"old": True}
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


def test_write_section_replaces_only_between_its_markers(tmp_path):
    path = tmp_path / "RESULTS.md"
    b, e = "<!-- t:begin -->", "<!-- t:end -->"
    io.write_section(path, b, e, "| a |\n")
    assert path.read_text() == f"{b}\n| a |\n{e}\n"  # created
    path.write_text(f"# Results\n\nprose before\n\n{b}\nold\ntable\n{e}\n\nprose after, {e} again\n")
    io.write_section(path, b, e, "\n| new |\n\n")
    assert path.read_text() == f"# Results\n\nprose before\n\n{b}\n| new |\n{e}\n\nprose after, {e} again\n"
    path.write_text("# Results\n\nno markers\n")
    io.write_section(path, b, e, "x")
    assert path.read_text() == f"# Results\n\nno markers\n\n{b}\nx\n{e}\n"  # appended
    assert io.replace_section(f"{e} then {b}", b, e, "x") is None  # out of order: the caller decides
    assert not list(tmp_path.glob(".*tmp*"))


def test_results_sections_do_not_overlap():
    """Every generated section of RESULTS.md ends before the next begins: a begin marker left above another
    section would let its script's next run replace that section too (the synthetic-realism marker once sat
    above the long-tail section)."""
    text = (pathlib.Path(__file__).resolve().parents[1] / "RESULTS.md").read_text()
    markers = re.findall(r"<!-- ([\w-]+):(begin|end)\b", text)
    names = [n for n, kind in markers if kind == "begin"]
    assert len(names) >= 8 and len(set(names)) == len(names)
    assert markers == [(n, kind) for n in names for kind in ("begin", "end")]
