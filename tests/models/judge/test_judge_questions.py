"""Free-text questions to the judge server: the instruction in quotes, polarity, and the MiniLM threshold.

The threshold cases run the real MiniLM encoder (``slow``); the measured cosines they stand on are
in the comments, the others use a fake encoder to pin the rule itself."""

from __future__ import annotations

import numpy as np
import pytest

from assets.curation.queries import LIBRARY
from models.judge.model import EmbeddedJudge
from models.judge.questions import (
    ANCHORS,
    BY_NAME,
    QUESTION_MIN_COS,
    SUPPORTED,
    QuestionMap,
    UnsupportedQuestion,
    listed,
    negated,
    split_instruction,
)

# -- the threshold, on the real encoder ----------------------------------------------------------

# (question, the supported query it must be read as); the cosine to the nearest anchor as measured.
PARAPHRASES = [
    ("Did the robot succeed at the task 'pick up the red cube'?", "task_success"),  # 0.86
    ("Did the robot 'pick up the red cube' successfully?", "task_success"),  # 0.82
    ("Was the task done?", "task_success"),  # 0.95
    ("Was the episode successful?", "task_success"),  # 0.92
    ("Did the robot accomplish its task?", "task_success"),  # 0.84
    ("Is the task finished?", "task_success"),  # 0.83
    ("Was it a success?", "task_success"),  # 0.63
    ("Did the robot pick up the red cube?", "task_success"),  # 0.61, just above
    ("Did the robot fail?", "task_failure"),  # 0.73
    ("Did the robot not complete the task?", "task_failure"),  # 0.87
    ("Is the calibration off?", "calibration_error"),  # 0.79
    ("Is the camera calibrated properly?", "calibration_correct"),  # 0.95
    ("Is the camera pose correct?", "calibration_correct"),  # 0.61, just above
    ("How sharp are the images?", "visual_clarity"),  # 0.79
    ("Is the object occluded by the arm?", "occlusion"),  # 0.76
    ("Can you see the cube clearly?", "target_visibility"),  # 0.71
    ("Does the robot follow the instruction?", "task_relevance"),  # 0.83
    ("How cluttered is the scene?", "scene_complexity"),  # 0.91
]
UNRELATED = [
    "what is the capital of France?",  # 0.14
    "What is the weather today?",  # 0.15
    "Tell me a joke.",  # 0.17
    "Hello",  # 0.19
    "What colour is the cube?",  # 0.27
    "Is the gripper open?",  # 0.36
    "Describe the images.",  # 0.48
    "Write a poem about robots.",  # 0.50
    "What robot is this?",  # 0.51
    "What is the robot's name?",  # 0.58
    "How fast did the robot move?",  # 0.59, just below
]
BOUNDARY = ["Did the robot pick up the red cube?", "Is the camera pose correct?", "How fast did the robot move?"]


@pytest.fixture(scope="module")
def minilm() -> QuestionMap:
    return QuestionMap()


@pytest.mark.slow
@pytest.mark.parametrize("question, name", PARAPHRASES)
def test_paraphrases_clear_the_threshold(minilm, question, name):
    m = minilm.match(question)
    assert m.supported.name == name
    assert m.similarity >= QUESTION_MIN_COS


@pytest.mark.slow
@pytest.mark.parametrize("question", UNRELATED)
def test_unrelated_questions_are_refused_with_the_list(minilm, question):
    with pytest.raises(UnsupportedQuestion) as e:
        minilm.match(question)
    assert all(s.question in str(e.value) for s in SUPPORTED)


@pytest.mark.slow
def test_the_boundary_cases_sit_close_to_the_threshold(minilm):
    """The threshold lies between the highest unrelated question and the lowest paraphrase measured;
    these three are within 0.02 of it, so a change of encoder or anchors that moves them shows here."""
    near = {q: minilm.nearest(split_instruction(q)[0])[1] for q in BOUNDARY}
    assert all(abs(c - QUESTION_MIN_COS) < 0.02 for c in near.values()), near
    accepted = [minilm.nearest(split_instruction(q)[0])[1] for q, _ in PARAPHRASES]
    rejected = [minilm.nearest(q)[1] for q in UNRELATED]
    assert max(rejected) < QUESTION_MIN_COS <= min(accepted)


# -- the rule, on a fake encoder -----------------------------------------------------------------


