"""The judge server speaks the OpenAI chat-completions API for any Backend (raw HTTP and the openai client)."""

from __future__ import annotations

import base64
import io
import json
import re
import threading
from pathlib import Path

import httpx
import numpy as np
import openai
import pytest
from PIL import Image

from assets.curation.backend import (
    BackendError,
    JudgeAnswer,
    JudgeRequest,
    decode_data_url,
    parse_answer,
    png_data_url,
)
from assets.curation.openai_backend import response_format
from assets.curation.queries import LIBRARY
from models.judge.questions import SUPPORTED
from models.judge.server import JudgeServer, answer_content, free_text_content

DOCS = Path(__file__).resolve().parents[3] / "docs"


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


# -- free-text questions, as a user of the official client asks them --------------------------------


def _frames() -> list[np.ndarray]:
    """Three frames from the round-trip fixture's grid (red top-left pixel: PixelJudge's cue in frame 0)."""
    grid = _request().images[0]
    return [grid, np.roll(grid, 1, axis=1), np.roll(grid, 2, axis=1)]


def _jpeg_data_url(image: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=95)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode()


def _ask(text: str) -> list[dict]:
    """A system prompt and one user message: the text, then the frames (the first PNG, the others JPEG)."""
    f = _frames()
    urls = [png_data_url(f[0]), _jpeg_data_url(f[1]), _jpeg_data_url(f[2])]
    content = [{"type": "text", "text": text}] + [{"type": "image_url", "image_url": {"url": u}} for u in urls]
    return [{"role": "system", "content": "You are a helpful assistant."}, {"role": "user", "content": content}]


@pytest.fixture(scope="module")
def client(judge_server):
    server, _ = judge_server
    return openai.OpenAI(base_url=server.base_url, api_key="x", max_retries=0)


def test_plain_question_gets_a_yes_or_no_verdict(judge_server, client):
    _, judge = judge_server
    r = client.chat.completions.create(
        model="pixel-judge-v0", messages=_ask("Did the robot complete the task 'pick up the red cube'?")
    )
    content = r.choices[0].message.content
    assert r.object == "chat.completion" and r.model == "pixel-judge-v0" and r.choices[0].finish_reason == "stop"
    first, how = content.split("\n")
    assert first == "Yes: the robot completed the task (p = 0.93). pixel 230,5,9"
    assert how.startswith("Answered as task_success:") and '"pick up the red cube"' in how
    assert parse_answer(content, "yesno") == 1.0
    got = judge.seen[-1]
    assert (got.question, got.kind, got.instruction, got.layout) == (
        LIBRARY["task_success"].question,
        "yesno",
        "pick up the red cube",
        "stream",
    )
    sent = [p["image_url"]["url"] for p in _ask("")[1]["content"][1:]]
    assert len(got.images) == 3 and np.array_equal(got.images[0], _frames()[0])  # the PNG exactly
    assert all(np.array_equal(g, decode_data_url(u)) for g, u in zip(got.images[1:], sent[1:]))  # the JPEGs' pixels

    no = client.chat.completions.create(
        model="pixel-judge-v0", messages=_ask("Did the robot complete the task 'pick up the blue cube'?")
    )
    assert no.choices[0].message.content.startswith("No: the robot did not complete the task (p = 0.04).")
    structured = client.chat.completions.create(
        model="pixel-judge-v0",
        messages=_ask("Did the robot complete the task 'pick up the red cube'?"),
        response_format=response_format("yesno"),
    )
    doc = json.loads(structured.choices[0].message.content)
    assert (doc["answer"], doc["probability"]) == ("yes", 0.93) and "task_success" in doc["reason"]


def test_failure_question_is_answered_turned_round(judge_server, client):
    content = (
        client.chat.completions.create(model="m", messages=_ask("Did the robot fail the task 'pick up the red cube'?"))
        .choices[0]
        .message.content
    )
    assert content.startswith("No: the robot did not fail the task (it completed it) (p = 0.07).")
    assert "Answered as task_failure" in content and "(turned round)" in content


def test_instruction_from_the_request_metadata_and_a_graded_question(judge_server, client):
    _, judge = judge_server
    r = client.chat.completions.create(
        model="m",
        messages=_ask("Did the robot complete the task?"),
        metadata={"instruction": "put the red block in the bin"},
    )
    assert r.choices[0].message.content.startswith("Yes: the robot completed the task")
    assert judge.seen[-1].instruction == "put the red block in the bin"
    score = client.chat.completions.create(model="m", messages=_ask(LIBRARY["visual_clarity"].question))
    assert score.choices[0].message.content.split("\n")[0] == "Score: 9.0 / 10. red channel 230"
    assert judge.seen[-1].kind == "score" and judge.seen[-1].instruction == ""


