"""The one interface every judge backend speaks: a question about some frames in, an answer out.

A ``JudgeRequest`` is what a vision-language model is shown: the prompt text (question,
instruction, layout and the recording's context lines) and the images (one tiled grid, or the
frames one by one). It converts to OpenAI chat-completion messages and back without loss, so the
embedded judge answers the same request in process and behind ``xembody serve-judge``.

A backend answers with a ``JudgeAnswer``: ``value`` in [0, 1] (the probability of "yes" for a
yes/no condition, the score for a graded one) and the text it said. A backend that cannot answer
raises ``BackendError``; the engine records it against the episode and goes on.
"""

from __future__ import annotations

import base64
import io
import json
import re
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from PIL import Image

CONTEXT_BEGIN = "<context>"
CONTEXT_END = "</context>"


class BackendError(RuntimeError):
    """A backend gave no usable answer (server down, timeout, 5xx, unparseable text)."""

    def __init__(self, message: str, kind: str = "backend_error"):
        super().__init__(message)
        self.kind = kind


@dataclass
class JudgeRequest:
    """One question about one episode's sampled frames."""

    question: str  # the condition's question, e.g. "Was the task completed successfully?"
    kind: str  # "yesno" | "score"
    instruction: str  # the episode's language instruction
    layout: str  # "tile" | "stream"
    images: list[np.ndarray]  # tile: one grid image; stream: the frames in time order (HxWx3 uint8)
    context: dict = field(default_factory=dict)  # JSON-able facts of the recording (frames, grid, calibration)

    def prompt(self) -> str:
        """The text a model reads: the question and how to answer it, the instruction, the layout,
        and the context as one JSON block."""
        answer = (
            "Answer yes or no first, then one short reason."
            if self.kind == "yesno"
            else "Answer with a score from 0 to 10 first, then one short reason."
        )
        grid = self.context.get("grid")
        if self.layout == "tile" and grid:
            shown = (
                f"The image is a grid of {self.context.get('n_frames')} frames of one robot episode in time order, "
                f"{grid[1]} per row, {grid[0]} rows, read left to right and top to bottom."
            )
        else:
            shown = f"The {len(self.images)} images are frames of one robot episode in time order."
        lines = [
            shown,
            "A magenta circle marks where the recorded joint state and camera calibration put the robot's tool.",
            f'The robot was instructed: "{self.instruction}".',
            f"Question: {self.question}",
            answer,
            f"{CONTEXT_BEGIN}{json.dumps(self.context, sort_keys=True)}{CONTEXT_END}",
        ]
        return "\n".join(lines)

    def to_messages(self) -> list[dict]:
        """OpenAI chat-completion messages: one user message, the text then the images as PNG data URLs."""
        content: list[dict] = [{"type": "text", "text": self.prompt()}]
        content += [{"type": "image_url", "image_url": {"url": png_data_url(im)}} for im in self.images]
        return [{"role": "user", "content": content}]

    @classmethod
    def from_messages(cls, messages: list[dict]) -> JudgeRequest:
        """The request behind messages made by ``to_messages`` (raises ValueError naming what is missing)."""
        texts, images = user_content(messages)
        text = "\n".join(t for parts in texts for t in parts)
        q = QUESTION_LINE.search(text)
        if q is None:
            raise ValueError("the user message has no 'Question: ...' line")
        ins = re.search(r'^The robot was instructed: "(.*)"\.$', text, re.M)
        ctx = re.search(re.escape(CONTEXT_BEGIN) + r"(.*?)" + re.escape(CONTEXT_END), text, re.S)
        context = json.loads(ctx.group(1)) if ctx else {}
        kind = "score" if "score from 0 to 10" in text else "yesno"
        layout = "tile" if "is a grid of" in text else "stream"
        return cls(q.group(1).strip(), kind, ins.group(1) if ins else "", layout, images, context)


QUESTION_LINE = re.compile(r"^Question: (.*)$", re.M)


def user_content(messages: list[dict]) -> tuple[list[list[str]], list[np.ndarray]]:
    """(the text parts of each user message, in order; every user message's images decoded, in order).
    Raises ValueError for an image that is not a base64 data URL PIL can read."""
    texts: list[list[str]] = []
    images: list[np.ndarray] = []
    for m in messages:
        if m.get("role") != "user":
            continue
        content = m.get("content")
        parts: list[str] = []
        texts.append(parts)
        if isinstance(content, str):
            parts.append(content)
            continue
        for part in content or []:
            if part.get("type") == "text":
                parts.append(part.get("text", ""))
            elif part.get("type") == "image_url":
                url = part.get("image_url", {})
                images.append(decode_data_url(url.get("url", "") if isinstance(url, dict) else str(url)))
    return texts, images


