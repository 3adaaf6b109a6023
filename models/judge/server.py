"""Any judge ``Backend`` behind an OpenAI-compatible HTTP API (``xembody serve-judge``).

``GET /v1/models`` lists the backend's model; ``POST /v1/chat/completions`` reads the messages
back into a ``JudgeRequest`` (``JudgeRequest.from_messages``), asks the backend and answers with a
``chat.completion`` object. With a ``response_format`` of type json_schema or json_object the
content is JSON (``{"answer": "yes", "probability": 0.93, "reason": ...}`` or
``{"score": 7.3, "reason": ...}``), otherwise text ("Yes. (p = 0.93) ...", "Score: 7.3 / 10. ...");
``parse_answer`` reads either. A request that cannot be read is a 400, a backend that fails a
500, both with an OpenAI-style error object.

``JudgeServer(backend)`` runs the server in a background thread (127.0.0.1, a free port by
default) for tests and in-process use; ``serve_forever`` runs it in the foreground.
"""

from __future__ import annotations

import json
import socket
import threading
import time
import uuid

import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from assets.curation.backend import Backend, BackendError, JudgeAnswer, JudgeRequest


def error_body(message: str, type_: str, code: str | None = None) -> dict:
    """The OpenAI error object: ``{"error": {"message", "type", "param", "code"}}``."""
    return {"error": {"message": message, "type": type_, "param": None, "code": code}}


def answer_content(answer: JudgeAnswer, kind: str, structured: bool) -> str:
    """The message content of an answer: JSON when structured, a verdict-first sentence otherwise."""
    v, reason = float(answer.value), answer.text.strip()
    if kind == "yesno":
        verdict = "yes" if v >= 0.5 else "no"
        if structured:
            return json.dumps({"answer": verdict, "probability": round(v, 6), "reason": reason})
        return f"{verdict.capitalize()}. (p = {v:.2f}) {reason}".strip()
    if structured:
        return json.dumps({"score": round(10.0 * v, 4), "reason": reason})
    return f"Score: {10.0 * v:.1f} / 10. {reason}".strip()


def chat_completion(backend: Backend, body: object) -> tuple[int, dict]:
    """(HTTP status, JSON body) of one chat-completions request body; runs the backend in this thread."""
    if not isinstance(body, dict):
        return 400, error_body("the request body must be a JSON object", "invalid_request_error")
    messages = body.get("messages")
    if not isinstance(messages, list) or not messages or not all(isinstance(m, dict) for m in messages):
        return 400, error_body("'messages' must be a non-empty list of message objects", "invalid_request_error")
    if body.get("stream"):
        return 400, error_body("streaming is not supported by the judge server", "invalid_request_error")
    fmt = body.get("response_format")
    structured = isinstance(fmt, dict) and fmt.get("type") in ("json_schema", "json_object")
    try:
        request = JudgeRequest.from_messages(messages)
    except Exception as e:  # a missing Question line, a bad data URL, an image PIL cannot read
        return 400, error_body(f"cannot read the judge request: {e}", "invalid_request_error")
    try:
        answer = backend.answer(request)
        content = answer_content(answer, request.kind, structured)
    except BackendError as e:
        return 500, error_body(f"the judge backend failed: {e}", "server_error", e.kind)
    except Exception as e:
        return 500, error_body(f"the judge backend failed: {type(e).__name__}: {e}", "server_error")
    return 200, {
        "id": f"chatcmpl-{uuid.uuid4().hex}",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": backend.model,
        "choices": [
            {
                "index": 0,
                "message": {"role": "assistant", "content": content},
                "logprobs": None,
                "finish_reason": "stop",
            }
        ],
        "usage": {"prompt_tokens": 0, "completion_tokens": len(content.split()), "total_tokens": len(content.split())},
    }


def make_app(backend: Backend) -> FastAPI:
    """The FastAPI app serving ``backend``; requests run in worker threads, so the backend must be thread-safe."""
    app = FastAPI(title="xembody judge", docs_url=None, redoc_url=None, openapi_url=None)

    @app.get("/v1/models")
    def models() -> dict:
        entry = {"id": backend.model, "object": "model", "created": 0, "owned_by": getattr(backend, "name", "xembody")}
        return {"object": "list", "data": [entry]}

    @app.post("/v1/chat/completions")
    async def completions(request: Request) -> JSONResponse:
        try:
            body = json.loads(await request.body())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            return JSONResponse(error_body(f"the request body is not JSON: {e}", "invalid_request_error"), 400)
        status, out = await run_in_threadpool(chat_completion, backend, body)
        return JSONResponse(out, status)

    return app


def _bind(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.set_inheritable(True)
    return sock


def _url(host: str, port: int) -> str:
    return f"http://{f'[{host}]' if ':' in host else host}:{port}/v1"


class JudgeServer:
    """``with JudgeServer(backend) as s: ... s.base_url ...``: the API in a background thread.

    ``port=0`` picks a free port; ``base_url`` carries the bound one. ``app`` serves another
    FastAPI app instead of ``make_app(backend)`` (tests use it for misbehaving servers)."""

    def __init__(
        self,
        backend: Backend | None,
        host: str = "127.0.0.1",
        port: int = 0,
        app: FastAPI | None = None,
        grace_s: float = 1.0,
    ):
        if app is None and backend is None:
            raise ValueError("JudgeServer needs a backend or an app")
        self.app = app if app is not None else make_app(backend)
        self.host, self.port, self.grace_s = host, port, grace_s
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    @property
    def base_url(self) -> str:
        if self._server is None:
            raise RuntimeError("the judge server is not running")
        return _url(self.host, self.port)

    def start(self, timeout_s: float = 10.0) -> JudgeServer:
        sock = _bind(self.host, self.port)
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(
            self.app, log_level="warning", lifespan="off", timeout_graceful_shutdown=self.grace_s, access_log=False
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [sock]}, name=f"judge-server:{self.port}", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                sock.close()
                raise RuntimeError(f"the judge server did not start on {self.host}:{self.port}")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        if self._server is None or self._thread is None:
            return
        self._server.should_exit = True
        self._thread.join(self.grace_s + 5.0)
        if self._thread.is_alive():  # a handler that never returns: drop the connections
            self._server.force_exit = True
            self._thread.join(5.0)
        self._server = self._thread = None

    def __enter__(self) -> JudgeServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def serve_forever(backend: Backend, host: str = "127.0.0.1", port: int = 8000) -> None:
    """Serve ``backend`` in the foreground until interrupted, after printing its base URL."""
    sock = _bind(host, port)
    print(f"judge server: {_url(host, sock.getsockname()[1])} (model {backend.model!r})", flush=True)
    uvicorn.Server(uvicorn.Config(make_app(backend), log_level="info", lifespan="off")).run(sockets=[sock])
