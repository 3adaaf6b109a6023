"""parse_answer reads verbose model replies; JudgeRequest survives the trip through chat messages."""

from __future__ import annotations

import numpy as np
import pytest

from assets.curation.backend import JudgeRequest, decode_data_url, parse_answer, png_data_url


@pytest.mark.parametrize(
    "text, value",
    [
        ("Yes", 1.0),
        ("no.", 0.0),
        ("**Yes** - the cube is in the bin.", 1.0),
        ("No, the gripper never closes on the cube.", 0.0),
        ("The arm reaches the cube and lifts it. Yes, the task is completed.", 1.0),
        ("The task was not completed.", 0.0),
        ("The task was not completed successfully.", 0.0),
        ("The task wasn't completed.", 0.0),
        ("The task isn\u2019t completed.", 0.0),
        ("The robot failed to place the cube.", 0.0),
        ("The gripper did not slip; the task is completed successfully.", 1.0),
        ('{"answer": "yes", "reason": "placed"}', 1.0),
        ('{"answer": "No", "reason": "it was not completed"}', 0.0),
        ('{"answer": true}', 1.0),
        ('Sure: {"answer": "no", "probability": 0.25}', 0.25),
        ('{"probability": 1.7}', 1.0),
    ],
)
def test_parse_yesno(text, value):
    assert parse_answer(text, "yesno") == value


@pytest.mark.parametrize(
    "text, value",
    [
        ("7/10", 0.7),
        ("Score: 7.3 / 10. The cube slips once.", 0.73),
        ("I would rate it 8 out of 10.", 0.8),
        ("In frame 3 the gripper closes late. Score: 7/10", 0.7),
        ("Frames 2 and 4 look fine. Score: 6", 0.6),
        ("10", 1.0),
        ('{"score": 4, "reason": "frame 9 is blurry"}', 0.4),
        ('{"score": 12}', 1.0),
        ("Out of 42 frames, about 5 are good", 0.5),
    ],
)
def test_parse_score(text, value):
    assert parse_answer(text, "score") == pytest.approx(value)


@pytest.mark.parametrize(
    "text, kind",
    [
        ("the weather is nice", "yesno"),
        ("", "yesno"),
        ("{}", "yesno"),
        ("the weather is nice", "score"),
        ("42", "score"),
    ],
)
def test_parse_garbage_raises(text, kind):
    with pytest.raises(ValueError):
        parse_answer(text, kind)


@pytest.mark.parametrize("layout, kind", [("tile", "yesno"), ("stream", "score")])
def test_messages_round_trip(layout, kind):
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (9, 13, 3), dtype=np.uint8) for _ in range(1 if layout == "tile" else 3)]
    context = {"n_frames": 6, "grid": [2, 3], "fps": 15.0, "note": 'a "quoted" word'} if layout == "tile" else {}
    req = JudgeRequest("Is the cube in the bin?", kind, 'put the "red" cube in the bin', layout, images, context)
    messages = req.to_messages()
    assert messages[0]["role"] == "user" and messages[0]["content"][0]["type"] == "text"
    assert all(p["image_url"]["url"].startswith("data:image/png;base64,") for p in messages[0]["content"][1:])
    back = JudgeRequest.from_messages(messages)
    assert (back.question, back.kind, back.instruction, back.layout, back.context) == (
        req.question,
        kind,
        req.instruction,
        layout,
        context,
    )
    assert len(back.images) == len(images) and all(np.array_equal(a, b) for a, b in zip(back.images, images))
    assert back.prompt() == req.prompt()


def test_from_messages_errors_and_plain_string_content():
    with pytest.raises(ValueError, match="Question"):
        JudgeRequest.from_messages([{"role": "user", "content": "hello"}])
    with pytest.raises(ValueError, match="data URL"):
        decode_data_url("http://example.com/x.png")
    req = JudgeRequest.from_messages(
        [{"role": "system", "content": "be terse"}, {"role": "user", "content": "Question: ok?"}]
    )
    assert (req.question, req.instruction, req.images, req.context) == ("ok?", "", [], {})
    rgba = np.zeros((2, 2, 3), np.uint8)
    assert np.array_equal(decode_data_url(png_data_url(rgba)), rgba)
