"""The judge server speaks the OpenAI chat-completions API for any Backend (raw HTTP and the openai client)."""

from __future__ import annotations

import json
import threading

import httpx
import numpy as np
import openai
import pytest

from assets.curation.backend import BackendError, JudgeAnswer, JudgeRequest, parse_answer
from assets.curation.openai_backend import response_format
from models.judge.server import JudgeServer, answer_content


class PixelJudge:
    """Yes (p 0.93) when the instruction says "red" and pixel (0, 0) is red; a score is that pixel's red / 25.5."""

    name = "pixel"
    model = "pixel-judge-v0"

    def __init__(self, fail: Exception | None = None):
        self.fail = fail
        self.seen: list[JudgeRequest] = []
        self.lock = threading.Lock()

    def answer(self, request: JudgeRequest) -> JudgeAnswer:
        with self.lock:
            self.seen.append(request)
        if self.fail is not None:
            raise self.fail
        r, g, b = (int(c) for c in request.images[0][0, 0])
        if request.kind == "score":
            return JudgeAnswer(r / 255.0, f"red channel {r}")
        yes = "red" in request.instruction and r > 200 and g < 50 and b < 50
        return JudgeAnswer(0.93 if yes else 0.04, f"pixel {r},{g},{b}")


def _request(kind="yesno", layout="tile") -> JudgeRequest:
    grid = np.random.default_rng(1).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    grid[0, 0] = (230, 5, 9)
    ctx = {"n_frames": 6, "grid": [2, 3], "fps": 10.0, "camera": "wrist"}
    return JudgeRequest(
        "Was the task completed successfully?", kind, "put the red block in the bin", layout, [grid], ctx
    )


def _post(server: JudgeServer, body, **kw) -> httpx.Response:
    kw = {"json": body} if body is not None else kw
    return httpx.post(server.base_url + "/chat/completions", timeout=10, **kw)


@pytest.fixture(scope="module")
def judge_server():
    judge = PixelJudge()
    with JudgeServer(judge) as server:
        yield server, judge


def test_models_and_free_port(judge_server):
    server, _ = judge_server
    assert server.base_url.startswith("http://127.0.0.1:") and server.base_url.endswith("/v1")
    assert server.port != 0
    body = httpx.get(server.base_url + "/models").json()
    assert body["object"] == "list" and [m["id"] for m in body["data"]] == ["pixel-judge-v0"]
    with JudgeServer(PixelJudge()) as other:
        assert other.port != server.port


def test_round_trip_keeps_every_field_and_pixel(judge_server):
    server, judge = judge_server
    sent = _request()
    r = _post(server, {"model": "pixel-judge-v0", "messages": sent.to_messages()})
    assert r.status_code == 200
    body = r.json()
    assert (
        body["object"] == "chat.completion" and body["model"] == "pixel-judge-v0" and body["id"].startswith("chatcmpl-")
    )
    (choice,) = body["choices"]
    assert choice["index"] == 0 and choice["finish_reason"] == "stop" and choice["message"]["role"] == "assistant"
    assert set(body["usage"]) == {"prompt_tokens", "completion_tokens", "total_tokens"}
    assert choice["message"]["content"] == "Yes. (p = 0.93) pixel 230,5,9"
    got = judge.seen[-1]
    assert (got.question, got.kind, got.instruction, got.layout, got.context) == (
        sent.question,
        sent.kind,
        sent.instruction,
        sent.layout,
        sent.context,
    )
    assert np.array_equal(got.images[0], sent.images[0]) and got.images[0].dtype == np.uint8


