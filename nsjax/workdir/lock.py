"""One writer per workdir: an OS file lock held by `nsjax train`, `nsjax eval` and `nsjax reason precompute`
(its --out) (docs/guarantees.md).

`fcntl.flock` on `WORKDIR/.nsjax.lock`: the kernel drops the lock when the
holder exits, however it exits (kill -9 included), so a crash never leaves a
stale lock behind. The file records who holds it (pid, command, start time)
only so that the refusal can name the other process; the lock itself is the
flock, never the file's contents. Re-entrant within a process (train then
its evaluation take it once).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pathlib
import sys
import time

from nsjax.errors import UserError

LOCK_NAME = ".nsjax.lock"
_HELD: dict[str, list] = {}  # resolved lock path -> [open file, depth]


class WorkdirLocked(UserError):
    """Another process is writing the same workdir; the message names it."""


def _holder(path: pathlib.Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return "another process"
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("since", 0)))
    return f"pid {info.get('pid', '?')} ({info.get('command', '?')}, since {when})"


@contextlib.contextmanager
def hold(workdir, command: str, *, name: str = LOCK_NAME, option: str = "--workdir"):
    """Holds the workdir's lock `name` for the duration of the block; WorkdirLocked if another process has it
    (`option`: the command-line option that names the directory, for the message)."""
    workdir = pathlib.Path(workdir)
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        path = (workdir / name).resolve()
        key = str(path)
        if key in _HELD:
            _HELD[key][1] += 1
            try:
                yield path
            finally:
                _HELD[key][1] -= 1
            return
        f = open(path, "a+")
    except OSError as e:
        raise WorkdirLocked(f"workdir {workdir}: cannot create its lock file ({e.strerror})") from None
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise WorkdirLocked(
            f"{option} {workdir} is in use by {_holder(path)}: wait for it to finish or use another {option}"
        ) from None
    try:
        f.seek(0)
        f.truncate()
        f.write(json.dumps({"pid": os.getpid(), "command": command, "since": time.time(), "argv": sys.argv[1:6]}))
        f.flush()
        _HELD[key] = [f, 1]
        yield path
    finally:
        _HELD.pop(key, None)
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)
        f.close()
