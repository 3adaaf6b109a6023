"""A judge backend over the OpenAI-compatible chat-completions API (vLLM, SGLang, Ollama, serve-judge).

``OpenAIBackend(OpenAIConfig(base_url="http://127.0.0.1:8000/v1", model=...))`` posts each
``JudgeRequest`` as one user message (text, then the images as PNG data URLs) to
``{base_url}/chat/completions`` and reads ``choices[0].message.content`` with ``parse_answer``.

Transient faults (connection refused, timeouts, HTTP 5xx and 429, a malformed body or an answer
with no verdict) are retried with capped exponential backoff; other 4xx are not. What is left
after the retries is raised as ``BackendError`` whose ``kind`` is one of ``server_down``,
``timeout``, ``http_5xx``, ``http_4xx``, ``malformed``, ``unparseable``. A server that rejects
``response_format`` is asked again in plain text, and this backend stops sending it.
"""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass

import httpx

from assets.curation.backend import BackendError, JudgeAnswer, JudgeRequest, parse_answer

LOCAL_BASE_URL = "http://127.0.0.1:8000/v1"  # `xembody serve-judge` and most local OpenAI-compatible servers


@dataclass(frozen=True)
class OpenAIConfig:
    base_url: str  # e.g. LOCAL_BASE_URL
    model: str
    api_key_env: str = "OPENAI_API_KEY"  # unset or empty: no Authorization header (local servers)
    timeout_s: float = 30.0
    max_retries: int = 3  # attempts = 1 + max_retries
    backoff_s: float = 0.5  # sleep before retry k (1-based): backoff_s * 2**(k-1), at most backoff_cap_s
    backoff_cap_s: float = 8.0
    max_concurrency: int = 4  # requests in flight at once from one backend object
    structured: bool = True  # ask for a JSON answer through response_format json_schema
    temperature: float = 0.0
    max_tokens: int | None = None  # None: the server's default


class _Fault(Exception):
    """One failed attempt: its BackendError kind, whether another attempt may help, what happened."""

    def __init__(self, kind: str, detail: str, retry: bool = True):
        super().__init__(detail)
        self.kind, self.retry = kind, retry


def response_format(kind: str) -> dict:
    """The json_schema response_format of a yes/no or score answer."""
    if kind == "yesno":
        name, key, value = "judge_yesno", "answer", {"type": "string", "enum": ["yes", "no"]}
    else:
        name, key, value = "judge_score", "score", {"type": "number", "minimum": 0, "maximum": 10}
    schema = {
        "type": "object",
        "properties": {key: value, "reason": {"type": "string"}},
        "required": [key, "reason"],
        "additionalProperties": False,
    }
    return {"type": "json_schema", "json_schema": {"name": name, "strict": True, "schema": schema}}