def test_free_text_content_leads_with_the_verdict_and_drops_a_restated_one():
    from models.judge.questions import BY_NAME, Match

    success = Match(BY_NAME["task_success"], "push it", 1.0, "Did the robot complete the task?")
    text = free_text_content(JudgeAnswer(0.87, "Yes, the task is completed. (p = 0.87)"), success, False)
    assert text.split("\n") == [
        "Yes: the robot completed the task (p = 0.87).",
        'Answered as task_success: "Did the robot complete the instructed task successfully?" for the '
        'instruction "push it" (question similarity 1.00).',
    ]
    failure = Match(BY_NAME["task_failure"], "push it", 0.74, "Did the robot fail?")
    assert free_text_content(JudgeAnswer(0.87, "cube moved"), failure, False).startswith(
        "No: the robot did not fail the task (it completed it) (p = 0.13). cube moved\n"
    )
    doc = json.loads(free_text_content(JudgeAnswer(0.87, "cube moved"), failure, True))
    assert (doc["answer"], doc["probability"]) == ("no", 0.13) and doc["reason"].startswith(
        "The robot did not fail the task (it completed it). cube moved Answered as task_failure"
    )
    scene = Match(BY_NAME["scene_complexity"], "", 0.91, "How cluttered is the scene?")
    assert free_text_content(JudgeAnswer(0.75, "Score: 7.5 / 10"), scene, False).split("\n")[0] == "Score: 7.5 / 10."
    assert json.loads(free_text_content(JudgeAnswer(0.75, "Score: 7.5 / 10"), scene, True))["score"] == 7.5


def test_free_text_without_frames_is_400_listing_the_questions(judge_server):
    server, _ = judge_server
    r = _post(server, {"model": "m", "messages": [{"role": "user", "content": "Did the robot complete the task?"}]})
    assert r.status_code == 400
    err = r.json()["error"]
    assert err["code"] == "unsupported_question" and "no image" in err["message"]
    assert all(s.question in err["message"] for s in SUPPORTED)


@pytest.mark.slow
def test_a_paraphrase_is_the_same_query(judge_server, client):
    _, judge = judge_server
    content = (
        client.chat.completions.create(
            model="m", messages=_ask("Did the robot succeed at the task 'pick up the red cube'?")
        )
        .choices[0]
        .message.content
    )
    assert content.startswith("Yes: the robot completed the task (p = 0.93).")
    assert "Answered as task_success" in content
    assert (judge.seen[-1].question, judge.seen[-1].instruction) == (
        LIBRARY["task_success"].question,
        "pick up the red cube",
    )


@pytest.mark.slow
def test_an_unrelated_question_is_400_listing_the_questions(client):
    with pytest.raises(openai.BadRequestError) as e:
        client.chat.completions.create(model="m", messages=_ask("what is the capital of France?"))
    assert e.value.status_code == 400 and e.value.code == "unsupported_question"
    assert all(s.question in e.value.message for s in SUPPORTED)


@pytest.mark.slow
def test_questions_either_side_of_the_threshold(client):
    # measured: 0.61 to the calibration anchors (answered), 0.59 to the task-relevance question (refused)
    near = client.chat.completions.create(model="m", messages=_ask("Is the camera pose correct?"))
    assert near.choices[0].message.content.startswith("No: the camera calibration is wrong (p = 0.04).")  # no "red"
    assert "Answered as calibration_correct" in near.choices[0].message.content
    with pytest.raises(openai.BadRequestError, match="similarity 0.59 < 0.6"):
        client.chat.completions.create(model="m", messages=_ask("How fast did the robot move?"))


def test_served_embedded_judge_model_id_is_the_one_the_docs_name(tmp_path):
    """`xembody serve-judge` loads the trained judge from its folder; its /v1/models id is what
    docs/curation.md (and the README) tell users to pass as --model, and a plain question gets a verdict."""
    from models.encoders.scene import TASK_KINDS
    from models.judge.model import Criteria, EmbeddedJudge

    EmbeddedJudge(Criteria({t: 0.15 for t in TASK_KINDS}, 0.1)).save(tmp_path)
    judge = EmbeddedJudge.load(tmp_path)  # as cmd_serve_judge does
    with JudgeServer(judge) as server:
        c = openai.OpenAI(base_url=server.base_url, api_key="x", max_retries=0)
        (served,) = [m.id for m in c.models.list()]
        content = (
            c.chat.completions.create(
                model=served, messages=_ask("Did the robot complete the task 'pick up the red cube'?")
            )
            .choices[0]
            .message.content
        )
        assert re.match(r"(Yes: the robot completed|No: the robot did not complete) the task \(p = [\d.]+\)\.", content)
        with pytest.raises(openai.BadRequestError, match="cannot answer from frames alone"):
            c.chat.completions.create(model=served, messages=_ask("Is the camera calibration correct?"))
    for doc in (DOCS / "curation.md", DOCS.parent / "README.md"):
        named = set(re.findall(r"xembody-judge-v\d+", doc.read_text()))
        assert named == {served}, f"{doc.name} names {sorted(named)}; the server lists {served!r}"
