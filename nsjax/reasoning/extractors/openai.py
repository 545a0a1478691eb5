"""Rule extractor over any OpenAI-compatible chat server (standard library only).

Works with vLLM, llama.cpp's `llama-server`, llama-cpp-python's server,
Ollama (e.g. serving Qwen3) and OpenAI itself. The answer is constrained to
the vocabulary by the server's structured-output feature, chosen by
`server` x `constraint`:

| server            | json_schema                               | grammar (GBNF)                   |
| ----------------- | ----------------------------------------- | -------------------------------- |
| openai, ollama    | response_format json_schema               | not supported                    |
| vllm              | response_format json_schema               | structured_outputs.grammar       |
| vllm_legacy       | response_format json_schema               | guided_grammar (vLLM < 0.10)     |
| llamacpp          | response_format json_schema               | grammar                          |
| llama_cpp_python  | response_format json_object + schema      | grammar                          |

(llama.cpp accepts a grammar or a JSON schema, never both; Qwen3's thinking
mode on vLLM supports only JSON schema / regex.) Transport failures,
time-outs and HTTP 408/429/5xx are retried with exponential backoff; when
the server still fails, or its answer holds no usable rule, the frame falls
back to another extractor (`template` by default) and the reason is
recorded in `Extraction.fallback`.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
import socket
import time
import urllib.error
import urllib.parse
import urllib.request

from nsjax.reasoning import config as rconfig, extractors as registry, validate
from nsjax.reasoning.extractors import llm_common as lc
from nsjax.reasoning.extractors.base import Extraction

SERVERS = ("openai", "ollama", "vllm", "vllm_legacy", "llamacpp", "llama_cpp_python")
CONSTRAINTS = ("json_schema", "grammar", "none")
_RETRY_STATUS = frozenset({408, 429, 500, 502, 503, 504})
_MAX_RAW_CHARS = 4000  # of the model's answer kept in the trace
_MAX_BACKOFF_S = 8.0  # s, cap on one backoff sleep
FROM_CONFIG = object()  # from_config(): take the fallback named in the config


class ServerError(Exception):
    """One failed request; `retryable` says whether trying again may help."""

    def __init__(self, message: str, *, retryable: bool):
        super().__init__(message)
        self.retryable = retryable


def constraint_fields(server: str, constraint: str, *, schema: dict, grammar: str) -> dict:
    """Request-body fields that constrain the answer on `server` (see the module table)."""
    if server not in SERVERS:
        raise lc.LLMConfigError(f"llm.openai.server must be one of {SERVERS}, got {server!r}")
    if constraint not in CONSTRAINTS:
        raise lc.LLMConfigError(f"llm.openai.constraint must be one of {CONSTRAINTS}, got {constraint!r}")
    if constraint == "none":
        return {}
    if constraint == "json_schema":
        if server == "llama_cpp_python":
            return {"response_format": {"type": "json_object", "schema": schema}}
        return {
            "response_format": {
                "type": "json_schema",
                "json_schema": {"name": "scene_rules", "strict": True, "schema": schema},
            }
        }
    if server in ("llamacpp", "llama_cpp_python"):
        return {"grammar": grammar}
    if server == "vllm":
        return {"structured_outputs": {"grammar": grammar}}
    if server == "vllm_legacy":
        return {"guided_grammar": grammar}
    raise lc.LLMConfigError(f"server {server!r} takes no GBNF grammar; use llm.openai.constraint='json_schema'")


def _is_loopback(url: str) -> bool:
    host = urllib.parse.urlsplit(url).hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _opener(url: str):
    # A proxy from the environment must not intercept a server on this machine.
    if _is_loopback(url):
        return urllib.request.build_opener(urllib.request.ProxyHandler({}))
    return urllib.request.build_opener()


def http_json(url: str, body: dict | None, *, timeout_s: float, headers: dict | None = None) -> dict:
    """POSTs (or GETs, when body is None) JSON and returns the decoded answer; raises ServerError."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(
        url,
        data=data,
        headers={"Content-Type": "application/json", "Accept": "application/json", **(headers or {})},
        method="GET" if body is None else "POST",
    )
    try:
        with _opener(url).open(req, timeout=timeout_s) as resp:
            raw = resp.read()
    except urllib.error.HTTPError as e:
        detail = e.read()[:300].decode(errors="replace") if e.fp else ""
        raise ServerError(f"HTTP {e.code} from {url}: {detail}", retryable=e.code in _RETRY_STATUS) from None
    except urllib.error.URLError as e:
        reason = e.reason
        if isinstance(reason, (TimeoutError, socket.timeout)):
            raise ServerError(f"timeout after {timeout_s} s: {url}", retryable=True) from None
        if isinstance(reason, ConnectionRefusedError):
            raise ServerError(f"connection refused: {url}", retryable=True) from None
        raise ServerError(f"cannot reach {url}: {reason}", retryable=True) from None
    except (TimeoutError, socket.timeout):
        raise ServerError(f"timeout after {timeout_s} s: {url}", retryable=True) from None
    except (ConnectionError, OSError) as e:  # reset or closed mid-answer
        raise ServerError(f"connection failed: {url}: {e}", retryable=True) from None
    try:
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        snippet = raw[:120].decode(errors="replace")
        raise ServerError(f"answer from {url} is not JSON: {snippet!r}", retryable=False) from None


