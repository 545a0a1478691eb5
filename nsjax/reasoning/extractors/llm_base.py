"""What every LLM rule extractor shares: messages -> completion -> parse -> validate.

An LLM extractor (`OpenAIExtractor`, `LlamaCppExtractor`) implements only its
completion call (`complete`) and the per-frame details it records
(`frame_meta`); `LLMExtractor.extract` does the rest. A failed call or an
answer with no usable rule gives an `Extraction` with no rules and the reason
in `fallback`: the one fallback layer is the Reasoner's
(`nsjax.reasoning.api.extract_with_fallback`, `reasoning.fallback_extractor`),
which takes its fallback extractor's rules and keeps the reason in the trace.

An extractor's settings are one frozen `LLMSettings` subclass
(`OpenAISettings`, `LlamaCppSettings`), read from the `llm` config section
in its `from_config` and checked on construction, so a bad value fails at
start-up naming its config key rather than on the first frame.
"""

from __future__ import annotations

import dataclasses
import json
import time
from typing import ClassVar

from nsjax.reasoning import config as rconfig, validate
from nsjax.reasoning.extractors import llm_common as lc
from nsjax.reasoning.extractors.base import Extraction

MAX_RAW_CHARS = 4000  # of the model's answer kept in the trace


class CompletionError(Exception):
    """The model gave no answer (server down, timeout, malformed reply); the message is the recorded reason."""


def message_text(answer: dict) -> str:
    """The assistant text of a chat-completions answer; CompletionError if it has none."""
    try:
        message = answer["choices"][0]["message"]
    except (KeyError, IndexError, TypeError):
        raise CompletionError(f"answer has no choices[0].message: {str(answer)[:120]!r}") from None
    if not isinstance(message, dict):
        raise CompletionError("answer message is not an object")
    content = message.get("content")
    if content is None:  # e.g. max_tokens spent inside a reasoning model's thinking
        return ""
    if not isinstance(content, str):
        raise CompletionError("answer message content is not text")
    return content


def answer_stats(answer: dict) -> dict:
    """Token usage and finish reason of a chat-completions answer, where given."""
    out = {}
    if isinstance(answer.get("usage"), dict):
        out["usage"] = answer["usage"]
    try:
        out["finish_reason"] = answer["choices"][0].get("finish_reason")
    except (KeyError, IndexError, TypeError, AttributeError):
        pass
    return out


# Keys of the settings every LLM extractor reads from `reasoning.llm` itself; the rest (its constraint, time-out,
# schema and grammar files, and its own fields) live in the extractor's sub-section.
SHARED_KEYS = (
    "max_tokens",
    "temperature",
    "presence_penalty",
    "seed",
    "conditions_file",
    "system_prompt_file",
    "user_prompt_file",
    "max_fact_lines",
)


def shared_settings(llm) -> dict:
    """The settings every LLM extractor takes from the `llm` config section, as keyword arguments."""
    return dict(
        max_tokens=llm.max_tokens,
        temperature=llm.temperature,
        presence_penalty=llm.presence_penalty,
        seed=llm.seed,
        limits=lc.Limits(
            min_rules=llm.min_rules,
            max_rules=llm.max_rules,
            min_conditions=llm.min_conditions,
            max_conditions=llm.max_conditions,
        ),
        conditions_file=llm.conditions_file,
        system_prompt_file=llm.system_prompt_file,
        user_prompt_file=llm.user_prompt_file,
        max_fact_lines=llm.max_fact_lines,
    )


