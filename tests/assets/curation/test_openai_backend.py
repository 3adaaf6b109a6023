"""OpenAIBackend against real local HTTP servers: the judge server, and small misbehaving apps."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.concurrency import run_in_threadpool

from assets.curation.backend import BackendError, JudgeAnswer, JudgeRequest
from assets.curation.openai_backend import OpenAIBackend, OpenAIConfig, response_format
from models.judge.server import JudgeServer, chat_completion


class RuleJudge:
    """Yes (p 0.9) when the instruction says "red", else no (p 0.1); a score is pixel (0, 0)'s red / 255."""

    name = "rules"
    model = "rule-judge-v0"

    def __init__(self, sleep_s: float = 0.0, fail: bool = False):
        self.sleep_s, self.fail = sleep_s, fail
        self.lock = threading.Lock()
        self.calls = self.in_flight = self.peak = 0
        self.seen: list[JudgeRequest] = []

    def answer(self, request: JudgeRequest) -> JudgeAnswer:
        with self.lock:
            self.calls += 1
            self.in_flight += 1
            self.peak = max(self.peak, self.in_flight)
            self.seen.append(request)
        try:
            time.sleep(self.sleep_s)
            if self.fail:
                raise BackendError("the model crashed", "test_crash")
            if request.kind == "score":
                return JudgeAnswer(float(request.images[0][0, 0, 0]) / 255.0, "judged by the first pixel")
            yes = "red" in request.instruction
            return JudgeAnswer(0.9 if yes else 0.1, "the instruction names red" if yes else "no red in it")
        finally:
            with self.lock:
                self.in_flight -= 1


def _request(instruction="pick up the red cube", kind="yesno", n=2) -> JudgeRequest:
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (12, 16, 3), dtype=np.uint8) for _ in range(n)]
    images[0][0, 0] = (204, 10, 20)
    return JudgeRequest("Was the task completed successfully?", kind, instruction, "stream", images, {"n_frames": n})


def _backend(url: str, **kw) -> OpenAIBackend:
    kw = {"max_retries": 2, "backoff_s": 0.01, "timeout_s": 5.0} | kw
    return OpenAIBackend(OpenAIConfig(base_url=url, model="rule-judge-v0", **kw))


def _app(handler) -> FastAPI:
    """An app whose /v1/chat/completions answers ``handler(body, headers) -> (status, dict | str)``."""
    app = FastAPI()

    @app.post("/v1/chat/completions")
    async def completions(request: Request):
        body = json.loads(await request.body())
        status, out = await run_in_threadpool(handler, body, dict(request.headers))
        return JSONResponse(out, status) if isinstance(out, dict) else PlainTextResponse(out, status)

    return app


def _completion(content) -> dict:
    return {
        "object": "chat.completion",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}}],
    }


def test_round_trip_structured_and_plain():
    judge = RuleJudge()
    with JudgeServer(judge) as server:
        for structured in (True, False):
            backend = _backend(server.base_url, structured=structured)
            yes, no = backend.answer(_request()), backend.answer(_request("pick up the blue cube"))
            score = backend.answer(_request(kind="score"))
            if structured:
                assert json.loads(yes.text) == {
                    "answer": "yes",
                    "probability": 0.9,
                    "reason": "the instruction names red",
                }
                assert (yes.value, no.value) == (0.9, 0.1)  # the probability travels in the JSON
                assert json.loads(score.text)["score"] == 8.0
            else:
                assert yes.text == "Yes. (p = 0.90) the instruction names red" and no.text.startswith("No.")
                assert (yes.value, no.value) == (1.0, 0.0)
                assert score.text.startswith("Score: 8.0 / 10.")
            assert score.value == pytest.approx(0.8)
            assert backend.structured is structured
    sent, got = _request(), judge.seen[0]
    assert (got.question, got.kind, got.instruction, got.layout, got.context) == (
        sent.question,
        sent.kind,
        sent.instruction,
        sent.layout,
        sent.context,
    )
    assert len(got.images) == 2 and all(np.array_equal(a, b) for a, b in zip(got.images, sent.images))


def test_list_models_and_api_key_header(monkeypatch):
    seen: list[dict] = []

    def handler(body, headers):
        seen.append(headers)
        return 200, _completion("Yes.")

    with JudgeServer(RuleJudge()) as server:
        assert _backend(server.base_url).list_models() == ["rule-judge-v0"]
    with JudgeServer(None, app=_app(handler)) as server:
        monkeypatch.delenv("XEMBODY_TEST_KEY", raising=False)
        _backend(server.base_url, api_key_env="XEMBODY_TEST_KEY").answer(_request())
        monkeypatch.setenv("XEMBODY_TEST_KEY", "sekrit")
        _backend(server.base_url, api_key_env="XEMBODY_TEST_KEY").answer(_request())
    assert "authorization" not in seen[0] and seen[1]["authorization"] == "Bearer sekrit"


