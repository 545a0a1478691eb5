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
import sys
import time

import nbformat
from nbclient import NotebookClient

HERE = pathlib.Path(__file__).resolve().parent
NOTEBOOK = HERE / "ablations.ipynb"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--budget", default="small", help="NSJAX_BUDGET of the run (tiny | small | medium)")
    p.add_argument("--out", default=str(NOTEBOOK), help="where the executed notebook goes (default: in place)")
    p.add_argument("--timeout", type=int, default=3600, help="seconds per cell")
    args = p.parse_args(argv)
    os.environ["NSJAX_BUDGET"] = args.budget
    nb = nbformat.read(NOTEBOOK, as_version=4)
    t0 = time.perf_counter()
    print(f"notebooks/run.py: executing {NOTEBOOK.name} at budget {args.budget!r} ({len(nb.cells)} cells) ...", flush=True)
    client = NotebookClient(nb, timeout=args.timeout, kernel_name="python3", resources={"metadata": {"path": str(HERE)}})
    client.on_cell_executed = lambda cell, cell_index, execute_reply: print(
        f"  cell {cell_index + 1}/{len(nb.cells)} done at {time.perf_counter() - t0:.0f} s", flush=True)
    client.execute()
    out = pathlib.Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    nbformat.write(nb, tmp)
    os.replace(tmp, out)
    print(f"notebooks/run.py: wrote {out} with the outputs of budget {args.budget!r} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
