"""Starts N `nsjax train` processes on this machine, joined over 127.0.0.1 (for testing multi-host runs).

    python -m nsjax.train.launch --processes 2 -- --config experiments/smoke.py --workdir runs/mh

Each process gets `NSJAX_COORDINATOR_ADDRESS`, `NSJAX_NUM_PROCESSES` and
`NSJAX_PROCESS_ID` in its environment (docs/multihost.md) and its output
lines prefixed with `[pK]`. The launcher waits for all of them and exits
with the first non-zero status. On a real cluster start one process per
host yourself (or let JAX detect the cluster with
`train.coordinator_address=auto`).
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _pump(stream, prefix: str) -> None:
    for line in stream:
        sys.stdout.write(f"{prefix} {line}")
        sys.stdout.flush()


def launch(train_args: list[str], processes: int, *, port: int | None = None, environ=None) -> list[int]:
    """Runs the processes to completion; returns their exit codes."""
    if processes < 1:
        raise ValueError(f"--processes must be >= 1, got {processes}")
    address = f"127.0.0.1:{port or free_port()}"
    procs, pumps = [], []
    for pid in range(processes):
        env = dict(
            os.environ if environ is None else environ,
            NSJAX_COORDINATOR_ADDRESS=address,
            NSJAX_NUM_PROCESSES=str(processes),
            NSJAX_PROCESS_ID=str(pid),
        )
        proc = subprocess.Popen(
            [sys.executable, "-m", "nsjax.cli", "train", *train_args],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        pump = threading.Thread(target=_pump, args=(proc.stdout, f"[p{pid}]"), daemon=True)
        pump.start()
        procs.append(proc)
        pumps.append(pump)
    codes = [proc.wait() for proc in procs]
    for pump in pumps:
        pump.join()
    return codes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nsjax.train.launch", description=__doc__.splitlines()[0])
    parser.add_argument("--processes", type=int, default=2, help="how many processes (default 2)")
    parser.add_argument("--port", type=int, default=0, help="coordinator port on 127.0.0.1 (default: a free one)")
    parser.add_argument("train_args", nargs=argparse.REMAINDER, help="after --: the `nsjax train` arguments")
    args = parser.parse_args(argv)
    train_args = args.train_args[1:] if args.train_args[:1] == ["--"] else args.train_args
    codes = launch(train_args, args.processes, port=args.port or None)
    print(f"nsjax launch: exit codes {codes}")
    return next((c for c in codes if c), 0)


if __name__ == "__main__":
    sys.exit(main())
