"""Rule extractors, selected by name.

Registry entries are factories `config -> extractor` or lazy
("module:Class", subsection) pairs; a class is built with
`Class.from_config(section)` (else `Class(section)`), where section is the
reasoning config, or its named sub-section (`llm` for the LLM extractors). The LLM extractors are optional:
when one cannot be built or fails on a frame, the engine falls back to
`template` and records why (see `nsjax.reasoning.api`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from nsjax.errors import UserError
from nsjax.reasoning.config import get_section
from nsjax.reasoning.extractors.base import Extraction, RuleExtractor

_REGISTRY: dict[str, tuple[str, str | None] | Callable] = {
    "template": ("nsjax.reasoning.extractors.template:TemplateExtractor", None),
    "openai": ("nsjax.reasoning.extractors.openai:OpenAIExtractor", "llm"),
    "llamacpp": ("nsjax.reasoning.extractors.llamacpp:LlamaCppExtractor", "llm"),
}


class ExtractorError(UserError, ValueError):
    """Unknown extractor name, or an extractor that cannot be built."""


def register(name: str, factory, *, replace: bool = False) -> None:
    """Adds an extractor factory (`config -> extractor`) or a ("module:Class", subsection) pair."""
    if name in _REGISTRY and not replace:
        raise ExtractorError(f"extractor {name!r} is already registered")
    _REGISTRY[name] = factory


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)


def names() -> list[str]:
    return sorted(_REGISTRY)


def create(name: str, config=None) -> RuleExtractor:
    """Builds the extractor registered as `name` from the reasoning config section (default config if None)."""
    if config is None:
        config = get_section()
    if name not in _REGISTRY:
        raise ExtractorError(f"unknown extractor {name!r}; known: {', '.join(names())}")
    entry = _REGISTRY[name]
    try:
        if isinstance(entry, tuple):
            path, sub = entry
            module, _, attr = path.partition(":")
            cls = getattr(importlib.import_module(module), attr)
            section = config[sub] if sub else config
            return cls.from_config(section) if hasattr(cls, "from_config") else cls(section)
        return entry(config)
    except ExtractorError:
        raise
    except Exception as e:  # optional dependency missing, model file absent, bad config
        raise ExtractorError(f"extractor {name!r} cannot be built: {type(e).__name__}: {e}") from e


make = create

__all__ = ["make", "Extraction", "RuleExtractor", "ExtractorError", "create", "names", "register", "unregister"]
