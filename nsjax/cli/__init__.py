"""The `nsjax` command line: one module per subcommand in this package, each
imported only when run (and importing the parts it drives only inside `run`),
so `nsjax --help` stays instant. The CLI is the top layer: the only package
allowed function-level imports of nsjax modules (tests/test_architecture.py)."""

from __future__ import annotations

import argparse
import errno
import importlib
import importlib.util
import os
import sys

from nsjax import errors
from nsjax.config import ConfigError
from nsjax.runtime import config as runtime_config, host_memory

COMPUTE_COMMANDS = ("train", "eval", "sim")  # the ones that run XLA for minutes: they say how host memory is set

# name -> (module defining add_arguments(parser) and run(args) -> int, help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "data": ("nsjax.cli.data", "convert sources into the sample store"),
    "decide": ("nsjax.cli.decide", "decide one scene with the reasoning engine"),
    "reason": ("nsjax.cli.reason", "precompute decisions for a store"),
    "train": ("nsjax.cli.train", "train the planner"),
    "eval": ("nsjax.cli.eval", "evaluate a trained planner"),
    "explain": ("nsjax.cli.explain", "explain one frame end to end"),
    "sim": ("nsjax.cli.sim", "closed-loop simulation scored like NAVSIM"),
}


def _available() -> dict[str, tuple[str, str]]:
    return {n: v for n, v in SUBCOMMANDS.items() if importlib.util.find_spec(v[0]) is not None}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nsjax", description="Neuro-symbolic trajectory planning in JAX.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_) in _available().items():
        sub.add_parser(name, help=help_, add_help=False)
    return parser


HUGE_PAGES_KEY = "runtime.huge_pages"


def huge_pages_setting(argv) -> str:
    """`runtime.huge_pages` as the command line's overrides set it ("auto" where they do not, or not validly).

    Read from the command line, not the config file: glibc reads its tunables when a process starts, and loading
    a config file imports jax, which the re-executed process would import again."""
    setting = "auto"
    for item in argv:
        key, sep, value = item.partition("=")
        if sep and key.strip().removeprefix("--").removeprefix("config.") == HUGE_PAGES_KEY:
            setting = value.strip()
    return setting if setting in runtime_config.SETTINGS else "auto"


def check_huge_pages(config, args: argparse.Namespace) -> None:
    """ConfigError where the config file sets `runtime.huge_pages` otherwise than the process started with (the
    command line's, `args.huge_pages`): it would do nothing."""
    section = config.get("runtime")
    if section is None:  # a config from before the section: nothing set
        return
    runtime_config.check_section(section)
    setting = section.huge_pages
    if setting != getattr(args, "huge_pages", "auto"):
        raise ConfigError(
            f"{HUGE_PAGES_KEY}={setting!r} in the config file comes too late (glibc reads its tunables "
            f"when the process starts): give {HUGE_PAGES_KEY}={setting} on the command line instead"
        )


def main(argv: list[str] | None = None) -> int:
    as_command = argv is None  # run as the `nsjax` command (not called with arguments from Python)
    argv = list(sys.argv[1:] if argv is None else argv)
    if as_command:  # nothing has started yet
        host_memory.reexec_with_huge_pages(huge_pages_setting(argv))
    parser = build_parser()
    if not argv or argv[0] not in _available():
        parser.parse_args(argv or ["--help"])
        return 2
    name, rest = argv[0], argv[1:]
    module_name, help_ = _available()[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        print(f"nsjax {name}: not available in this build ({e})", file=sys.stderr)
        return 2
    sub = argparse.ArgumentParser(prog=f"nsjax {name}", description=help_)
    module.add_arguments(sub)
    args = sub.parse_args(rest)
    args.huge_pages = huge_pages_setting(rest)
    if name in COMPUTE_COMMANDS:
        print(f"nsjax {name}: {host_memory.status(args.huge_pages)}")
    prog = " ".join(["nsjax", name] + ([args.action] if isinstance(getattr(args, "action", None), str) else []))
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:  # Ctrl-C: what was complete stays complete (every file is written atomically)
        print(f"\n{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`, which stopped reading: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error when Python flushes at exit
        return 0
    except errors.UserError as e:  # the one place user errors become a line and an exit status
        print(f"{prog}: error: {errors.one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:  # a path the user gave cannot be read or written (read-only --out, full disk, ...)
        if e.filename is None and e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        where = f"{e.filename}: " if e.filename is not None else ""
        print(f"{prog}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
