"""One config system for all of nsjax.

Config files are Python files in `experiments/` that define `get_config()`
returning an `ml_collections.ConfigDict` (the big_vision / Flax-examples
convention). Loaded configs are locked: assigning a key that does not exist
raises, so a typo on the command line fails instead of being ignored.
Overrides are `dotted.key=value` strings; values are parsed as Python
literals and must keep the type of the default (ints may widen to floats).
A file's `get_config(arg)` may take an argument, given after a colon
(`experiments/ablation_config.py:variant=kbm,budget=small`, big_vision's
convention) and read with `parse_arg`.
"""

from __future__ import annotations

import ast
import importlib.util
import pathlib
from collections.abc import Sequence

import ml_collections

from nsjax.errors import UserError


class ConfigError(UserError, ValueError):
    """A config file or override is malformed; the message names it."""


def split_config_arg(spec: str | pathlib.Path) -> tuple[pathlib.Path, str | None]:
    """`"file.py:arg"` -> (file.py, "arg"); a plain path -> (path, None)."""
    text = str(spec)
    head, sep, arg = text.rpartition(":")
    if sep and head.endswith(".py") and not pathlib.Path(text).is_file():
        return pathlib.Path(head), arg
    return pathlib.Path(text), None


def parse_arg(arg: str | None, **defaults) -> ml_collections.ConfigDict:
    """A config file's argument `"key=value,key=value"` over `defaults`, typo-safe and typed like them.

    `parse_arg("variant=kbm", variant="kbm_asp", budget="default")` ->
    ConfigDict(variant="kbm", budget="default"); an unknown key or a value of
    another type than its default raises ConfigError naming it.
    """
    out = ml_collections.ConfigDict(defaults)
    for item in filter(None, (part.strip() for part in (arg or "").split(","))):
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"config argument {item!r} is not of the form key=value (in {arg!r})")
        if key not in defaults:
            raise ConfigError(f"config argument {item!r}: unknown key {key!r} (known: {', '.join(sorted(defaults))})")
        value = _parse_value(raw)
        if isinstance(defaults[key], str):
            value = raw  # a string default takes the text as it is ("1" stays "1")
        if defaults[key] is not None and not isinstance(value, type(defaults[key])):
            raise ConfigError(f"config argument {item!r}: {key} expects {type(defaults[key]).__name__}")
        out[key] = value
    return out


def load_config_file(path: str | pathlib.Path) -> ml_collections.ConfigDict:
    """Runs `get_config()` of the Python config file at `path` (`get_config(arg)` for `path:arg`)."""
    path, arg = split_config_arg(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    spec = importlib.util.spec_from_file_location(f"nsjax_config_{path.stem}", path) if path.suffix == ".py" else None
    if spec is None:
        raise ConfigError(
            f"{path}: not a Python config file (a .py file defining get_config(), e.g. experiments/default.py)"
        )
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as e:  # surface the file at fault, keep the cause
        raise ConfigError(f"{path}: failed to execute config file: {e}") from e
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{path}: defines no get_config()")
    try:
        config = module.get_config() if arg is None else module.get_config(arg)
    except ConfigError as e:  # a bad argument: name the file it was given to
        raise ConfigError(f"{path}:{arg}: {e}") from e
    except Exception as e:  # the user's code failed: name the file and the cause, in one line
        raise ConfigError(f"{path}: get_config() raised {type(e).__name__}: {e}") from e
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"{path}: get_config() returned {type(config).__name__}, expected ConfigDict")
    return config


def _parse_value(raw: str):
    try:
        return ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return raw  # a bare word is a string


def apply_overrides(config: ml_collections.ConfigDict, overrides: Sequence[str]) -> ml_collections.ConfigDict:
    """Applies `key.sub=value` overrides in place; unknown keys or wrong types raise ConfigError."""
    config.lock()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        key = key.strip().removeprefix("--").removeprefix("config.")
        *parents, leaf = key.split(".")
        node = config
        for i, part in enumerate(parents):
            if part not in node:
                raise ConfigError(f"override {item!r}: unknown key {'.'.join(parents[: i + 1])!r}")
            node = node[part]
        if leaf not in node:
            known = ", ".join(sorted(node.keys()))
            raise ConfigError(f"override {item!r}: unknown key {key!r} (known here: {known})")
        value = _parse_value(raw)
        old = node[leaf]
        if isinstance(old, bool) and not isinstance(value, bool):
            raise ConfigError(f"override {item!r}: {key} must be a bool (True/False)")
        if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(old, tuple) and isinstance(value, list):
            value = tuple(value)
        if old is not None and not isinstance(value, type(old)):
            raise ConfigError(f"override {item!r}: {key} expects {type(old).__name__}, got {type(value).__name__}")
        try:
            node[leaf] = value
        except (TypeError, AttributeError, KeyError) as e:
            raise ConfigError(f"override {item!r}: {e}") from e
    return config


def load_config(path: str | pathlib.Path, overrides: Sequence[str] = ()) -> ml_collections.ConfigDict:
    """Loads a config file, applies overrides and returns it locked."""
    config = load_config_file(path)
    return apply_overrides(config, overrides)
