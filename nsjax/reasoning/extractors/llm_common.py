"""What the LLM rule extractors share: conditions, output formats, prompts.

An LLM does not write free ASP here. It picks, per rule, an action, a target
speed and a rule type from `nsjax.vocab` and 1-3 *conditions* from a table
(`prompts/conditions.json`) whose entries are named ASP body literals over
the facts encoder's predicates. Python then compiles each pick into the ASP
rule text `suggestion(Action, Speed, Type) :- <condition bodies>.` So the
model's output can be constrained to exactly the valid picks by either of
two server features:

- a JSON schema `{"rules": [{"action", "speed", "type", "conditions": [...]}]}`
  with enum fields (vLLM, llama.cpp's server, Ollama, OpenAI);
- a GBNF grammar of one line per rule,
  `suggestion(yield, slow, safety) :- pedestrian_in_path, ego_fast.`
  (llama.cpp, llama-cpp-python, vLLM) - about half the tokens of the JSON.

Both parse into `RuleSpec`s and compile through the same `compile_rule`, and
unconstrained output is parsed by the same code (JSON first, then lines).
The compiled text is still untrusted: nsjax.reasoning validates it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import re
import string

from nsjax import io, vocab
from nsjax.errors import UserError

PROMPTS_DIR = pathlib.Path(__file__).resolve().parent.parent / "prompts"
CONDITIONS_FILE = PROMPTS_DIR / "conditions.json"
SYSTEM_FILE = PROMPTS_DIR / "system.txt"
USER_FILE = PROMPTS_DIR / "user.txt"
FORMAT_FILES = {"json": PROMPTS_DIR / "format_json.txt", "dsl": PROMPTS_DIR / "format_dsl.txt"}
SCHEMA_FILE = PROMPTS_DIR / "rules.schema.json"
GRAMMAR_FILE = PROMPTS_DIR / "rules.gbnf"

# Placeholders `{V}`, `{D}`, ... stand for a condition's own variables; each
# use gets a fresh name (`LlmV1`) so two conditions never join by accident
# and no axiom variable is captured.
_PLACEHOLDER_RE = re.compile(r"\{([A-Z])\}")
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
# Body text a condition may contain: atoms, `not`, comparisons, integers.
_ASP_CHARS_RE = re.compile(r"^[A-Za-z0-9_(),<>=!{}\s-]+$")
# No two adjacent quantifiers share characters (the body's class runs straight into the final "."), so a failed
# match backtracks at most once over the line: linear per start. The lazy `\s*(...*?)\s*\.` of old backtracked
# cubically over an answer of spaces (4 KB: 17 s).
_DSL_RE = re.compile(r"suggestion\(\s*([a-z_]+)\s*,\s*([a-z_]+)\s*,\s*([a-z_]+)\s*\)\s*(?::-([a-z0-9_,\s]*))?\.")
MAX_ANSWER_CHARS = 8192  # an answer is parsed up to this many characters (max_tokens 128 writes ~600)
_THINK_RE = re.compile(r"<think>.*?(</think>|$)", re.DOTALL)
_FENCE_RE = re.compile(r"```[a-zA-Z]*")


class LLMConfigError(UserError, ValueError):
    """A prompt file, condition table or LLM setting is unusable; the message names it."""


@dataclasses.dataclass(frozen=True)
class Condition:
    """One pickable rule condition.

    Attributes:
      name: identifier the model writes, e.g. "pedestrian_in_path".
      asp: ASP body (one or more literals) over fact predicates; may use
        placeholders `{V}`, `{D}`, ... for variables local to this condition.
      description: one line for the prompt.
    """

    name: str
    asp: str
    description: str


@dataclasses.dataclass(frozen=True)
class RuleSpec:
    """One rule as the model picked it, checked against the vocabulary."""

    action: str
    speed: str
    type: str
    conditions: tuple[str, ...]


@dataclasses.dataclass
class ParseResult:
    """What `parse_rules` made of one model answer.

    Attributes:
      specs: well-formed, de-duplicated rules in answer order.
      dropped: `{"item", "reason"}` for each attempted rule that was not usable.
      format: "json", "dsl" or "none" (nothing recognisable).
      truncated: the answer was cut off (max_tokens); the complete rules were kept.
    """

    specs: list[RuleSpec]
    dropped: list[dict]
    format: str
    truncated: bool = False

    @property
    def attempted(self) -> int:
        return len(self.specs) + len(self.dropped)


# --------------------------------------------------------------------------
# Conditions


def load_conditions(path: str | pathlib.Path | None = None) -> tuple[Condition, ...]:
    """Reads and checks a condition table (a JSON list of {name, asp, description})."""
    path = pathlib.Path(path) if path else CONDITIONS_FILE
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise LLMConfigError(f"condition table not found: {path}") from None
    except json.JSONDecodeError as e:
        raise LLMConfigError(f"{path}: not valid JSON: {e}") from None
    entries = raw.get("conditions") if isinstance(raw, dict) else raw
    if not isinstance(entries, list) or not entries:
        raise LLMConfigError(f"{path}: expected a non-empty list under 'conditions'")
    out, seen = [], set()
    for i, entry in enumerate(entries):
        where = f"{path}: conditions[{i}]"
        if not isinstance(entry, dict) or set(entry) != {"name", "asp", "description"}:
            raise LLMConfigError(f"{where}: expected exactly the keys name, asp, description")
        name, asp, desc = entry["name"], entry["asp"], entry["description"]
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise LLMConfigError(f"{where}: name {name!r} is not a lower-case identifier")
        if name in seen:
            raise LLMConfigError(f"{where}: duplicate name {name!r}")
        if (
            not isinstance(asp, str)
            or not asp.strip()
            or not _ASP_CHARS_RE.match(asp)
            or re.search(r"[{}]", _PLACEHOLDER_RE.sub("", asp))
        ):
            raise LLMConfigError(f"{where} ({name}): asp {asp!r} has characters outside plain body literals")
        if not isinstance(desc, str) or not desc.strip() or "\n" in desc:
            raise LLMConfigError(f"{where} ({name}): description must be one non-empty line")
        seen.add(name)
        out.append(Condition(name=name, asp=" ".join(asp.split()), description=desc.strip()))
    return tuple(out)


def object_literals(condition: Condition) -> int:
    """How many `object(...)` literals a condition's body holds."""
    return len(re.findall(r"(?<![a-z_])object\(", condition.asp))


