"""Executes notebooks/ablations.ipynb at a budget and saves it with its outputs (`make notebook`).

    python notebooks/run.py [--budget small] [--out notebooks/ablations.ipynb]

The committed notebook carries the outputs of a `small` run, so a reader sees
the tables and plots on the page; tests/test_notebook.py executes a copy at
the `tiny` budget. Run directories go to runs/notebook-ablations/BUDGET.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import re
import sys
import time

import nbformat
from nbclient import NotebookClient

HERE = pathlib.Path(__file__).resolve().parent
NOTEBOOK = HERE / "ablations.ipynb"


def _roots() -> dict[str, str]:
    """Paths of this machine -> what the page shows instead (longest first: the venv lies inside the repository)."""
    roots = {
        sys.prefix: "$PYTHON_PREFIX",
        sys.base_prefix: "$PYTHON_BASE",
        str(HERE.parent): "..",
        str(pathlib.Path.home()): "~",
    }
    return dict(sorted(((k, v) for k, v in roots.items() if k not in ("", "/")), key=lambda kv: -len(kv[0])))


def _texts(out):
    if "text" in out:
        yield out, "text"
    for key in out.get("data", {}):
        if key.startswith("text/"):
            yield out["data"], key


def scrub_machine_paths(nb) -> None:
    """Library warnings name their files: those paths become placeholders, so the page names no machine's paths."""
    roots = _roots()
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            for holder, key in _texts(out):
                text = holder[key] if isinstance(holder[key], str) else "".join(holder[key])
                for root, shown in roots.items():
                    text = text.replace(root, shown)
                holder[key] = text


_PROGRESS = re.compile(r"^[^\n|]*:\s+\d+%\|[^\n]*\|\s*\d+/\d+ \[[^\n]*$")  # a tqdm bar's line


def drop_progress_bars(nb) -> None:
    """Progress bars are for terminals: the page keeps every other line of a stream."""
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            if out.get("output_type") == "stream":
                text = out["text"] if isinstance(out["text"], str) else "".join(out["text"])
                out["text"] = "".join(
                    line for line in text.splitlines(keepends=True) if not _PROGRESS.match(line.strip())
                )
        cell["outputs"] = [o for o in cell.get("outputs", []) if o.get("output_type") != "stream" or o["text"].strip()]


def machine_paths(nb) -> list[str]:
    """Outputs that still name a path of this machine (none may be committed), with the line."""
    found = []
    for i, cell in enumerate(nb.cells):
        for out in cell.get("outputs", []):
            for holder, key in _texts(out):
                text = holder[key] if isinstance(holder[key], str) else "".join(holder[key])
                found += [
                    f"cell {i + 1}: {line.strip()[:160]}"
                    for line in text.splitlines()
                    for root in _roots()
                    if root in line
                ]
    return found


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--budget", default="small", help="NSJAX_BUDGET of the run (tiny | small | medium)")
    p.add_argument("--out", default=str(NOTEBOOK), help="where the executed notebook goes (default: in place)")
    p.add_argument("--timeout", type=int, default=3600, help="seconds per cell")
    args = p.parse_args(argv)
    os.environ["NSJAX_BUDGET"] = args.budget
    nb = nbformat.read(NOTEBOOK, as_version=4)
    t0 = time.perf_counter()
    print(
        f"notebooks/run.py: executing {NOTEBOOK.name} at budget {args.budget!r} ({len(nb.cells)} cells) ...", flush=True
    )
    client = NotebookClient(
        nb,
        timeout=args.timeout,
        kernel_name="python3",
        resources={"metadata": {"path": str(HERE)}},
        record_timing=False,
    )
    client.on_cell_executed = lambda cell, cell_index, execute_reply: print(
        f"  cell {cell_index + 1}/{len(nb.cells)} done at {time.perf_counter() - t0:.0f} s", flush=True
    )
    client.execute()
    scrub_machine_paths(nb)
    drop_progress_bars(nb)
    leaks = machine_paths(nb)
    if leaks:
        print(
            "notebooks/run.py: error: outputs name paths of this machine, not written: " + "; ".join(leaks[:5]),
            file=sys.stderr,
        )
        return 1
    out = pathlib.Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    nbformat.write(nb, tmp)
    os.replace(tmp, out)
    print(
        f"notebooks/run.py: wrote {out} with the outputs of budget {args.budget!r} in {time.perf_counter() - t0:.0f} s"
    )
    return 0


if __name__ == "__main__":
    from nsjax.runtime import host_memory  # the kernel inherits the environment: it trains on huge host pages too

    host_memory.reexec_with_huge_pages()
    sys.exit(main())
