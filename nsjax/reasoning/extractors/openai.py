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
the server still fails, or its answer holds no usable rule, the extraction
has no rules and the reason in `Extraction.fallback`; the Reasoner then
decides with its fallback extractor (`reasoning.fallback_extractor`,
`template` by default) and keeps the reason in the trace.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
import socket
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from typing import ClassVar

from nsjax.reasoning.extractors import llm_common as lc
from nsjax.reasoning.extractors.llm_base import (
    CompletionError,
    LLMExtractor,
    LLMSettings,
    message_text,
    require,
    shared_settings,
)

SERVERS = ("openai", "ollama", "vllm", "vllm_legacy", "llamacpp", "llama_cpp_python")
CONSTRAINTS = ("json_schema", "grammar", "none")
_RETRY_STATUS = frozenset({408, 429, 500, 502, 503, 504})
_MAX_BACKOFF_S = 8.0  # s, cap on one backoff sleep
# Circuit breaker: after this many frames in a row whose request failed, stop calling the server for
# BREAKER_COOLDOWN_S (those frames fall back at once), then try one frame again. An unreachable server
# otherwise costs every frame its retries and backoff (a 6,019-frame store: ~2.5 h of 1.5 s waits).
BREAKER_FAILURES = 3
BREAKER_COOLDOWN_S = 60.0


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


def _read_by(resp, deadline: float, url: str, timeout_s: float, chunk: int = 65536) -> bytes:
    """The response body, read in chunks until `deadline` (time.monotonic()): each read waits at most the time
    left (a server trickling a byte at a time cannot hold the request past its deadline); ServerError after."""
    sock = getattr(getattr(getattr(resp, "fp", None), "raw", None), "_sock", None)
    parts = []
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise ServerError(f"timeout after {timeout_s} s (answer incomplete): {url}", retryable=True)
        if sock is not None:
            sock.settimeout(left)
        block = resp.read1(chunk) if hasattr(resp, "read1") else resp.read(chunk)
        if not block:
            return b"".join(parts)
        parts.append(block)


def http_json(url: str, body: dict | None, *, timeout_s: float, headers: dict | None = None) -> dict:
    """POSTs (or GETs, when body is None) JSON and returns the decoded answer; raises ServerError. `timeout_s`
    bounds the whole request (connecting, the headers, every byte of the body), not each socket read."""
    deadline = time.monotonic() + timeout_s
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(
        url,
        data=data,
        headers={"Content-Type": "application/json", "Accept": "application/json", **(headers or {})},
        method="GET" if body is None else "POST",
    )
    try:
        with _opener(url).open(req, timeout=timeout_s) as resp:
            raw = _read_by(resp, deadline, url, timeout_s)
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
    except TimeoutError:
        raise ServerError(f"timeout after {timeout_s} s: {url}", retryable=True) from None
    except (ConnectionError, OSError) as e:  # reset or closed mid-answer
        raise ServerError(f"connection failed: {url}: {e}", retryable=True) from None
    try:
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        snippet = raw[:120].decode(errors="replace")
        raise ServerError(f"answer from {url} is not JSON: {snippet!r}", retryable=False) from None


@dataclasses.dataclass(frozen=True, kw_only=True)
class OpenAISettings(LLMSettings):
    """Settings of `OpenAIExtractor`: the shared `LLMSettings` and the `reasoning.llm.openai` sub-section.

    Attributes:
      base_url: the OpenAI-compatible API root (".../v1"), kept without a trailing "/".
      model: model id sent with each request; "" = the first id GET /models lists.
      server: which server it is (one of SERVERS): decides where the constraint goes (module table).
      constraint: json_schema | grammar | none.
      timeout_s: s, bound on one whole request (connecting, headers and every byte of the answer).
      max_retries: retries after the first try of a request, on refused / time-out / HTTP 408, 429, 5xx (>= 0).
      backoff_s: s, delay before the first retry, doubled per retry (capped at 8 s) (>= 0).
      api_key_env: name of an environment variable holding a bearer token; "" = none.
      extra_body: JSON object merged into every request body (from llm.openai.extra_body_json).
    """

    SECTION: ClassVar[str] = "reasoning.llm.openai"
    CONSTRAINTS: ClassVar[tuple[str, ...]] = CONSTRAINTS
    _NUMBERS: ClassVar[dict] = {**LLMSettings._NUMBERS, "max_retries": int, "backoff_s": float}

    base_url: str = "http://127.0.0.1:8080/v1"
    model: str = ""
    server: str = "llamacpp"
    constraint: str = "json_schema"
    timeout_s: float = 30.0
    max_retries: int = 2
    backoff_s: float = 0.5
    api_key_env: str = ""
    extra_body: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "base_url", self.base_url.rstrip("/"))
        object.__setattr__(self, "extra_body", dict(self.extra_body or {}))  # a copy: the caller's dict may change
        super().__post_init__()

    def check(self) -> None:
        require(self.server in SERVERS, self.key("server"), f"one of {SERVERS}", self.server)
        super().check()
        require(self.max_retries >= 0, self.key("max_retries"), ">= 0", self.max_retries)
        require(self.backoff_s >= 0, self.key("backoff_s"), ">= 0", self.backoff_s)

    @classmethod
    def from_config(cls, llm) -> OpenAISettings:
        """From the `llm` config section (`llm_config.get_llm_section()`)."""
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
            **shared_settings(llm),
        )