def has_question_line(messages: list[dict]) -> bool:
    """Whether the user messages carry the structured prompt's ``Question: ...`` line (no image is decoded)."""
    for m in messages:
        if m.get("role") != "user":
            continue
        content = m.get("content")
        parts = (
            [content]
            if isinstance(content, str)
            else [p.get("text", "") for p in content or [] if isinstance(p, dict) and p.get("type") == "text"]
        )
        if any(isinstance(t, str) and QUESTION_LINE.search(t) for t in parts):
            return True
    return False


@dataclass
class JudgeAnswer:
    value: float  # P(yes) for a yes/no condition, the score / 10 for a graded one, in [0, 1]
    text: str  # what the backend said


class Backend(Protocol):
    """Anything that answers judge requests. ``name`` and ``model`` go into cache keys and provenance.

    A backend may also carry ``answerable``, the library condition names it answers from frames
    alone (the judge server's free-text questions; without it, all of them)."""

    name: str
    model: str

    def answer(self, request: JudgeRequest) -> JudgeAnswer: ...


def png_data_url(image: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def decode_data_url(url: str) -> np.ndarray:
    m = re.match(r"data:image/[a-z]+;base64,(.*)$", url, re.S)
    if m is None:
        raise ValueError(f"not a base64 image data URL: {url[:40]!r}")
    with Image.open(io.BytesIO(base64.b64decode(m.group(1)))) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


_YES = re.compile(r"\b(yes|yeah|correct|true|completed|successful(?:ly)?|succeeded)\b", re.I)
_NO = re.compile(r"\b(no|not|incorrect|false|failed|fails|unsuccessful|did not|\w+n['\u2019]t)\b", re.I)
_NUM = re.compile(r"(?<![\w.])(\d+(?:\.\d+)?)(\s*(?:/\s*10|out of 10)\b)?")
_SCORE_LABEL = re.compile(r"score\W{0,4}$", re.I)


def parse_answer(text: str, kind: str) -> float:
    """The value of a model's answer text, tolerant of verbose replies.

    yes/no: a leading yes/no word decides; otherwise the *last* verdict word in the text (a model
    that reasons first concludes last: "... Yes, the task is completed."); a JSON object with an
    ``answer`` (yes/no/bool) or ``probability`` field is read directly. score: JSON ``score``, else
    the first number 0..10 written as "x/10" or "x out of 10", else the first one after "score",
    else the first number 0..10 (frame numbers come before the score in a reasoned reply), divided
    by 10. Raises ValueError when nothing can be read."""
    s = text.strip()
    obj = _json_object(s)
    if obj is not None:
        if kind == "yesno":
            if isinstance(obj.get("probability"), int | float):
                return float(np.clip(obj["probability"], 0.0, 1.0))
            a = obj.get("answer")
            if isinstance(a, bool):
                return 1.0 if a else 0.0
            if isinstance(a, str):
                s = a
        elif isinstance(obj.get("score"), int | float):
            return float(np.clip(obj["score"] / 10.0, 0.0, 1.0))
    if kind == "yesno":
        head = re.match(r"\W*(yes|no)\b", s, re.I)
        if head:
            return 1.0 if head.group(1).lower() == "yes" else 0.0
        verdicts = [(m.start(), 1.0) for m in _YES.finditer(s)] + [(m.start(), 0.0) for m in _NO.finditer(s)]
        if not verdicts:
            raise ValueError(f"no yes/no verdict in the answer {s[:80]!r}")
        # "not completed (successfully)": a negation just before the final run of positive words reads as no.
        verdicts.sort()
        i, last = len(verdicts) - 1, verdicts[-1][1]
        if last == 1.0:
            while i > 0 and verdicts[i - 1][1] == 1.0 and verdicts[i][0] - verdicts[i - 1][0] <= 16:
                i -= 1
            if i > 0 and verdicts[i - 1][1] == 0.0 and verdicts[i][0] - verdicts[i - 1][0] <= 12:
                return 0.0
        return last
    nums = [m for m in _NUM.finditer(s) if 0.0 <= float(m.group(1)) <= 10.0]
    best = (
        next((m for m in nums if m.group(2)), None)
        or next((m for m in nums if _SCORE_LABEL.search(s[: m.start()])), None)
        or next(iter(nums), None)
    )
    if best is not None:
        return float(best.group(1)) / 10.0
    raise ValueError(f"no score 0..10 in the answer {s[:80]!r}")


def _json_object(text: str) -> dict | None:
    m = re.search(r"\{.*\}", text, re.S)
    if m is None:
        return None
    try:
        obj = json.loads(m.group(0))
    except json.JSONDecodeError:
        return None
    return obj if isinstance(obj, dict) else None
