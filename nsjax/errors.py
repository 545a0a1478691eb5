"""The one exception type for errors of the user's making (docs/guarantees.md).

Bad input files, bad configuration values or options, and an environment that
cannot do what was asked (a read-only `--out`, a workdir locked by another
run) raise a subclass of `UserError` whose message names the file, field or
option at fault. The command line (`nsjax.cli`) catches it once, prints that
message as one line and exits with status 2. Anything else is a bug and keeps
its traceback. Subclasses also derive from ValueError where they always did,
so existing `except ValueError` callers keep working.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input, configuration or environment; the message names the file, field or option."""


def one_line(e: BaseException) -> str:
    """The message on one line (a multi-line message keeps its first line and says how many it had)."""
    text = str(e).strip() or type(e).__name__
    lines = text.splitlines()
    return lines[0] if len(lines) == 1 else f"{lines[0]} (+{len(lines) - 1} more lines)"