class OpenAIExtractor(LLMExtractor):
    """Scene rules from an OpenAI-compatible chat server, with retries; a failure is recorded, not raised.

    Built from `OpenAISettings` (`settings`, default all defaults), any of
    whose fields a keyword argument of the same name replaces. The pipeline
    around the completion call is `LLMExtractor`'s.
    """

    name = "openai"
    settings: OpenAISettings

    def __init__(self, settings: OpenAISettings | None = None, **overrides):
        settings = OpenAISettings(**overrides) if settings is None else dataclasses.replace(settings, **overrides)
        self._init_prompts(settings)
        self.fields = constraint_fields(settings.server, settings.constraint, schema=self.schema, grammar=self.grammar)
        self._resolved_model: str | None = settings.model or None
        self._failures, self._open_until, self._last_error = 0, 0.0, ""

    @classmethod
    def from_config(cls, llm) -> OpenAIExtractor:
        """From the `llm` config section (`llm_config.get_llm_section()`)."""
        return cls(OpenAISettings.from_config(llm))

    @property
    def model(self) -> str:
        """The configured model id ("" = the server's first); precompute's cache key with `prompt_hash`."""
        return self.settings.model

    @property
    def source(self) -> str:
        return f"openai:{self._resolved_model or self.model or 'unknown'}"

    @property
    def prompt_hash(self) -> str:
        """Hash of everything but the frame that shapes an answer (precompute's cache key, with `model`)."""
        params = {k: v for k, v in self.request_body([], self.model).items() if k not in ("messages", "model")}
        model = self.model or f"first model of {self.settings.base_url}"
        return self.static_prompt_hash(params, model)

    # -- requests ---------------------------------------------------------

    def _headers(self) -> dict:
        key = os.environ.get(self.settings.api_key_env, "") if self.settings.api_key_env else ""
        return {"Authorization": f"Bearer {key}"} if key else {}

    def _with_retries(self, call, attempts: list) -> object:
        last = None
        for attempt in range(self.settings.max_retries + 1):
            t0 = time.perf_counter()
            try:
                out = call()
                attempts.append({"ok": True, "ms": round((time.perf_counter() - t0) * 1e3, 1)})
                return out
            except ServerError as e:
                last = e
                attempts.append({"ok": False, "error": str(e), "ms": round((time.perf_counter() - t0) * 1e3, 1)})
                if not e.retryable or attempt == self.settings.max_retries:
                    break
                time.sleep(min(self.settings.backoff_s * 2**attempt, _MAX_BACKOFF_S))
        raise last

    def _model_name(self, attempts: list) -> str:
        if self._resolved_model:
            return self._resolved_model
        answer = self._with_retries(
            lambda: http_json(
                f"{self.settings.base_url}/models", None, timeout_s=self.settings.timeout_s, headers=self._headers()
            ),
            attempts,
        )
        try:
            self._resolved_model = str(answer["data"][0]["id"])
        except (KeyError, IndexError, TypeError):
            raise ServerError(f"{self.settings.base_url}/models lists no model", retryable=False) from None
        return self._resolved_model

    def request_body(self, messages: list[dict], model: str) -> dict:
        body = {
            "model": model,
            "messages": messages,
            **self.settings.sampling(),
            "stream": False,
        }
        body.update(self.fields)
        body.update(self.settings.extra_body)
        return body

    # -- the interface ----------------------------------------------------

    def frame_meta(self, messages: list[dict]) -> dict:
        return {
            "server": self.settings.server,
            "constraint": self.constraint,
            "base_url": self.settings.base_url,
            "attempts": [],
        }

    def _breaker_open(self) -> str | None:
        """Why the circuit is open (no request is sent), or None."""
        if time.monotonic() < self._open_until:
            return (
                f"circuit open: {self._failures} frames in a row failed (last: {self._last_error}); the server "
                f"is tried again in {self._open_until - time.monotonic():.0f} s"
            )
        return None

    def _record(self, error: str | None) -> None:
        """Counts consecutive failed frames; opens the circuit (saying so once, on stderr) at BREAKER_FAILURES."""
        if error is None:
            self._failures = 0
            return
        self._failures += 1
        self._last_error = error[:200]
        if self._failures >= BREAKER_FAILURES:
            self._open_until = time.monotonic() + BREAKER_COOLDOWN_S
            if self._failures == BREAKER_FAILURES:
                print(
                    f"nsjax: LLM server {self.settings.base_url} failed {self._failures} frames in a row ({self._last_error}); "
                    f"frames fall back to the fallback extractor without calling it for {BREAKER_COOLDOWN_S:.0f} s "
                    "at a time",
                    file=sys.stderr,
                    flush=True,
                )

    def complete(self, messages: list[dict], meta: dict) -> tuple[str, dict]:
        attempts = meta["attempts"]
        why = self._breaker_open()
        if why is not None:
            raise CompletionError(why)
        try:
            text, answer = self._complete(messages, meta, attempts)
        except CompletionError as e:
            self._record(str(e))
            raise
        self._record(None)
        return text, answer

    def _complete(self, messages: list[dict], meta: dict, attempts: list) -> tuple[str, dict]:
        try:
            model = self._model_name(attempts)
            body = self.request_body(messages, model)
            params = {k: v for k, v in body.items() if k not in ("messages", "model")}
            params["conditions"] = lc.conditions_digest(self.conditions)
            meta.update(model=model, prompt_hash=lc.prompt_hash(messages, self.constraint, model, params))
            answer = self._with_retries(
                lambda: http_json(
                    f"{self.settings.base_url}/chat/completions",
                    body,
                    timeout_s=self.settings.timeout_s,
                    headers=self._headers(),
                ),
                attempts,
            )
            return message_text(answer), answer
        except (ServerError, CompletionError) as e:
            raise CompletionError(f"server failed: {e}") from e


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