def message_text(answer: dict) -> str:
    """The assistant text of a chat-completions answer; ServerError if it has none."""
    try:
        message = answer["choices"][0]["message"]
    except (KeyError, IndexError, TypeError):
        raise ServerError(f"answer has no choices[0].message: {str(answer)[:120]!r}", retryable=False) from None
    if not isinstance(message, dict):
        raise ServerError("answer message is not an object", retryable=False)
    content = message.get("content")
    if content is None:  # e.g. max_tokens spent inside a reasoning model's thinking
        return ""
    if not isinstance(content, str):
        raise ServerError("answer message content is not text", retryable=False)
    return content


class OpenAIExtractor:
    """Scene rules from an OpenAI-compatible chat server, with retries and a recorded fallback.

    Keyword-only settings mirror `llm_config.get_llm_section()` (see there for
    units); `fallback` is an extractor object, a registry name, or None.
    """

    name = "openai"

    def __init__(
        self,
        *,
        base_url: str = "http://127.0.0.1:8080/v1",
        model: str = "",
        server: str = "llamacpp",
        constraint: str = "json_schema",
        timeout_s: float = 30.0,
        max_retries: int = 2,
        backoff_s: float = 0.5,
        max_tokens: int = 128,
        temperature: float = 0.0,
        presence_penalty: float = 0.0,
        seed: int = 0,
        api_key_env: str = "",
        extra_body: dict | None = None,
        limits: lc.Limits = lc.Limits(),
        conditions_file: str = "",
        system_prompt_file: str = "",
        user_prompt_file: str = "",
        schema_file: str = "",
        grammar_file: str = "",
        max_fact_lines: int = 80,
        fallback="template",
    ):
        if timeout_s <= 0 or max_retries < 0 or backoff_s < 0 or max_tokens < 1:
            raise lc.LLMConfigError(
                f"llm.openai: need timeout_s > 0, max_retries >= 0, backoff_s >= 0, max_tokens >= 1 "
                f"(got {timeout_s}, {max_retries}, {backoff_s}, {max_tokens})"
            )
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.server = server
        self.constraint = constraint
        self.timeout_s = float(timeout_s)
        self.max_retries = int(max_retries)
        self.backoff_s = float(backoff_s)
        self.max_tokens = int(max_tokens)
        self.temperature = float(temperature)
        self.presence_penalty = float(presence_penalty)
        self.seed = int(seed)
        self.api_key_env = api_key_env
        self.extra_body = dict(extra_body or {})
        self.limits = limits
        self.max_fact_lines = int(max_fact_lines)
        self.system_prompt_file = system_prompt_file or lc.SYSTEM_FILE
        self.user_prompt_file = user_prompt_file or lc.USER_FILE
        self.conditions = lc.load_conditions(conditions_file or None)
        self.table = lc.condition_table(self.conditions)
        self.schema, self.grammar = load_constraints(self.conditions, limits, schema_file, grammar_file)
        self.output_format = "json" if constraint == "json_schema" else "dsl"
        self.fields = constraint_fields(server, constraint, schema=self.schema, grammar=self.grammar)
        check_prompt_files(self)
        self.fallback = fallback
        self._resolved_model: str | None = model or None

    @classmethod
    def from_config(cls, llm, *, fallback=FROM_CONFIG) -> "OpenAIExtractor":
        """From the `llm` config section (`llm_config.get_llm_section()`); fallback default: `llm.fallback`."""
        o = llm.openai
        return cls(
            base_url=o.base_url,
            model=o.model,
            server=o.server,
            constraint=o.constraint,
            timeout_s=o.timeout_s,
            max_retries=o.max_retries,
            backoff_s=o.backoff_s,
            api_key_env=o.api_key_env,
            extra_body=parse_extra_body(o.extra_body_json),
            schema_file=o.schema_file,
            grammar_file=o.grammar_file,
            **common_kwargs(llm),
            fallback=llm.fallback if fallback is FROM_CONFIG else fallback,
        )

    @property
    def source(self) -> str:
        return f"openai:{self._resolved_model or self.model or 'unknown'}"

    @property
    def prompt_hash(self) -> str:
        """Hash of everything but the frame that shapes an answer (precompute's cache key, with `model`)."""
        params = {k: v for k, v in self.request_body([], self.model).items() if k not in ("messages", "model")}
        model = self.model or f"first model of {self.base_url}"
        return static_prompt_hash(self, params, model)

    # -- requests ---------------------------------------------------------

    def _headers(self) -> dict:
        key = os.environ.get(self.api_key_env, "") if self.api_key_env else ""
        return {"Authorization": f"Bearer {key}"} if key else {}

    def _with_retries(self, call, attempts: list) -> object:
        last = None
        for attempt in range(self.max_retries + 1):
            t0 = time.perf_counter()
            try:
                out = call()
                attempts.append({"ok": True, "ms": round((time.perf_counter() - t0) * 1e3, 1)})
                return out
            except ServerError as e:
                last = e
                attempts.append({"ok": False, "error": str(e), "ms": round((time.perf_counter() - t0) * 1e3, 1)})
                if not e.retryable or attempt == self.max_retries:
                    break
                time.sleep(min(self.backoff_s * 2**attempt, _MAX_BACKOFF_S))
        raise last

    def _model_name(self, attempts: list) -> str:
        if self._resolved_model:
            return self._resolved_model
        answer = self._with_retries(
            lambda: http_json(f"{self.base_url}/models", None, timeout_s=self.timeout_s, headers=self._headers()),
            attempts,
        )
        try:
            self._resolved_model = str(answer["data"][0]["id"])
        except (KeyError, IndexError, TypeError):
            raise ServerError(f"{self.base_url}/models lists no model", retryable=False) from None
        return self._resolved_model

    def request_body(self, messages: list[dict], model: str) -> dict:
        body = {
            "model": model,
            "messages": messages,
            "max_tokens": self.max_tokens,
            "temperature": self.temperature,
            "presence_penalty": self.presence_penalty,
            "seed": self.seed,
            "stream": False,
        }
        body.update(self.fields)
        body.update(self.extra_body)
        return body

    # -- the interface ----------------------------------------------------

    def extract(self, scene: dict, facts: str) -> Extraction:
        t0 = time.perf_counter()
        messages = lc.build_messages(
            scene,
            facts,
            self.conditions,
            output_format=self.output_format,
            limits=self.limits,
            system_file=self.system_prompt_file,
            user_file=self.user_prompt_file,
            max_fact_lines=self.max_fact_lines,
        )
        attempts: list[dict] = []
        meta = {"server": self.server, "constraint": self.constraint, "base_url": self.base_url, "attempts": attempts}
        try:
            model = self._model_name(attempts)
            body = self.request_body(messages, model)
            params = {k: v for k, v in body.items() if k not in ("messages", "model")}
            params["conditions"] = lc.conditions_digest(self.conditions)
            meta.update(model=model, prompt_hash=lc.prompt_hash(messages, self.constraint, model, params))
            answer = self._with_retries(
                lambda: http_json(
                    f"{self.base_url}/chat/completions", body, timeout_s=self.timeout_s, headers=self._headers()
                ),
                attempts,
            )
            text = message_text(answer)
        except ServerError as e:
            return finish_with_fallback(self, scene, facts, f"server failed: {e}", meta, t0)
        meta["raw"] = text[:_MAX_RAW_CHARS]
        meta.update(answer_stats(answer))
        return finish_parsed(self, scene, facts, text, meta, t0)