@pytest.mark.parametrize("kind", ["yesno", "score"])
def test_structured_and_plain_content(judge_server, kind):
    server, _ = judge_server
    messages = _request(kind).to_messages()
    plain = _post(server, {"model": "m", "messages": messages}).json()["choices"][0]["message"]["content"]
    structured = _post(server, {"model": "m", "messages": messages, "response_format": response_format(kind)})
    content = structured.json()["choices"][0]["message"]["content"]
    if kind == "yesno":
        assert plain.startswith("Yes. (p = 0.93)")
        assert json.loads(content) == {"answer": "yes", "probability": 0.93, "reason": "pixel 230,5,9"}
        assert (parse_answer(plain, kind), parse_answer(content, kind)) == (1.0, 0.93)
    else:
        assert plain == "Score: 9.0 / 10. red channel 230"
        assert json.loads(content) == {"score": round(2300 / 255, 4), "reason": "red channel 230"}
        assert parse_answer(plain, kind) == 0.9 and parse_answer(content, kind) == pytest.approx(230 / 255, abs=1e-5)
    json_object = _post(server, {"model": "m", "messages": messages, "response_format": {"type": "json_object"}})
    assert json.loads(json_object.json()["choices"][0]["message"]["content"])  # JSON too


def test_answer_content_no_verdict():
    assert answer_content(JudgeAnswer(0.2, "  "), "yesno", False) == "No. (p = 0.20)"
    assert json.loads(answer_content(JudgeAnswer(0.5, "tie"), "yesno", True))["answer"] == "yes"


def test_official_openai_client_works_unmodified(judge_server):
    server, _ = judge_server
    client = openai.OpenAI(base_url=server.base_url, api_key="x", max_retries=0)
    assert [m.id for m in client.models.list()] == ["pixel-judge-v0"]
    plain = client.chat.completions.create(model="pixel-judge-v0", messages=_request().to_messages(), temperature=0)
    assert plain.choices[0].message.content.startswith("Yes.") and plain.choices[0].finish_reason == "stop"
    structured = client.chat.completions.create(
        model="pixel-judge-v0", messages=_request("score").to_messages(), response_format=response_format("score")
    )
    assert json.loads(structured.choices[0].message.content)["score"] == pytest.approx(9.0196, abs=1e-3)
    with pytest.raises(openai.BadRequestError) as e:
        client.chat.completions.create(model="pixel-judge-v0", messages=[{"role": "user", "content": "hello"}])
    assert "Question" in e.value.message


@pytest.mark.parametrize(
    "body, needle",
    [
        ({"model": "m"}, "messages"),
        ({"model": "m", "messages": []}, "messages"),
        ({"model": "m", "messages": [{"role": "user", "content": "hi"}]}, "Question"),
        ([1, 2], "JSON object"),
        (
            {
                "messages": [
                    {
                        "role": "user",
                        "content": [
                            {"type": "text", "text": "Question: ok?"},
                            {"type": "image_url", "image_url": {"url": "http://example.com/x.png"}},
                        ],
                    }
                ]
            },
            "data URL",
        ),
        ({"messages": _request().to_messages(), "stream": True}, "streaming"),
    ],
)
def test_malformed_request_is_400(judge_server, body, needle):
    server, _ = judge_server
    r = _post(server, body)
    assert r.status_code == 400
    err = r.json()["error"]
    assert err["type"] == "invalid_request_error" and needle in err["message"]


def test_non_json_body_is_400(judge_server):
    server, _ = judge_server
    r = _post(server, None, content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 400 and "not JSON" in r.json()["error"]["message"]


@pytest.mark.parametrize(
    "fail, code",
    [(BackendError("GPU fell off", "oom"), "oom"), (ValueError("bad logits"), None), (KeyError("k"), None)],
)
def test_backend_failure_is_500(fail, code):
    with JudgeServer(PixelJudge(fail=fail)) as server:
        r = _post(server, {"model": "m", "messages": _request().to_messages()})
    assert r.status_code == 500
    err = r.json()["error"]
    assert err["type"] == "server_error" and err["code"] == code and "the judge backend failed" in err["message"]


def test_server_stops_on_exit():
    with JudgeServer(PixelJudge()) as server:
        url = server.base_url
        assert httpx.get(url + "/models").status_code == 200
    with pytest.raises(httpx.ConnectError):
        httpx.get(url + "/models")
    with pytest.raises(RuntimeError):
        _ = server.base_url
