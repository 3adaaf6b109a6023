"""Queries over trajectories: K weighted conditions, metadata predicates, and the operators.

A query is a list of conditions, each a question a vision-language model answers about the
sampled frames (``yesno``: P(yes); ``score``: 0..1), with a weight. An episode's score is the
weighted mean of its condition values. Cheap metadata predicates (robot, task words, length,
flags) run first: an episode they reject is filtered without a single backend call.

Operators over the scored episodes: ``Filter`` (score >= tau kept), ``Map`` (annotate the score
fields, keep all), ``Sort`` (all, best first) and ``TopK`` (the k best kept).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

MODES = ("filter", "score", "sort", "topk")


@dataclass(frozen=True)
class Condition:
    name: str
    question: str
    kind: str = "yesno"  # yesno | score
    weight: float = 1.0
    overlay: bool = False  # draw the projected tool point on the frames
    deterministic: str | None = None  # "calibration_residual": a deterministic verdict decides

    def __post_init__(self) -> None:
        if self.kind not in ("yesno", "score"):
            raise ValueError(f"condition '{self.name}': kind must be yesno or score, got '{self.kind}'")
        if self.weight < 0:
            raise ValueError(f"condition '{self.name}': weight must be >= 0, got {self.weight}")


LIBRARY: dict[str, Condition] = {
    c.name: c
    for c in (
        Condition("task_success", "Did the robot complete the instructed task successfully?"),
        Condition(
            "calibration_correct",
            "Does the magenta circle sit on the robot's gripper in every frame, so the camera calibration is correct?",
            overlay=True,
            deterministic="calibration_residual",
        ),
        Condition("visual_clarity", "How clear are the frames (lighting, contrast, sharpness)?", "score"),
        Condition("occlusion", "How free is the instructed object from occlusion by the robot arm?", "score"),
        Condition("target_visibility", "How clearly visible is the instructed object?", "score"),
        Condition("task_relevance", "How well does the robot's behaviour match the instruction?", "score"),
        Condition("scene_complexity", "How uncluttered and simple is the scene?", "score"),
    )
}
# The semantic relevance score of seed 002: clarity, occlusion, target object, task relevance, complexity.
QUALITY_WEIGHTS = {
    "visual_clarity": 0.30,
    "occlusion": 0.20,
    "target_visibility": 0.20,
    "task_relevance": 0.15,
    "scene_complexity": 0.15,
}


@dataclass(frozen=True)
class Predicate:
    """Metadata conditions, all of which an episode must meet (empty = no constraint)."""

    robots: tuple[str, ...] = ()
    instruction_contains: tuple[str, ...] = ()  # any of these words
    min_ticks: int = 0
    max_ticks: int = 0  # 0: no upper bound
    exclude_flags: tuple[str, ...] = ()

    def reject_reason(self, robot: str, instruction: str, n_ticks: int, flags: list[str]) -> str | None:
        if self.robots and robot not in self.robots:
            return f"robot {robot} not in {list(self.robots)}"
        if self.instruction_contains and not any(w.lower() in instruction.lower() for w in self.instruction_contains):
            return f"instruction has none of {list(self.instruction_contains)}"
        if n_ticks < self.min_ticks:
            return f"{n_ticks} ticks < min_ticks {self.min_ticks}"
        if self.max_ticks and n_ticks > self.max_ticks:
            return f"{n_ticks} ticks > max_ticks {self.max_ticks}"
        bad = sorted(set(flags) & set(self.exclude_flags))
        if bad:
            return f"flags {bad}"
        return None


@dataclass(frozen=True)
class Query:
    name: str
    conditions: tuple[Condition, ...]
    predicate: Predicate = field(default_factory=Predicate)

    def __post_init__(self) -> None:
        if not self.conditions:
            raise ValueError(f"query '{self.name}' has no condition")
        if sum(c.weight for c in self.conditions) <= 0:
            raise ValueError(f"query '{self.name}': the condition weights sum to 0")

    def score(self, values: dict[str, float]) -> float:
        """Weighted mean of the condition values; raises KeyError for a missing one."""
        total = sum(c.weight for c in self.conditions)
        return sum(c.weight * values[c.name] for c in self.conditions) / total

    def fingerprint(self) -> str:
        """Hash of the conditions and predicate: provenance of a mask."""
        blob = json.dumps(asdict(self), sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def builtin_query(name: str, predicate: Predicate | None = None) -> Query:
    """``quality`` (the weighted semantic score), or one library condition by name."""
    pred = predicate or Predicate()
    if name == "quality":
        conds = tuple(
            Condition(LIBRARY[k].name, LIBRARY[k].question, LIBRARY[k].kind, w) for k, w in QUALITY_WEIGHTS.items()
        )
        return Query("quality", conds, pred)
    if name == "clean":  # what training wants: the task done and the camera where the log says it is
        return Query("clean", (LIBRARY["task_success"], LIBRARY["calibration_correct"]), pred)
    if name in LIBRARY:
        return Query(name, (LIBRARY[name],), pred)
    known = ", ".join(["quality", "clean", *LIBRARY])
    raise ValueError(f"unknown query '{name}'; built-in queries: {known} (or pass a question)")


def question_query(question: str, kind: str = "yesno", predicate: Predicate | None = None) -> Query:
    """A one-condition query from free text; a library question is recognised by its name or text."""
    for c in LIBRARY.values():
        if question.strip().lower() in (c.name, c.question.lower()):
            return Query(c.name, (c,), predicate or Predicate())
    slug = hashlib.sha256(question.encode()).hexdigest()[:8]
    return Query(f"question_{slug}", (Condition(f"question_{slug}", question, kind),), predicate or Predicate())


@dataclass(frozen=True)
class OperatorConfig:
    """An operator and its parameters; its defaults are those of ``xembody query`` and of the Dagster
    config of ``curated_episodes`` (docs/curation.md)."""

    mode: str = "filter"  # one of MODES
    tau: float = 0.5  # filter: an episode with score >= tau is kept
    k: int = 10  # topk: the k best are kept


@dataclass
class Scored:
    """One episode after a query: its score (None where an answer is missing) and why."""

    uid: str
    score: float | None
    values: dict[str, float]
    reason: str | None = None  # predicate rejection or error


def apply_operator(
    mode: str, scored: list[Scored], tau: float = OperatorConfig.tau, k: int = OperatorConfig.k
) -> tuple[list[str], dict[str, str]]:
    """(kept uids in order, {filtered uid: reason}) of an operator over scored episodes.

    An episode without a score is never kept by filter/topk (its reason says why); map (``score``)
    and ``sort`` keep every episode with a score, sort best first with ties broken by uid."""
    if mode not in MODES:
        raise ValueError(f"unknown mode '{mode}'; one of {', '.join(MODES)}")

    def missing(s: Scored) -> bool:
        return s.score is None or s.score != s.score  # None or NaN: no usable score

    filtered = {s.uid: s.reason or "no score" if s.score is None else "score is NaN" for s in scored if missing(s)}
    have = [s for s in scored if not missing(s)]
    ranked = sorted(have, key=lambda s: (-s.score, s.uid))
    if mode == "filter":
        kept = [s.uid for s in have if s.score >= tau]
        filtered.update({s.uid: f"score {s.score:.3f} < tau {tau}" for s in have if s.score < tau})
        return kept, filtered
    if mode == "topk":
        if k < 1:
            raise ValueError(f"topk needs k >= 1, got {k}")
        kept = [s.uid for s in ranked[:k]]
        filtered.update({s.uid: f"rank {i + 1} > k {k}" for i, s in enumerate(ranked) if i >= k})
        return kept, filtered
    if mode == "sort":
        return [s.uid for s in ranked], filtered
    return [s.uid for s in have], filtered