class AxisEncoder:
    """One axis per library condition (its anchors lie on it); other texts are given vectors."""

    def __init__(self, extra: dict[str, np.ndarray]):
        self.extra, self.dim, self.calls = extra, len(LIBRARY) + 1, 0

    def encode(self, texts):
        self.calls += 1
        out = []
        for t in texts:
            names = [n for n in LIBRARY if t in (LIBRARY[n].question, *ANCHORS.get(n, ()))]
            v = np.zeros(self.dim)
            if names:
                v[list(LIBRARY).index(names[0])] = 1.0
            else:
                v = self.extra[t]
            out.append(v)
        return np.array(out)


def _at(name: str, cos: float) -> np.ndarray:
    v = np.zeros(len(LIBRARY) + 1)
    v[list(LIBRARY).index(name)], v[-1] = cos, np.sqrt(1 - cos**2)
    return v


def test_threshold_on_either_side():
    enc = AxisEncoder(
        {"on it?": _at("task_success", QUESTION_MIN_COS + 1e-6), "under it?": _at("task_success", 0.5999)}
    )
    qm = QuestionMap(enc)
    assert qm.match("on it?").supported.name == "task_success"
    with pytest.raises(UnsupportedQuestion, match="nearest: task_success, similarity 0.60 < 0.6"):
        qm.match("under it?")


def test_listed_questions_and_names_need_no_encoder():
    class Refuse:
        def encode(self, texts):
            raise AssertionError("the encoder must not run for a listed question")

    qm = QuestionMap(Refuse())
    m = qm.match("Did the robot complete the task 'pick up the red cube'?")
    assert (m.supported.name, m.instruction, m.similarity) == ("task_success", "pick up the red cube", 1.0)
    assert qm.match("Did the robot fail the task “stack the cups”?").supported.name == "task_failure"
    assert qm.match("task_relevance", instruction="push it").instruction == "push it"
    assert qm.match(LIBRARY["scene_complexity"].question).supported.name == "scene_complexity"


def test_instruction_quoted_then_metadata_then_the_question():
    qm = QuestionMap(AxisEncoder({"Did it get done?": _at("task_success", 0.9)}))
    assert qm.match("Did it get done?").instruction == "Did it get done?"  # the question itself
    assert qm.match("Did it get done?", instruction="open the drawer").instruction == "open the drawer"
    assert qm.match("Did it get done 'push the cube'?", instruction="x").instruction == "push the cube"
    # a condition that is not about the task takes no instruction from the question
    assert qm.match("Is the scene cluttered?").instruction == ""


def test_conditions_the_backend_cannot_answer_are_refused():
    qm = QuestionMap(AxisEncoder({}))
    with pytest.raises(UnsupportedQuestion) as e:
        qm.match("Is the camera calibration correct?", conditions=list(EmbeddedJudge.answerable))
    assert "cannot answer from frames alone" in str(e.value)
    assert BY_NAME["calibration_correct"].question not in str(e.value).split("answers:")[1]
    assert BY_NAME["task_failure"].question in str(e.value)


@pytest.mark.parametrize(
    "text, rest, quoted",
    [
        (
            "Did the robot complete the task 'pick up the red cube'?",
            "Did the robot complete the task?",
            "pick up the red cube",
        ),
        ('Was "put the red cube on the plate" done?', "Was done?", "put the red cube on the plate"),
        ("Did the robot's arm finish 'lift the robot's cube'?", "Did the robot's arm finish?", "lift the robot's cube"),
        ("Is the task: ‘open the lid’ done?", "Is the task done?", "open the lid"),
        ("Is the robot's grasp stable?", "Is the robot's grasp stable?", None),
    ],
)
def test_split_instruction(text, rest, quoted):
    assert split_instruction(text) == (rest, quoted)


@pytest.mark.parametrize(
    "condition, question, expected",
    [
        ("task_success", "Did the robot complete the task?", False),
        ("task_success", "Did the robot fail?", True),
        ("task_success", "Didn't the robot finish?", True),
        ("task_success", "Did the robot not fail?", False),  # two negations
        ("calibration_correct", "Is the camera miscalibrated?", True),
        ("calibration_correct", "Is the calibration off?", True),
        ("calibration_correct", "Is the calibration correct?", False),
        ("visual_clarity", "How bad are the frames?", False),  # graded: no polarity
    ],
)
def test_polarity_from_the_words(condition, question, expected):
    assert negated(condition, question) is expected


def test_listed_filters_by_condition():
    assert listed(["task_success"]).splitlines() == [
        "- Did the robot complete the task '<instruction>'? (task_success, yesno)",
        "- Did the robot fail the task '<instruction>'? (task_failure, yesno)",
    ]
    assert len(listed().splitlines()) == len(SUPPORTED)
