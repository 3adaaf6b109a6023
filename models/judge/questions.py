"""Free-text questions to the judge server: the nearest supported query, or a refusal that lists them.

A user of ``xembody serve-judge`` with a plain OpenAI client asks in their own words, e.g. "Did
the robot complete the task 'pick up the red cube'?" with a few frames. ``QuestionMap.match``
reads such a question as one of ``SUPPORTED``:

* the instruction is the quoted text in the question ('...', "...", ‘...’, “...”) when there is
  one, else the request's ``metadata.instruction``, else the question itself (the embedded
  judge grounds colour words and directions in any text);
* the rest of the question (the quoted span taken out) is embedded with the project's MiniLM
  sentence encoder (``models.encoders.frozen.text_encoder``) and compared with each library
  condition's anchors (its library question and a few short forms); the nearest condition is
  taken when its cosine is at least ``QUESTION_MIN_COS``, anything else is refused with the list
  of supported questions;
* the polarity of a yes/no question is read from its words, not from the embedding (MiniLM puts
  "Did the robot succeed?" as close to "Did the robot fail?" as to itself): "fail", "not",
  "wrong", "miscalibrated", ... ask the negated query (``task_failure``, ``calibration_error``),
  whose answer is the backend's P(yes) turned round.

``QUESTION_MIN_COS`` (0.6) was chosen on paraphrases of the supported questions against
unrelated questions (tests/models/judge/test_judge_questions.py has the measured cases on both
sides): every unrelated question measured scores at most 0.59 ("How fast did the robot move?"),
most paraphrases 0.61-0.95; some loose paraphrases ("Is the image blurry?", 0.59) fall below and
get the list of supported questions instead of a guess.
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass

import numpy as np

from assets.curation.queries import LIBRARY

QUESTION_MIN_COS = 0.6

# Short forms of each library condition, besides its library question. Without the word "robot":
# questions about the robot that are not about the task ("What is the robot's name?") would sit
# close to "Did the robot complete the task?" (0.65) but not to "Was the task completed?" (0.3).
ANCHORS: dict[str, tuple[str, ...]] = {
    "task_success": ("Was the task completed?", "Was the task a success or a failure?", "Did the episode succeed?"),
    "calibration_correct": ("Is the camera calibration correct?", "Is the camera miscalibrated?"),
    "visual_clarity": ("Are the images sharp and well lit?",),
    "occlusion": ("Is the object hidden behind the arm?",),
    "target_visibility": ("Can the object be seen clearly?",),
    "task_relevance": ("Does the behaviour follow the instruction?",),
    "scene_complexity": ("Is the scene cluttered?",),
}

_QUOTED = re.compile(r"(?<!\w)(?:'(?P<a>.+?)'(?!\w)|\"(?P<b>.+?)\"|‘(?P<c>.+?)’|“(?P<d>.+?)”)", re.S)
_NEGATION = {
    "task_success": re.compile(r"\b(?:fail\w*|unsuccessful\w*|not|never|miss(?:ed)?|wrong\w*)\b|n['’]t\b", re.I),
    "calibration_correct": re.compile(
        r"\b(?:wrong|incorrect\w*|off|bad|error\w*|inaccurate\w*|mis\w+|not|never|broken)\b|n['’]t\b", re.I
    ),
}


@dataclass(frozen=True)
class Supported:
    """One question the server answers: a library condition, asked as it is or turned round."""

    name: str  # e.g. "task_failure"
    condition: str  # the library condition the backend is asked: "task_success"
    question: str  # how it is listed to users
    negated: bool = False  # the answer is 1 - the condition's P(yes)
    yes: str = ""  # what a yes means, in the verdict the user reads
    no: str = ""
    needs_instruction: bool = False  # the condition is about the instructed task or object

    @property
    def kind(self) -> str:
        return LIBRARY[self.condition].kind


SUPPORTED: tuple[Supported, ...] = (
    Supported(
        "task_success",
        "task_success",
        "Did the robot complete the task '<instruction>'?",
        yes="the robot completed the task",
        no="the robot did not complete the task",
        needs_instruction=True,
    ),
    Supported(
        "task_failure",
        "task_success",
        "Did the robot fail the task '<instruction>'?",
        negated=True,
        yes="the robot failed the task",
        no="the robot did not fail the task (it completed it)",
        needs_instruction=True,
    ),
    Supported(
        "calibration_correct",
        "calibration_correct",
        "Is the camera calibration correct?",
        yes="the camera calibration is correct",
        no="the camera calibration is wrong",
    ),
    Supported(
        "calibration_error",
        "calibration_correct",
        "Is the camera calibration wrong?",
        negated=True,
        yes="the camera calibration is wrong",
        no="the camera calibration is correct",
    ),
    *(
        Supported(
            n, n, LIBRARY[n].question, needs_instruction=n in ("occlusion", "target_visibility", "task_relevance")
        )
        for n in ("visual_clarity", "occlusion", "target_visibility", "task_relevance", "scene_complexity")
    ),
)
BY_NAME = {s.name: s for s in SUPPORTED}
_NEGATED_OF = {s.condition: s for s in SUPPORTED if s.negated}


class UnsupportedQuestion(ValueError):
    """A question no supported query is near enough to (its message lists the supported ones)."""


@dataclass(frozen=True)
class Match:
    """How a free-text question was read."""

    supported: Supported
    instruction: str
    similarity: float  # cosine to the nearest anchor of its condition (1.0: its name or listed text)
    asked: str  # the question as embedded (the quoted instruction taken out)

    def describe(self) -> str:
        s = self.supported
        text = f'Answered as {s.name}: "{LIBRARY[s.condition].question}"'
        if s.negated:
            text += " (turned round)"
        if self.instruction:
            text += f' for the instruction "{self.instruction}"'
        return text + f" (question similarity {self.similarity:.2f})."


def listed(names: list[str] | None = None) -> str:
    """The supported questions, one per line (only those whose condition is in ``names`` if given)."""
    rows = [s for s in SUPPORTED if names is None or s.condition in names]
    return "\n".join(f"- {s.question} ({s.name}, {s.kind})" for s in rows)


def split_instruction(question: str) -> tuple[str, str | None]:
    """(the question with its first quoted span taken out, the quoted text or None)."""
    m = _QUOTED.search(question)
    if m is None:
        return " ".join(question.split()), None
    quoted = next(g for g in m.groups() if g is not None).strip()
    rest = question[: m.start()].rstrip().rstrip(":,") + " " + question[m.end() :]
    rest = re.sub(r"\s+([?.!,;:])", r"\1", " ".join(rest.split())).strip()
    return rest, quoted or None


def negated(condition: str, question: str) -> bool:
    """Whether the question asks the condition turned round (an odd number of negating words)."""
    pattern = _NEGATION.get(condition)
    return bool(pattern) and len(pattern.findall(question)) % 2 == 1


class QuestionMap:
    """Reads free-text questions as supported queries. The encoder loads on the first question
    that is not a supported query's name or listed text; thread-safe."""

    def __init__(self, encoder=None, min_cos: float = QUESTION_MIN_COS):
        self._encoder, self.min_cos = encoder, float(min_cos)
        self._lock = threading.Lock()
        self._anchors: tuple[list[str], np.ndarray] | None = None

    def _vectors(self):
        with self._lock:
            if self._encoder is None:
                from models.encoders.frozen import text_encoder

                self._encoder = text_encoder()
            if self._anchors is None:
                names = [n for n in LIBRARY for _ in (LIBRARY[n].question, *ANCHORS.get(n, ()))]
                texts = [t for n in LIBRARY for t in (LIBRARY[n].question, *ANCHORS.get(n, ()))]
                self._anchors = names, self._unit(self._encoder.encode(texts))
            return self._encoder, self._anchors

    @staticmethod
    def _unit(v) -> np.ndarray:
        v = np.atleast_2d(np.asarray(v, np.float64))
        return v / (np.linalg.norm(v, axis=1, keepdims=True) + 1e-12)

    def warm(self) -> None:
        """Load the encoder and embed the anchors now (the first load takes 10-60 s)."""
        self._vectors()

    def nearest(self, text: str) -> tuple[str, float]:
        """(the library condition nearest the text, its cosine)."""
        enc, (names, vecs) = self._vectors()
        cos = vecs @ self._unit(enc.encode([text]))[0]
        i = int(np.argmax(cos))
        return names[i], float(cos[i])

    def match(self, question: str, instruction: str | None = None, conditions: list[str] | None = None) -> Match:
        """The supported query a question asks; ``instruction`` (the request's) is used when the
        question quotes none. ``conditions``: the library conditions that may answer (default all);
        a question nearest another one is refused. Raises ``UnsupportedQuestion``."""
        asked, quoted = split_instruction(question)
        if not asked.strip(" ?.!"):
            raise UnsupportedQuestion(
                f"the question {question!r} has no words besides the task; ask e.g.:\n{listed(conditions)}"
            )
        key = asked.strip().rstrip("?.! ").lower()
        exact = [s for s in SUPPORTED if key in (s.name, split_instruction(s.question)[0].rstrip("?").lower())]
        exact += [BY_NAME[n] for n in LIBRARY if key == LIBRARY[n].question.rstrip("?").lower()]
        if exact:
            supported, cos = exact[0], 1.0
        else:
            condition, cos = self.nearest(asked)
            if cos < self.min_cos:
                raise UnsupportedQuestion(
                    f"the judge does not answer {question!r} (nearest: {condition}, similarity {cos:.2f} < "
                    f"{self.min_cos}); it answers these questions (quote the task, or pass metadata.instruction):\n"
                    f"{listed(conditions)}"
                )
            supported = BY_NAME[condition]
            if condition in _NEGATED_OF and negated(condition, asked):
                supported = _NEGATED_OF[condition]
        if conditions is not None and supported.condition not in conditions:
            raise UnsupportedQuestion(
                f"{question!r} asks {supported.name} (similarity {cos:.2f}), which this judge cannot answer from "
                f"frames alone; it answers:\n{listed(conditions)}"
            )
        ins = quoted or (instruction or "").strip() or (question.strip() if supported.needs_instruction else "")
        return Match(supported, ins, cos, asked)