def test_server_down_after_bounded_retries():
    with socket.socket() as s:  # bound, not listening: connections are refused
        s.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{s.getsockname()[1]}/v1"
        t0 = time.monotonic()
        with pytest.raises(BackendError) as e:
            _backend(url, max_retries=2).answer(_request())
    assert e.value.kind == "server_down"
    assert url in str(e.value) and "3 attempts" in str(e.value)
    assert time.monotonic() - t0 < 2.0
    with pytest.raises(BackendError) as e:
        _backend(url).list_models()
    assert e.value.kind == "server_down"


def test_timeout():
    judge = RuleJudge(sleep_s=0.8)
    with JudgeServer(judge) as server:
        t0 = time.monotonic()
        with pytest.raises(BackendError) as e:
            _backend(server.base_url, timeout_s=0.3, max_retries=1).answer(_request())
        elapsed = time.monotonic() - t0
    assert e.value.kind == "timeout" and "0.3 s" in str(e.value)
    assert judge.calls == 2 and elapsed < 1.5


def test_http_5xx_is_retried_then_raised():
    judge = RuleJudge(fail=True)
    with JudgeServer(judge) as server:
        with pytest.raises(BackendError) as e:
            _backend(server.base_url, max_retries=3).answer(_request())
    assert e.value.kind == "http_5xx" and "HTTP 500" in str(e.value) and "the model crashed" in str(e.value)
    assert judge.calls == 4  # 1 + max_retries, counted on the server


def test_transient_faults_then_success():
    calls = []

    def handler(body, headers):
        calls.append(1)
        if len(calls) == 1:
            return 503, {"error": {"message": "loading"}}
        if len(calls) == 2:
            return 429, {"error": {"message": "slow down"}}
        return 200, _completion("After looking at the frames: yes, the task is completed.")

    with JudgeServer(None, app=_app(handler)) as server:
        a = _backend(server.base_url, max_retries=2).answer(_request())
    assert a.value == 1.0 and len(calls) == 3


def test_other_4xx_is_not_retried():
    calls = []

    def handler(body, headers):
        calls.append(1)
        return 404, {"error": {"message": "model 'rule-judge-v0' not found"}}

    with JudgeServer(None, app=_app(handler)) as server:
        with pytest.raises(BackendError) as e:
            _backend(server.base_url, max_retries=3).answer(_request())
    assert e.value.kind == "http_4xx" and "not found" in str(e.value) and len(calls) == 1


@pytest.mark.parametrize(
    "reply, kind",
    [
        ((200, _completion("the weather is nice")), "unparseable"),
        ((200, _completion(None)), "malformed"),
        ((200, {"choices": []}), "malformed"),
        ((200, "<html>not json</html>"), "malformed"),
    ],
)
def test_bad_answers_are_retried_then_raised(reply, kind):
    calls = []

    def handler(body, headers):
        calls.append(1)
        return reply

    with JudgeServer(None, app=_app(handler)) as server:
        with pytest.raises(BackendError) as e:
            _backend(server.base_url, max_retries=2).answer(_request())
    assert e.value.kind == kind and len(calls) == 3


def test_server_without_response_format_falls_back_to_plain_text():
    judge, formats = RuleJudge(), []

    def handler(body, headers):
        formats.append(body.get("response_format"))
        if "response_format" in body:
            return 400, {
                "error": {"message": "Unsupported parameter: 'response_format'", "type": "invalid_request_error"}
            }
        return chat_completion(judge, body)

    with JudgeServer(None, app=_app(handler)) as server:
        backend = _backend(server.base_url, structured=True)
        first, second = backend.answer(_request()), backend.answer(_request("pick up the blue cube"))
    assert first.text.startswith("Yes.") and (first.value, second.value) == (1.0, 0.0)
    assert formats == [response_format("yesno"), None, None]  # rejected once, never sent again
    assert backend.structured is False


def test_concurrency_limit_is_respected():
    judge = RuleJudge(sleep_s=0.15)
    with JudgeServer(judge) as server:
        backend = _backend(server.base_url, max_concurrency=2)
        out: list[float] = []
        threads = [threading.Thread(target=lambda: out.append(backend.answer(_request()).value)) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert out == [0.9] * 8 and judge.calls == 8
    assert judge.peak == 2  # never more than max_concurrency in flight, and the limit is used


def test_response_format_schemas():
    yesno, score = response_format("yesno")["json_schema"]["schema"], response_format("score")["json_schema"]["schema"]
    assert yesno["properties"]["answer"]["enum"] == ["yes", "no"] and yesno["required"] == ["answer", "reason"]
    assert score["properties"]["score"] == {"type": "number", "minimum": 0, "maximum": 10}
    with pytest.raises(ValueError):
        OpenAIBackend(OpenAIConfig(base_url="http://127.0.0.1:1/v1", model="m", max_concurrency=0))