def conditions_digest(conditions) -> str:
    """Short content hash of a condition table: the compiled ASP depends on it, so the cache key must too."""
    blob = json.dumps([dataclasses.asdict(c) for c in conditions], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def condition_table(conditions) -> dict[str, Condition]:
    return {c.name: c for c in conditions}


def compile_rule(spec: RuleSpec, table: dict[str, Condition], *, var_prefix: str = "Llm") -> str:
    """ASP text of one rule: `suggestion(a,s,t) :- body1, body2.` (a fact without conditions)."""
    head = f"suggestion({spec.action},{spec.speed},{spec.type})"
    if not spec.conditions:
        return head + "."
    bodies = []
    for k, name in enumerate(spec.conditions, start=1):
        bodies.append(_PLACEHOLDER_RE.sub(lambda m, k=k: f"{var_prefix}{m.group(1)}{k}", table[name].asp))
    return f"{head} :- {', '.join(bodies)}."


def compile_rules(specs, table) -> list[str]:
    return [compile_rule(s, table) for s in specs]


# --------------------------------------------------------------------------
# Output constraints


@dataclasses.dataclass(frozen=True)
class Limits:
    """How many rules per answer and conditions per rule the format allows."""

    min_rules: int = 1
    max_rules: int = 3
    min_conditions: int = 1
    max_conditions: int = 3
    # `object/8` literals per rule; the validator rejects more (joins explode grounding).
    max_object_literals: int = 2

    def __post_init__(self):
        if not 1 <= self.min_rules <= self.max_rules:
            raise LLMConfigError(f"need 1 <= min_rules <= max_rules, got {self.min_rules}, {self.max_rules}")
        if not 0 <= self.min_conditions <= self.max_conditions or self.max_conditions < 1:
            raise LLMConfigError(
                f"need 0 <= min_conditions <= max_conditions >= 1, got {self.min_conditions}, {self.max_conditions}"
            )


def rule_schema(conditions, limits: Limits = Limits()) -> dict:
    """JSON schema of an answer: {"rules": [{action, speed, type, conditions}]} with enums."""
    rule = {
        "type": "object",
        "properties": {
            "action": {"type": "string", "enum": list(vocab.ACTIONS)},
            "speed": {"type": "string", "enum": list(vocab.SPEEDS)},
            "type": {"type": "string", "enum": list(vocab.RULE_TYPES)},
            "conditions": {
                "type": "array",
                "items": {"type": "string", "enum": [c.name for c in conditions]},
                "minItems": limits.min_conditions,
                "maxItems": limits.max_conditions,
            },
        },
        "required": ["action", "speed", "type", "conditions"],
        "additionalProperties": False,
    }
    return {
        "type": "object",
        "properties": {
            "rules": {"type": "array", "items": rule, "minItems": limits.min_rules, "maxItems": limits.max_rules}
        },
        "required": ["rules"],
        "additionalProperties": False,
    }


def _gbnf_alternatives(words) -> str:
    return " | ".join(json.dumps(w) for w in words)


def _nested_optional(item: str, sep: str, at_least: int, at_most: int) -> str:
    """GBNF for at_least..at_most `item`s joined by `sep`, without {m,n} (older llama.cpp lacks it)."""
    tail = ""
    for _ in range(at_most - max(at_least, 1)):
        tail = f"({sep} {item}{' ' + tail if tail else ''})?"
    head = " ".join([item] + [f"{sep} {item}"] * (max(at_least, 1) - 1))
    return f"{head} {tail}".strip()


def rule_grammar(conditions, limits: Limits = Limits()) -> str:
    """GBNF grammar of an answer: one `suggestion(...) :- cond, cond.` line per rule."""
    conds = _nested_optional("cond", '", "', limits.min_conditions, limits.max_conditions)
    body = f'" :- " {conds}'
    if limits.min_conditions == 0:
        body = f"({body})?"
    lines = [
        "# Generated by nsjax.reasoning.extractors.llm_common.rule_grammar; edit conditions.json instead.",
        "root ::= " + _nested_optional("rule", '"\\n"', limits.min_rules, limits.max_rules),
        f'rule ::= "suggestion(" head ", " type ")" {body} "."',
        # emergency_stop means speed zero (the validator rejects anything else): say so in the grammar.
        'head ::= "emergency_stop, zero" | action ", " speed',
        "action ::= " + _gbnf_alternatives(a for a in vocab.ACTIONS if a != "emergency_stop"),
        "speed ::= " + _gbnf_alternatives(vocab.SPEEDS),
        "type ::= " + _gbnf_alternatives(vocab.RULE_TYPES),
        "cond ::= " + _gbnf_alternatives(c.name for c in conditions),
    ]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------
# Parsing answers


def _clean(text: str) -> str:
    text = _THINK_RE.sub("", text)  # Qwen3-style reasoning before the answer
    return _FENCE_RE.sub("", text)


def _check_item(action, speed, type_, conds, table, limits: Limits) -> tuple[RuleSpec | None, str | None]:
    if action not in vocab.ACTIONS:
        return None, f"unknown action {action!r}"
    if speed not in vocab.SPEEDS:
        return None, f"unknown speed {speed!r}"
    if type_ not in vocab.RULE_TYPES:
        return None, f"unknown rule type {type_!r}"
    if action == "emergency_stop" and speed != "zero":
        return None, f"emergency_stop must have speed zero, not {speed}"
    if not isinstance(conds, (list, tuple)) or not all(isinstance(c, str) for c in conds):
        return None, "conditions is not a list of names"
    unknown = [c for c in conds if c not in table]
    if unknown:
        return None, f"unknown conditions {unknown}"
    conds = tuple(dict.fromkeys(conds))  # repeated condition: same rule
    if not limits.min_conditions <= len(conds) <= limits.max_conditions:
        return None, f"{len(conds)} conditions, allowed {limits.min_conditions}..{limits.max_conditions}"
    n_obj = sum(object_literals(table[c]) for c in conds)
    if n_obj > limits.max_object_literals:
        return None, f"{n_obj} object literals, allowed {limits.max_object_literals}"
    return RuleSpec(action, speed, type_, conds), None


def _json_items(text: str) -> tuple[list | None, bool]:
    """Rule dicts of a JSON answer; salvages complete items from cut-off JSON. DuplicateKeyError when an
    object of the answer names a key twice (json would keep the last copy: the answer is ambiguous)."""
    start = text.find("{")
    if start >= 0:
        try:
            obj, _ = io.json_decoder().raw_decode(text, start)
            if isinstance(obj, dict) and isinstance(obj.get("rules"), list):
                return obj["rules"], False
            if isinstance(obj, dict) and "action" in obj:
                pass  # a bare rule object: fall through to the scan
        except (json.JSONDecodeError, RecursionError):  # RecursionError: nested deeper than json follows
            pass
    items, decoder = [], io.json_decoder()
    for m in re.finditer(r"\{", text):
        try:
            obj, _ = decoder.raw_decode(text, m.start())
        except (json.JSONDecodeError, RecursionError):
            continue
        if isinstance(obj, dict) and "action" in obj and "rules" not in obj:
            items.append(obj)
    return (items, True) if items else (None, False)


def parse_rules(
    text: str, table: dict[str, Condition], limits: Limits = Limits(), *, expect: str = "any"
) -> ParseResult:
    """Rules in a model answer (JSON per the schema, or `suggestion(...)` lines).

    expect: "json", "dsl" or "any" (JSON first, then lines). Never raises on
    bad text: unusable rules land in `dropped` with a reason.
    """
    text = text or ""
    specs, dropped, seen = [], [], set()
    if len(text) > MAX_ANSWER_CHARS:  # bounded before any pattern sees it
        dropped.append(
            {
                "item": text[MAX_ANSWER_CHARS : MAX_ANSWER_CHARS + 80],
                "reason": f"answer of {len(text)} characters: parsed up to {MAX_ANSWER_CHARS}",
            }
        )
        text = text[:MAX_ANSWER_CHARS]
    text = _clean(text)

    def keep(spec, reason, item):
        if spec is None:
            dropped.append({"item": item, "reason": reason})
        elif spec in seen:
            dropped.append({"item": item, "reason": "duplicate rule"})
        elif len(specs) >= limits.max_rules:
            dropped.append({"item": item, "reason": f"more than max_rules={limits.max_rules}"})
        else:
            seen.add(spec)
            specs.append(spec)

    if expect in ("json", "any"):
        try:
            items, truncated = _json_items(text)
        except io.DuplicateKeyError as e:
            dropped.append({"item": text[:200], "reason": f"{e} in the JSON answer (ambiguous): answer refused"})
            return ParseResult([], dropped, "json")
        if items is not None:
            for item in items:
                if not isinstance(item, dict):
                    keep(None, "rule is not an object", item)
                    continue
                extra = set(item) - {"action", "speed", "type", "conditions"}
                if extra:
                    keep(None, f"unknown fields {sorted(extra)}", item)
                    continue
                spec, reason = _check_item(
                    item.get("action"), item.get("speed"), item.get("type"), item.get("conditions", []), table, limits
                )
                keep(spec, reason, item)
            return ParseResult(specs, dropped, "json", truncated)
    if expect in ("dsl", "any"):
        found, truncated = False, False
        lines = [ln for ln in text.splitlines() if ln.strip()]
        for i, line in enumerate(lines):
            if "suggestion" not in line:
                continue
            found = True
            m = _DSL_RE.search(line)
            if not m:
                if i == len(lines) - 1 and not line.rstrip().endswith("."):
                    truncated = True  # cut off by max_tokens, not a malformed rule
                    continue
                keep(None, "not of the form suggestion(A, S, T) :- cond, ... .", line.strip())
                continue
            conds = [c.strip() for c in (m.group(4) or "").split(",") if c.strip()]
            spec, reason = _check_item(m.group(1), m.group(2), m.group(3), conds, table, limits)
            keep(spec, reason, line.strip())
        if found:
            return ParseResult(specs, dropped, "dsl", truncated)
    return ParseResult([], dropped, "none")


# --------------------------------------------------------------------------
# Prompts


def read_prompt_file(path: str | pathlib.Path) -> str:
    path = pathlib.Path(path)
    try:
        return path.read_text()
    except FileNotFoundError:
        raise LLMConfigError(f"prompt file not found: {path}") from None


def _substitute(template: str, values: dict, where: str) -> str:
    try:
        return string.Template(template).substitute(values)
    except KeyError as e:
        raise LLMConfigError(f"{where}: unknown placeholder ${e.args[0]} (known: {sorted(values)})") from None
    except ValueError as e:
        raise LLMConfigError(f"{where}: bad placeholder: {e} (write $$ for a literal $)") from None


def _fmt(x, unit: str = "") -> str:
    return "unknown" if x is None else f"{x}{unit}"


def build_messages(
    scene: dict,
    facts: str,
    conditions,
    *,
    output_format: str,
    limits: Limits = Limits(),
    system_file: str | pathlib.Path = SYSTEM_FILE,
    user_file: str | pathlib.Path = USER_FILE,
    max_fact_lines: int = 80,
) -> list[dict]:
    """Chat messages for one frame.

    The system message holds everything constant across frames (task,
    vocabulary, condition table, answer format), so servers that reuse the
    prompt prefix (llama.cpp) process it once; the user message holds the
    frame's facts and ego state.
    output_format: "json" or "dsl" - which answer format the prompt asks for.
    max_fact_lines: facts beyond this many lines are cut (a count is kept),
      bounding prompt time (~4 ms per token on 2 cores for a 135M model).
    """
    if output_format not in FORMAT_FILES:
        raise LLMConfigError(f"output_format must be one of {sorted(FORMAT_FILES)}, got {output_format!r}")
    cond_lines = "\n".join(f"- {c.name}: {c.description}" for c in conditions)
    shared = {
        "actions": ", ".join(vocab.ACTIONS),
        "speeds": ", ".join(vocab.SPEEDS),
        "rule_types": ", ".join(vocab.RULE_TYPES),
        "conditions": cond_lines,
        "min_rules": str(limits.min_rules),
        "max_rules": str(limits.max_rules),
        "max_conditions": str(limits.max_conditions),
    }
    fmt_file = FORMAT_FILES[output_format]
    shared["format"] = _substitute(read_prompt_file(fmt_file), shared, str(fmt_file)).strip()
    system = _substitute(read_prompt_file(system_file), shared, str(system_file)).strip()

    fact_lines = [ln for ln in (facts or "").splitlines() if ln.strip()]
    if len(fact_lines) > max_fact_lines:
        omitted = len(fact_lines) - max_fact_lines
        fact_lines = fact_lines[:max_fact_lines] + [f"% ... {omitted} more facts omitted"]
    ego = scene.get("ego", {}) if isinstance(scene, dict) else {}
    mp = scene.get("map", {}) if isinstance(scene, dict) else {}
    objects = scene.get("objects", []) if isinstance(scene, dict) else []
    user_values = dict(
        shared,
        facts="\n".join(fact_lines) if fact_lines else "% (no facts)",
        ego_speed=_fmt(ego.get("speed"), " m/s"),
        command=_fmt(ego.get("command")),
        speed_limit=_fmt(mp.get("speed_limit"), " m/s"),
        num_objects=str(len(objects) if isinstance(objects, list) else 0),
    )
    user = _substitute(read_prompt_file(user_file), user_values, str(user_file)).strip()
    return [{"role": "system", "content": system}, {"role": "user", "content": user}]


def prompt_hash(messages, constraint: str, model: str, params: dict) -> str:
    """Content address of a request: same hash, same answer distribution (for the cache)."""
    blob = json.dumps(
        {"messages": messages, "constraint": constraint, "model": model, "params": params},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def write_prompt_artifacts(conditions=None, limits: Limits = Limits(), out_dir=PROMPTS_DIR) -> list[pathlib.Path]:
    """(Re)writes rules.schema.json and rules.gbnf from the vocabulary and condition table."""
    conditions = conditions or load_conditions()
    out_dir = pathlib.Path(out_dir)
    written = []
    for name, text in (
        (SCHEMA_FILE.name, json.dumps(rule_schema(conditions, limits), indent=2) + "\n"),
        (GRAMMAR_FILE.name, rule_grammar(conditions, limits)),
    ):
        path = out_dir / name
        tmp = path.with_name(f".{name}.tmp")
        tmp.write_text(text)
        tmp.replace(path)  # atomic: a reader never sees half a grammar
        written.append(path)
    return written


def check_conditions_with_clingo(conditions) -> None:
    """Compiles and grounds every condition once in clingo (syntax and variable safety).

    Raises LLMConfigError naming the first condition clingo rejects.
    """
    import clingo

    for c in conditions:
        text = compile_rule(RuleSpec("keep_lane", "current", "comfort", (c.name,)), {c.name: c})
        messages = []
        ctl = clingo.Control(["--warn=none"], logger=lambda code, msg: messages.append(msg.strip()))
        try:
            ctl.add("base", [], text)
            ctl.ground([("base", [])])
        except RuntimeError as e:
            detail = "; ".join(messages) or str(e)
            raise LLMConfigError(f"condition {c.name!r}: clingo rejects {text!r}: {detail}") from None


if __name__ == "__main__":  # python -m nsjax.reasoning.extractors.llm_common
    for p in write_prompt_artifacts():
        print(f"wrote {p}")
