"""The one interface every rule extractor implements.

An extractor reads a scene (the scene JSON contract of nsjax.reasoning) and
its encoded ASP facts and proposes 3-6 scene rules whose heads are
`suggestion(Action, TargetSpeed, Type)`. Its output is untrusted text:
nsjax.reasoning validates every rule before Clingo sees it.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol


@dataclasses.dataclass
class Extraction:
    """What an extractor proposed for one frame.

    Attributes:
      rules: ASP rule texts, one rule per entry, not yet validated.
      source: who wrote them, e.g. "template" or "openai:qwen3-8b".
      fallback: None, or why the extractor has no usable rules (server down,
        timeout, unparseable output); the Reasoner then uses its fallback
        extractor's rules (`nsjax.reasoning.api.extract_with_fallback`) and
        the reason is recorded in the trace.
      elapsed_ms: wall time of the extraction.
      meta: extractor-specific details (model, prompt hash, retries, raw text).
    """

    rules: list[str]
    source: str
    fallback: str | None = None
    elapsed_ms: float = 0.0
    meta: dict = dataclasses.field(default_factory=dict)


class RuleExtractor(Protocol):
    """Proposes scene rules. Implementations must never raise on a bad
    model answer: they return fewer rules, or fall back and say so."""

    name: str

    def extract(self, scene: dict, facts: str) -> Extraction: ...