def require(ok: bool, key: str, need: str, value) -> None:
    """LLMConfigError naming the config `key` unless `ok`."""
    if not ok:
        raise lc.LLMConfigError(f"{key} must be {need}, got {value!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class LLMSettings:
    """Settings every LLM extractor shares (defaults and meaning: `llm_config.get_llm_section`).

    A subclass per extractor adds its own fields and defaults, and builds
    itself from the `llm` config section in `from_config`. Numbers are
    converted on construction (a config's 0 for 0.0 must not change the
    prompt hash) and checked: a bad value raises LLMConfigError naming its
    config key.

    Attributes:
      constraint: how the answer is constrained; one of the subclass's CONSTRAINTS.
      timeout_s: s, the longest one frame waits for the model (> 0).
      max_tokens: tokens per answer, at most (>= 1).
      temperature: sampling temperature (0 = greedy: same prompt, same rules).
      presence_penalty: logit units, on tokens already written (0 = off).
      seed: sampling seed.
      limits: rules per answer and conditions per rule (from reasoning.llm.{min,max}_{rules,conditions}).
      conditions_file: named body literals the model may pick; "" = the packaged conditions.json.
      system_prompt_file: system message template; "" = the packaged one.
      user_prompt_file: per-frame message template; "" = the packaged one.
      schema_file: JSON schema of an answer; "" = generated from the vocabulary and conditions.
      grammar_file: GBNF grammar of an answer; "" = generated.
      max_fact_lines: facts lines in the prompt, at most.
    """

    SECTION: ClassVar[str] = "reasoning.llm"  # config path of the extractor's own sub-section
    CONSTRAINTS: ClassVar[tuple[str, ...]] = ()
    _NUMBERS: ClassVar[dict] = {
        "timeout_s": float,
        "max_tokens": int,
        "temperature": float,
        "presence_penalty": float,
        "seed": int,
        "max_fact_lines": int,
    }

    constraint: str
    timeout_s: float
    max_tokens: int = 128
    temperature: float = 0.0
    presence_penalty: float = 0.0
    seed: int = 0
    limits: lc.Limits = lc.Limits()
    conditions_file: str = ""
    system_prompt_file: str = ""
    user_prompt_file: str = ""
    schema_file: str = ""
    grammar_file: str = ""
    max_fact_lines: int = 80

    def sampling(self) -> dict:
        """The sampling parameters of a completion call (request body, prompt hash and trace alike)."""
        return {
            "max_tokens": self.max_tokens,
            "temperature": self.temperature,
            "presence_penalty": self.presence_penalty,
            "seed": self.seed,
        }

    def key(self, field: str) -> str:
        """The config key a field is read from, for error messages."""
        return f"reasoning.llm.{field}" if field in SHARED_KEYS else f"{self.SECTION}.{field}"

    def __post_init__(self):
        for field, kind in self._NUMBERS.items():
            value = getattr(self, field)
            try:
                object.__setattr__(self, field, kind(value))
            except (TypeError, ValueError):
                raise lc.LLMConfigError(f"{self.key(field)} must be a number, got {value!r}") from None
        self.check()

    def check(self) -> None:
        """LLMConfigError naming the config key of the first bad value (a subclass extends it)."""
        require(
            self.constraint in self.CONSTRAINTS, self.key("constraint"), f"one of {self.CONSTRAINTS}", self.constraint
        )
        require(self.timeout_s > 0, self.key("timeout_s"), "> 0", self.timeout_s)
        require(self.max_tokens >= 1, self.key("max_tokens"), ">= 1", self.max_tokens)


def load_constraints(conditions, limits: lc.Limits, schema_file: str = "", grammar_file: str = ""):
    """(schema dict, grammar text): generated from the vocabulary unless files override them."""
    schema = lc.rule_schema(conditions, limits)
    grammar = lc.rule_grammar(conditions, limits)
    if schema_file:
        try:
            schema = json.loads(lc.read_prompt_file(schema_file))
        except json.JSONDecodeError as e:
            raise lc.LLMConfigError(f"{schema_file}: schema is not JSON: {e}") from None
    if grammar_file:
        grammar = lc.read_prompt_file(grammar_file)
        if "root ::=" not in grammar:
            raise lc.LLMConfigError(f"{grammar_file}: a GBNF grammar needs a `root ::=` rule")
    return schema, grammar


_VALIDATION_CONFIG = None


def prevalidate(rules: list[str]) -> list[dict]:
    """The reasoning engine's validator verdict on compiled rules (default caps): rejected [{rule, reason}].

    All rules are still passed on (the engine validates again and reports
    rejections in the trace); this only decides whether the LLM gave anything
    usable at all.
    """
    global _VALIDATION_CONFIG
    if _VALIDATION_CONFIG is None:
        _VALIDATION_CONFIG = rconfig.get_section()
    return list(validate.validate_rules(rules, _VALIDATION_CONFIG, source="llm").rejected)


class LLMExtractor:
    """Base of the LLM extractors: prompts, constraints, the per-frame pipeline and its recorded failures.

    Subclasses call `_init_prompts(settings)` in their constructor and implement
    `source`, `complete(messages, meta) -> (text, answer)` (raising
    CompletionError) and `frame_meta(messages) -> dict`.
    """

    name = "llm"

    settings: LLMSettings

    def _init_prompts(self, settings: LLMSettings) -> None:
        """Holds `settings` and loads what they name: prompt files, conditions, schema and grammar."""
        self.settings = settings
        self.system_prompt_file = settings.system_prompt_file or lc.SYSTEM_FILE
        self.user_prompt_file = settings.user_prompt_file or lc.USER_FILE
        self.conditions = lc.load_conditions(settings.conditions_file or None)
        self.table = lc.condition_table(self.conditions)
        self.schema, self.grammar = load_constraints(
            self.conditions, settings.limits, settings.schema_file, settings.grammar_file
        )
        self.output_format = "json" if settings.constraint == "json_schema" else "dsl"
        self._empty_frame_messages()  # a bad prompt template fails here, not on every frame

    @property
    def constraint(self) -> str:
        return self.settings.constraint

    @property
    def limits(self) -> lc.Limits:
        return self.settings.limits

    def messages(self, scene: dict, facts: str) -> list[dict]:
        """The chat messages of one frame."""
        return lc.build_messages(scene, facts, self.conditions, output_format=self.output_format, limits=self.limits,
                                 system_file=self.system_prompt_file, user_file=self.user_prompt_file,
                                 max_fact_lines=self.settings.max_fact_lines)  # fmt: skip

    def _empty_frame_messages(self) -> list[dict]:
        return lc.build_messages(
            {},
            "",
            self.conditions,
            output_format=self.output_format,
            limits=self.limits,
            system_file=self.system_prompt_file,
            user_file=self.user_prompt_file,
        )

    def static_prompt_hash(self, params: dict, model: str) -> str:
        """Content hash of the constant prompt parts, constraint, sampling and condition table (precompute's cache key)."""
        system = self._empty_frame_messages()[0]
        user_template = {"role": "user-template", "content": lc.read_prompt_file(self.user_prompt_file)}
        params = dict(
            params, conditions=lc.conditions_digest(self.conditions), max_fact_lines=self.settings.max_fact_lines
        )
        return lc.prompt_hash([system, user_template], self.constraint, model, params)

    # -- what a subclass implements ----------------------------------------

    @property
    def source(self) -> str:
        raise NotImplementedError

    def frame_meta(self, messages: list[dict]) -> dict:
        return {}

    def complete(self, messages: list[dict], meta: dict) -> tuple[str, dict]:
        """(assistant text, the chat-completions answer); CompletionError when there is none."""
        raise NotImplementedError

    # -- the pipeline --------------------------------------------------------

    def extract(self, scene: dict, facts: str) -> Extraction:
        t0 = time.perf_counter()
        messages = self.messages(scene, facts)
        meta = self.frame_meta(messages)
        try:
            text, answer = self.complete(messages, meta)
        except CompletionError as e:
            return self.no_rules(str(e), meta, t0)
        meta["raw"] = text[:MAX_RAW_CHARS]
        meta.update(answer_stats(answer))
        return self.parsed(text, meta, t0)

    def no_rules(self, reason: str, meta: dict, t0: float) -> Extraction:
        """No usable rule, and why: the Reasoner's fallback extractor takes over and keeps the reason."""
        return Extraction(
            rules=[], source=self.source, fallback=reason, elapsed_ms=(time.perf_counter() - t0) * 1e3, meta=meta
        )

    def parsed(self, text: str, meta: dict, t0: float) -> Extraction:
        """Parses a model answer into compiled rules; none usable means a recorded failure."""
        parsed = lc.parse_rules(text, self.table, self.limits, expect="any")
        meta["parse"] = {"format": parsed.format, "attempted": parsed.attempted, "parsed": len(parsed.specs),
                         "truncated": parsed.truncated, "dropped": parsed.dropped[:20]}  # fmt: skip
        if not parsed.specs:
            why = "no rule found" if parsed.format == "none" else f"0 of {parsed.attempted} rules usable"
            return self.no_rules(f"unparseable output: {why}", meta, t0)
        rules = lc.compile_rules(parsed.specs, self.table)
        rejected = prevalidate(rules)
        meta["parse"]["validator_rejected"] = rejected
        if len(rejected) == len(rules):
            why = "; ".join(sorted({r["reason"] for r in rejected}))[:300]
            return self.no_rules(f"no rule passed validation: {why}", meta, t0)
        return Extraction(
            rules=rules, source=self.source, fallback=None, elapsed_ms=(time.perf_counter() - t0) * 1e3, meta=meta
        )
