"""Multi-process (multi-host) training with JAX's multi-controller runtime.

Every process runs the same `nsjax train` command; the settings come from
the `train` config section or, where that leaves them unset, from the
environment (`NSJAX_COORDINATOR_ADDRESS`, `NSJAX_NUM_PROCESSES`,
`NSJAX_PROCESS_ID`). `coordinator_address = "auto"` lets JAX detect the
cluster (SLURM, Cloud TPU, ...). On CPU the collectives go through gloo.

Who does what (docs/multihost.md): process 0 prepares data and decisions
while the others wait at a barrier; every process reads only its own rows
of each global batch; all processes write the one checkpoint together;
only process 0 writes logs, TensorBoard events and evaluation outputs.

A peer that never joins, or that dies, ends the others within
`train.peer_timeout_s` with `PeerError`, a one-line message naming the
missing processes, never a hang.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import threading

import jax
import ml_collections
from jax._src import distributed as jax_distributed  # the runtime's client: barriers with timeouts, live nodes

ENV = {
    "coordinator_address": "NSJAX_COORDINATOR_ADDRESS",
    "num_processes": "NSJAX_NUM_PROCESSES",
    "process_id": "NSJAX_PROCESS_ID",
}


class PeerError(RuntimeError):
    """A peer process did not join, stopped or became unreachable."""


@dataclasses.dataclass(frozen=True)
class Settings:
    coordinator_address: str  # "" single process; "auto" cluster detection; else host:port
    num_processes: int
    process_id: int
    timeout_s: int


def settings(config: ml_collections.ConfigDict, environ=os.environ) -> Settings:
    """The multi-process settings: the config's, else the environment's."""
    t = config.train
    address = t.coordinator_address or environ.get(ENV["coordinator_address"], "")
    values = {}
    for key in ("num_processes", "process_id"):
        raw = environ.get(ENV[key]) if not t.coordinator_address else None
        try:
            values[key] = int(raw) if raw not in (None, "") else int(t[key])
        except ValueError:
            raise ValueError(f"{ENV[key]}={raw!r} is not an integer") from None
    n, pid = values["num_processes"], values["process_id"]
    if address and address != "auto":
        if n < 1 or not 0 <= pid < n:
            raise ValueError(f"train.process_id={pid} must lie in [0, train.num_processes={n})")
    if int(t.peer_timeout_s) < 1:
        raise ValueError(f"train.peer_timeout_s={t.peer_timeout_s} must be >= 1")
    return Settings(address, n, pid, int(t.peer_timeout_s))


def initialize(s: Settings) -> None:
    """Joins the other processes (no-op for a single process or when already joined).

    JAX's runtime terminates the process with a fatal log when the join times
    out, so a watchdog ends it first, with a one-line error and status 1.
    """
    if not s.coordinator_address or _client() is not None:
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU only; GPUs/TPUs use their own
    who = "the coordinator (process 0)" if s.process_id else f"the other {s.num_processes - 1} process(es)"
    message = (
        f"nsjax train: error: process {s.process_id}: {who} did not join: could not join {s.num_processes} "
        f"processes at {s.coordinator_address} within {s.timeout_s} s"
    )
    watchdog = threading.Timer(s.timeout_s, _exit_with, args=(message,))
    watchdog.daemon = True
    watchdog.start()
    try:
        kwargs = dict(initialization_timeout=s.timeout_s + 30, heartbeat_timeout_seconds=s.timeout_s)
        if s.coordinator_address == "auto":
            jax.distributed.initialize(**kwargs)
        else:
            jax.distributed.initialize(
                coordinator_address=s.coordinator_address,
                num_processes=s.num_processes,
                process_id=s.process_id,
                **kwargs,
            )
    except Exception as e:  # the runtime raises its own error types for refused connections
        raise PeerError(f"{message.removeprefix('nsjax train: error: ')} ({_first_line(e)})") from e
    finally:
        watchdog.cancel()


def _exit_with(message: str) -> None:
    print(message, file=sys.stderr, flush=True)
    os._exit(1)


def _client():
    return jax_distributed.global_state.client


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0][:300] if text else type(e).__name__


def missing_processes() -> list[int]:
    """Processes the coordination service no longer sees alive ([] when it cannot tell)."""
    client = _client()
    if client is None:
        return []
    try:
        live = client.get_live_nodes(list(range(jax.process_count())))
    except Exception:  # the coordinator itself (process 0) may be the one that is gone
        return []
    return sorted(set(range(jax.process_count())) - set(int(k) for k in live))


def peer_error(what: str, e: BaseException) -> PeerError:
    gone = missing_processes()
    who = f"process {', '.join(map(str, gone))} stopped" if gone else "a peer process stopped or is unreachable"
    return PeerError(
        f"process {jax.process_index()}: {who} during {what} ({_first_line(e)}); "
        "restart all processes with the same command to resume from the last checkpoint"
    )


def is_peer_failure(e: BaseException) -> bool:
    """Whether a runtime error in a multi-process run comes from a lost peer (a collective or a dead node)."""
    return jax.process_count() > 1 and ("gloo" in str(e).lower() or bool(missing_processes()))


@contextlib.contextmanager
def peer_errors(what: str):
    """Turns a lost peer's runtime error inside the block into a PeerError naming `what`; others pass unchanged."""
    try:
        yield
    except Exception as e:
        if is_peer_failure(e):
            raise peer_error(what, e) from e
        raise


def barrier(name: str, timeout_s: int) -> None:
    """Waits until every process reaches `name` (no-op for one process)."""
    client = _client()
    if client is None or jax.process_count() == 1:
        return
    try:
        client.wait_at_barrier(f"nsjax/{name}", timeout_s * 1000)
    except Exception as e:
        raise peer_error(f"the barrier {name!r}", e) from e