# --------------------------------------------------------------------------
# Shared by both LLM extractors


def common_kwargs(llm) -> dict:
    """Constructor settings common to the LLM extractors, from the `llm` config section."""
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


def static_prompt_hash(extractor, params: dict, model: str) -> str:
    """Content hash of the constant prompt parts, constraint, sampling and condition table."""
    system = lc.build_messages(
        {}, "", extractor.conditions, output_format=extractor.output_format, limits=extractor.limits,
        system_file=extractor.system_prompt_file, user_file=extractor.user_prompt_file,
    )[0]
    user_template = {"role": "user-template", "content": lc.read_prompt_file(extractor.user_prompt_file)}
    params = dict(params, conditions=lc.conditions_digest(extractor.conditions), max_fact_lines=extractor.max_fact_lines)
    return lc.prompt_hash([system, user_template], extractor.constraint, model, params)


def check_prompt_files(extractor) -> None:
    """Builds one prompt so that a bad template fails at construction, not on every frame."""
    lc.build_messages(
        {},
        "",
        extractor.conditions,
        output_format=extractor.output_format,
        limits=extractor.limits,
        system_file=extractor.system_prompt_file,
        user_file=extractor.user_prompt_file,
    )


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


def parse_extra_body(text: str) -> dict:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise lc.LLMConfigError(f"llm.openai.extra_body_json is not JSON: {e}") from None
    if not isinstance(value, dict):
        raise lc.LLMConfigError("llm.openai.extra_body_json must be a JSON object")
    return value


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


