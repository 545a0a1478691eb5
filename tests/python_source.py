"""Parsing this repository's Python source in tests, safe from CPython 3.11's re-entrant parser.

CPython 3.11 raises "SystemError: AST constructor recursion depth mismatch"
when the AST constructor is re-entered while it builds a tree
(python/cpython#106905): a garbage collection inside `ast.parse` can finalise
an asyncio task whose exception was never retrieved (orbax's reads of a
damaged checkpoint in tests/test_faults.py leave such tasks), its report
formats a traceback, and 3.11's traceback carets parse source again. With the
collector paused for the parse, nothing runs inside it.
"""

from __future__ import annotations

import ast
import gc
import pathlib


def parse(path: pathlib.Path) -> ast.Module:
    """The module at `path`, parsed with the cyclic garbage collector paused."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        return ast.parse(path.read_text(), filename=str(path))
    finally:
        if was_enabled:
            gc.enable()