class OpenAIBackend:
    """``Backend`` over HTTP; safe to call from several threads (at most ``max_concurrency`` at once)."""

    name = "openai"

    def __init__(self, config: OpenAIConfig):
        if config.max_concurrency < 1 or config.max_retries < 0:
            raise ValueError("max_concurrency must be >= 1 and max_retries >= 0")
        self.config = config
        self.model = config.model
        self.base_url = config.base_url.rstrip("/")
        self._structured = config.structured
        self._slots = threading.BoundedSemaphore(config.max_concurrency)
        key = os.environ.get(config.api_key_env, "")
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        # The pool is wider than the semaphore, so a request waits for a slot, never for a connection.
        n = config.max_concurrency + 2
        self._client = httpx.Client(
            timeout=config.timeout_s,
            headers=headers,
            limits=httpx.Limits(max_connections=n, max_keepalive_connections=n),
        )

    @property
    def structured(self) -> bool:
        """Whether requests still carry response_format (False after the server rejected it)."""
        return self._structured

    def answer(self, request: JudgeRequest) -> JudgeAnswer:
        attempts = 1 + self.config.max_retries
        fault: _Fault | None = None
        for attempt in range(attempts):
            if attempt:
                time.sleep(min(self.config.backoff_cap_s, self.config.backoff_s * 2 ** (attempt - 1)))
            try:
                with self._slots:
                    content = self._complete(request)
                try:
                    return JudgeAnswer(parse_answer(content, request.kind), content)
                except ValueError as e:
                    raise _Fault("unparseable", f"the answer has no verdict: {e}") from e
            except _Fault as f:
                fault = f
                if not f.retry:
                    break
        assert fault is not None
        n = attempt + 1
        raise BackendError(
            f"judge server {self.base_url} (model {self.model!r}): {fault} [{n} attempt{'s' * (n > 1)}]", fault.kind
        )

    def list_models(self) -> list[str]:
        """The model ids the server lists at GET /models (one attempt; BackendError on failure)."""
        try:
            body = self._json(self._send("GET", "/models"))
            return [str(m["id"]) for m in body["data"]]
        except (KeyError, TypeError) as e:
            raise BackendError(f"judge server {self.base_url}: /models is not a model list ({e!r})", "malformed") from e
        except _Fault as f:
            raise BackendError(f"judge server {self.base_url}: {f}", f.kind) from f

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> OpenAIBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- one attempt -------------------------------------------------------------------------

    def _complete(self, request: JudgeRequest) -> str:
        payload: dict = {
            "model": self.model,
            "messages": request.to_messages(),
            "temperature": self.config.temperature,
        }
        if self.config.max_tokens is not None:
            payload["max_tokens"] = self.config.max_tokens
        structured = self._structured
        if structured:
            payload["response_format"] = response_format(request.kind)
        r = self._send("POST", "/chat/completions", payload, allow=(400, 422) if structured else ())
        if r.status_code in (400, 422):
            if not _mentions_response_format(r.text):
                raise _Fault("http_4xx", f"HTTP {r.status_code}: {_snippet(r.text)}", retry=False)
            self._structured = False  # this server cannot do structured output: plain text from now on
            del payload["response_format"]
            r = self._send("POST", "/chat/completions", payload)
        body = self._json(r)
        try:
            content = body["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError) as e:
            raise _Fault("malformed", f"the response has no choices[0].message.content: {_snippet(r.text)}") from e
        if not isinstance(content, str):
            raise _Fault("malformed", f"choices[0].message.content is {type(content).__name__}, not text")
        return content

    def _send(self, method: str, path: str, payload: dict | None = None, allow: tuple[int, ...] = ()) -> httpx.Response:
        url = self.base_url + path
        try:
            r = self._client.request(method, url, json=payload)
        except httpx.TimeoutException as e:
            raise _Fault("timeout", f"no answer within {self.config.timeout_s:g} s ({type(e).__name__})") from e
        except httpx.ConnectError as e:
            raise _Fault("server_down", f"cannot connect to {url} ({e})") from e
        except httpx.TransportError as e:
            raise _Fault("server_down", f"the connection to {url} failed ({type(e).__name__}: {e})") from e
        if r.status_code in allow or r.status_code < 400:
            return r
        if r.status_code >= 500:
            raise _Fault("http_5xx", f"HTTP {r.status_code} from {path}: {_snippet(r.text)}")
        if r.status_code == 429:
            raise _Fault("http_4xx", f"HTTP 429 (rate limited) from {path}: {_snippet(r.text)}")
        raise _Fault("http_4xx", f"HTTP {r.status_code} from {path}: {_snippet(r.text)}", retry=False)

    @staticmethod
    def _json(r: httpx.Response) -> dict:
        try:
            body = r.json()
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise _Fault("malformed", f"the response body is not JSON: {_snippet(r.text)}") from e
        if not isinstance(body, dict):
            raise _Fault("malformed", f"the response body is not a JSON object: {_snippet(r.text)}")
        return body


def _mentions_response_format(text: str) -> bool:
    t = text.lower()
    return "response_format" in t or "json_schema" in t


def _snippet(text: str, n: int = 200) -> str:
    text = " ".join(text.split())
    return text if len(text) <= n else text[:n] + "..."
