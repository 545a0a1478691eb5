"""argparse value types shared by the subcommands (a module of its own, so they import it without the dispatcher)."""

from __future__ import annotations

import argparse


def shard(text: str) -> tuple[int, int]:
    """`--shard I/N`: this process does the work units u with u % N == I."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard expects I/N (e.g. 0/4), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard {text}: need 0 <= I < N")
    return i, n