def resolve_fallback(fallback):
    """An extractor object from `fallback` (object, registry name, or None)."""
    if fallback is None or hasattr(fallback, "extract"):
        return fallback
    return registry.create(fallback)


def finish_with_fallback(extractor, scene, facts, reason: str, meta: dict, t0: float) -> Extraction:
    """The fallback extractor's rules, with why the LLM was not used."""
    try:
        fb = resolve_fallback(extractor.fallback)
        extractor.fallback = fb  # resolve once
    except Exception as e:  # noqa: BLE001 - a missing fallback must not crash the frame
        fb, reason = None, f"{reason}; fallback {extractor.fallback!r} unavailable: {e}"
    if fb is not None:
        try:
            out = fb.extract(scene, facts)
            meta["fallback_source"] = out.source
            meta["fallback_meta"] = out.meta
            return Extraction(
                rules=list(out.rules),
                source=out.source,
                fallback=reason,
                elapsed_ms=(time.perf_counter() - t0) * 1e3,
                meta=meta,
            )
        except Exception as e:  # noqa: BLE001
            reason = f"{reason}; fallback {getattr(fb, 'name', fb)!r} failed: {e}"
    return Extraction(
        rules=[], source=extractor.source, fallback=reason, elapsed_ms=(time.perf_counter() - t0) * 1e3,
        meta=meta,
    )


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


_VALIDATION_CONFIG = None


def finish_parsed(extractor, scene, facts, text: str, meta: dict, t0: float) -> Extraction:
    """Parses a model answer; no usable rule means a recorded fallback."""
    parsed = lc.parse_rules(text, extractor.table, extractor.limits, expect="any")
    meta["parse"] = {
        "format": parsed.format,
        "attempted": parsed.attempted,
        "parsed": len(parsed.specs),
        "truncated": parsed.truncated,
        "dropped": parsed.dropped[:20],
    }
    if not parsed.specs:
        why = "no rule found" if parsed.format == "none" else f"0 of {parsed.attempted} rules usable"
        return finish_with_fallback(extractor, scene, facts, f"unparseable output: {why}", meta, t0)
    rules = lc.compile_rules(parsed.specs, extractor.table)
    rejected = prevalidate(rules)
    meta["parse"]["validator_rejected"] = rejected
    if len(rejected) == len(rules):
        why = "; ".join(sorted({r["reason"] for r in rejected}))[:300]
        return finish_with_fallback(extractor, scene, facts, f"no rule passed validation: {why}", meta, t0)
    return Extraction(
        rules=rules,
        source=extractor.source,
        fallback=None,
        elapsed_ms=(time.perf_counter() - t0) * 1e3,
        meta=dict(meta, specs=[dataclasses.asdict(s) for s in parsed.specs]),
    )
