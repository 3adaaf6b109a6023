"""Any judge ``Backend`` behind an OpenAI-compatible HTTP API (``xembody serve-judge``).

``GET /v1/models`` lists the backend's model; ``POST /v1/chat/completions`` reads the messages
back into a ``JudgeRequest`` (``JudgeRequest.from_messages``), asks the backend and answers with a
``chat.completion`` object. With a ``response_format`` of type json_schema or json_object the
content is JSON (``{"answer": "yes", "probability": 0.93, "reason": ...}`` or
``{"score": 7.3, "reason": ...}``), otherwise text ("Yes. (p = 0.93) ...", "Score: 7.3 / 10. ...");
``parse_answer`` reads either. A request that cannot be read is a 400, a backend that fails a
500, both with an OpenAI-style error object.

A request without that protocol's ``Question: ...`` line is a free-text question, as a user of any
OpenAI client asks it: the last user message's text and the images of the user messages (the
frames in time order). ``models/judge/questions.py`` reads it as the nearest supported query (the
instruction from the quoted task text, else ``metadata.instruction``, else the question); the
content starts with the verdict ("Yes: the robot completed the task (p = 0.93). ...") and says
how the question was read. A question near no supported query is a 400 that lists them.

``JudgeServer(backend)`` runs the server in a background thread (127.0.0.1, a free port by
default) for tests and in-process use; ``serve_forever`` runs it in the foreground.
"""

from __future__ import annotations

import json
import re
import socket
import threading
import time
import uuid
from functools import lru_cache

import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from assets.curation.backend import (
    Backend,
    BackendError,
    JudgeAnswer,
    JudgeRequest,
    has_question_line,
    user_content,
)
from assets.curation.queries import LIBRARY
from models.judge.questions import Match, QuestionMap, UnsupportedQuestion, listed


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


def _own_reason(text: str) -> str:
    """The backend's reason unless it only restates a verdict or a score ("Yes, the task is
    completed. (p = 0.93)", "Score: 7.5 / 10")."""
    rest = re.sub(r"\(p = [\d.]+\)", "", text).strip()
    return "" if not rest or re.match(r"\W*(yes|no|score)\b", rest, re.I) else rest


def free_text_content(answer: JudgeAnswer, match: Match, structured: bool) -> str:
    """The content of an answer to a free-text question: the verdict first ("Yes: the robot completed
    the task (p = 0.93). <reason>", or the score), then a line saying how the question was read."""
    s, how, reason = match.supported, match.describe(), _own_reason(answer.text)
    if s.kind != "yesno":
        if structured:
            return json.dumps({"score": round(10.0 * float(answer.value), 4), "reason": f"{reason} {how}".strip()})
        return f"{answer_content(JudgeAnswer(answer.value, reason), 'score', False)}\n{how}"
    p = 1.0 - float(answer.value) if s.negated else float(answer.value)
    verdict = "yes" if p >= 0.5 else "no"
    statement = s.yes if verdict == "yes" else s.no
    if structured:
        text = " ".join(filter(None, [f"{statement[0].upper()}{statement[1:]}.", reason, how]))
        return json.dumps({"answer": verdict, "probability": round(p, 6), "reason": text})
    return f"{verdict.capitalize()}: {statement} (p = {p:.2f}).{f' {reason}' if reason else ''}\n{how}"


def _free_text(
    backend: Backend, body: dict, messages: list[dict], questions: QuestionMap
) -> tuple[JudgeRequest, Match] | tuple[int, dict]:
    """The request a free-text question asks, or the 400 that says why there is none."""
    answers = getattr(backend, "answerable", None)
    supported = listed(list(answers) if answers is not None else None)
    try:
        texts, images = user_content(messages)
    except Exception as e:  # a bad data URL, an image PIL cannot read, a part that is not an object
        return 400, error_body(f"cannot read the judge request: {e}", "invalid_request_error")
    question = next(
        (" ".join(t.strip() for t in parts if t.strip()) for parts in reversed(texts) if any(t.strip() for t in parts)),
        "",
    )
    if not question or not images:
        what = "no question text" if not question else "no image"
        return 400, error_body(
            f"cannot read the judge request: it has no 'Question: ...' line (the structured prompt) and {what}; "
            f"send the frames as image_url data URLs with one of these questions:\n{supported}",
            "invalid_request_error",
            "unsupported_question",
        )
    meta = body.get("metadata")
    instruction = (
        meta.get("instruction") if isinstance(meta, dict) and isinstance(meta.get("instruction"), str) else None
    )
    try:
        match = questions.match(question, instruction, list(answers) if answers is not None else None)
    except UnsupportedQuestion as e:
        return 400, error_body(str(e), "invalid_request_error", "unsupported_question")
    except Exception as e:  # the sentence encoder failed to load or run
        return 500, error_body(f"cannot read free-text questions: {type(e).__name__}: {e}", "server_error")
    s = match.supported
    request = JudgeRequest(
        LIBRARY[s.condition].question, s.kind, match.instruction, "stream", images, {"n_frames": len(images)}
    )
    return request, match


def chat_completion(backend: Backend, body: object, questions: QuestionMap | None = None) -> tuple[int, dict]:
    """(HTTP status, JSON body) of one chat-completions request body; runs the backend in this thread.
    ``questions`` reads free-text questions (default: one shared ``QuestionMap``)."""
    if not isinstance(body, dict):
        return 400, error_body("the request body must be a JSON object", "invalid_request_error")
    messages = body.get("messages")
    if not isinstance(messages, list) or not messages or not all(isinstance(m, dict) for m in messages):
        return 400, error_body("'messages' must be a non-empty list of message objects", "invalid_request_error")
    if body.get("stream"):
        return 400, error_body("streaming is not supported by the judge server", "invalid_request_error")
    fmt = body.get("response_format")
    structured = isinstance(fmt, dict) and fmt.get("type") in ("json_schema", "json_object")
    match: Match | None = None
    if has_question_line(messages):
        try:
            request = JudgeRequest.from_messages(messages)
        except Exception as e:  # a bad data URL, an image PIL cannot read
            return 400, error_body(f"cannot read the judge request: {e}", "invalid_request_error")
    else:
        read = _free_text(backend, body, messages, questions or _default_questions())
        if isinstance(read[0], int):
            return read
        request, match = read
    try:
        answer = backend.answer(request)
        content = (
            answer_content(answer, request.kind, structured)
            if match is None
            else free_text_content(answer, match, structured)
        )
    except BackendError as e:
        if match is not None and e.kind == "unsupported":  # the question, not the server, is at fault
            return 400, error_body(f"{e}; {match.describe()}", "invalid_request_error", "unsupported_question")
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


@lru_cache(maxsize=1)
def _default_questions() -> QuestionMap:
    return QuestionMap()


def make_app(backend: Backend, questions: QuestionMap | None = None) -> FastAPI:
    """The FastAPI app serving ``backend``; requests run in worker threads, so the backend must be thread-safe.
    ``questions`` reads free-text questions (default: one shared ``QuestionMap``, MiniLM loaded on first use)."""
    questions = questions or _default_questions()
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
        status, out = await run_in_threadpool(chat_completion, backend, body, questions)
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
    # Load the sentence encoder for free-text questions now, not on the first one (10-60 s).
    threading.Thread(target=_default_questions().warm, name="judge-questions", daemon=True).start()
    uvicorn.Server(uvicorn.Config(make_app(backend), log_level="info", lifespan="off")).run(sockets=[sock])
