"""The embedded judge: a small vision-language model the project trains itself, behind ``Backend``.

No pretrained VLM can be installed here, so the offline default answers the library's questions
from what it sees in the request (``models/judge/evidence.py``: the instructed object found by
colour, its motion on the table against the instruction, the last frames compared) and decides
with heads trained on a labelled share of episodes:

* ``task_success``: the task's success criteria applied to what was measured (``Criteria``: a
  stall, an object hardly moved or moved the wrong way, an object off its plate), with each task
  kind's typical distance (per robot reach, so arms of all sizes share one decision) and the plate
  tolerance learned from the labelled share;
* graded conditions (clarity, occlusion, target visibility, scene complexity): measured image
  statistics mapped to 0..1 (no labels exist for them); task relevance is the success head;
* the calibration condition is decided by the engine's deterministic residual; the judge gives
  an annotation from the overlay only when asked.

A question is routed to a head by its text: exact library text first, else the MiniLM sentence
embedding's nearest library question (cosine >= ``ROUTE_MIN_COS``); anything else is refused with
``BackendError(kind="unsupported")`` rather than answered at random.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from assets.core.files import atomic_write_bytes
from assets.curation.backend import BackendError, JudgeAnswer, JudgeRequest
from assets.curation.queries import LIBRARY
from models.encoders.scene import TASK_KINDS, color_mask, ground_instruction, task_kind
from models.judge.evidence import EVIDENCE_NAMES, blob_center, evidence, split_tiles

ROUTE_MIN_COS = 0.6
JUDGE_VERSION = "5"
# What "completed" means, as a careful observer decides it from the frames and the instruction
# (the same definition the data set's labels follow, assets/generator/outcome.py):
WRONG_WAY_DEG = 60.0  # a directional task fails when the object moved at least this far off the instructed way
HARDLY_MOVED = 1.0 / 3.0  # ... or less than this share of how far the task's successes move it
STALL_CHANGE = 0.002  # share of clearly changed pixels between the late and the last frame: below it, a stall
PLATE_SLACK = 1.5  # on the plate: within this many times the largest distance measured on a placed success
DEFAULT_PLATE_TOL_M = 0.1  # the plate tolerance when the labelled share holds no placed success
MIN_GROUP = 3  # successes of a task kind needed for its own typical distance (else: all successes)
TEMPERATURE = 0.25  # margin -> probability: a margin of 1 (e.g. the full typical distance) gives p = 0.98
CRITERIA = ("stall", "progress", "direction", "plate")  # the margins, in the order ``margins`` returns them


@dataclass
class Measured:
    """What the judge measured in one request, in the units the criteria use."""

    kind: str  # task kind of the instruction (``models.encoders.scene.task_kind``)
    seen: bool  # the object was found in the first and in the last frame, and cast onto the table
    moved_per_reach: float | None
    angle_deg: float | None  # between the object's motion and the instructed one (None: not measured)
    plate_m: float | None  # object to plate at the end (place tasks; None: not measured)
    tail_change: float

    @classmethod
    def of(cls, ev: np.ndarray, reach_m: float | None, instruction: str) -> Measured:
        e = dict(zip(EVIDENCE_NAMES, ev))
        seen = bool(e["object_seen_first"] and e["object_seen_last"] and e["object_moved_m"] >= 0)
        r = float(reach_m) if reach_m else 1.0
        has_plate = e["has_plate"] > 0
        return cls(
            kind=task_kind(instruction),
            seen=seen,
            moved_per_reach=float(e["object_moved_m"]) / r if seen else None,
            angle_deg=float(np.degrees(np.arctan2(e["moved_sideways_m"], e["moved_along_m"])))
            if seen and not has_plate
            else None,
            plate_m=float(e["plate_distance_m"]) if seen and has_plate and e["plate_distance_m"] >= 0 else None,
            tail_change=float(e["tail_change"]),
        )


@dataclass
class Criteria:
    """The success decision: a task is completed unless what was measured shows otherwise.

    * a stall: the late and the last frame are the same (``STALL_CHANGE``);
    * a directional task (push, pull, move, tool): the object moved less than ``HARDLY_MOVED`` of how
      far this kind of task's successes move it (per robot reach), or ``WRONG_WAY_DEG`` or more off
      the instructed direction;
    * a place task: the object ends farther from the plate than ``plate_tol_m``.

    Learned from the labelled share: each task kind's typical distance (the median of its successes)
    and the plate tolerance (``PLATE_SLACK`` times the largest distance measured on a placed success,
    which bounds the measurement's own error). A criterion whose quantity was not measured (the object
    not found) does not vote. Each criterion gives a margin (positive: passed; 1: comfortably); the
    probability of success is ``sigmoid(min margin / TEMPERATURE)``, so p < 0.5 exactly when one fails.

    A logistic head over the same evidence (judge v4) learned spurious cues from the share's five to
    seven failures (an object hidden by the gripper at the end read as a failure); docs/curation.md."""

    typical: dict[str, float]  # task kind -> median distance per reach of the share's successes
    plate_tol_m: float

    @classmethod
    def fit(cls, measured: list[Measured], success: list[bool]) -> Criteria:
        ok = [m for m, s in zip(measured, success) if s and m.seen]
        moved_all = [m.moved_per_reach for m in ok if m.kind != "place"]
        if not moved_all:
            raise ValueError("the labelled share holds no directional success whose object was seen")
        typical = {}
        for kind in TASK_KINDS:
            own = [m.moved_per_reach for m in ok if m.kind == kind]
            typical[kind] = float(np.median(own if len(own) >= MIN_GROUP else moved_all))
        placed = [m.plate_m for m in ok if m.plate_m is not None]
        tol = PLATE_SLACK * max(placed) if placed else DEFAULT_PLATE_TOL_M
        return cls(typical, float(tol))

    def margins(self, m: Measured) -> np.ndarray:
        """Margin per criterion (``CRITERIA`` order); NaN where it does not apply or was not measured.
        A margin of 0 passes (exactly ``STALL_CHANGE``, exactly a third of the way, exactly the plate
        tolerance), except the direction: exactly ``WRONG_WAY_DEG`` off fails, as in the labels."""
        out = np.full(len(CRITERIA), np.nan)
        out[0] = np.log10(max(m.tail_change, 1e-6) / STALL_CHANGE)
        if m.moved_per_reach is not None and m.kind != "place":
            progress = m.moved_per_reach / self.typical[m.kind]
            out[1] = np.log(max(progress, 1e-6) / HARDLY_MOVED) / np.log(1.0 / HARDLY_MOVED)
        if m.angle_deg is not None:  # exactly WRONG_WAY_DEG off is the wrong way: a margin just below 0
            out[2] = min(
                (WRONG_WAY_DEG - abs(m.angle_deg)) / WRONG_WAY_DEG,
                -1e-12 if abs(m.angle_deg) >= WRONG_WAY_DEG else np.inf,
            )
        if m.plate_m is not None:
            out[3] = np.log2(self.plate_tol_m / max(m.plate_m, 1e-6))
        return out

    def prob(self, m: Measured) -> float:
        """P(success): 0.5 at a margin of 0 (a pass), below 0.5 for any negative margin."""
        z = float(np.nanmin(self.margins(m))) / TEMPERATURE
        if z < 0:
            return float(min(1.0 / (1.0 + np.exp(-max(z, -50.0))), np.nextafter(0.5, 0.0)))
        return float(1.0 / (1.0 + np.exp(-min(z, 50.0))))


def _clarity(frames: list[np.ndarray]) -> float:
    """RMS contrast and gradient energy of the frames, mapped to 0..1."""
    g = np.mean([f.astype(np.float32).mean(-1) / 255.0 for f in frames], axis=0)
    contrast = float(g.std())
    grad = float(np.abs(np.diff(g, axis=0)).mean() + np.abs(np.diff(g, axis=1)).mean())
    return float(np.clip(0.5 * (1 - np.exp(-contrast / 0.1)) + 0.5 * (1 - np.exp(-grad / 0.02)), 0.0, 1.0))


def _visibility(frames: list[np.ndarray], color: str | None) -> tuple[float, float]:
    """(share of frames the object is seen in, its mean area relative to its largest)."""
    if color is None:
        return 0.0, 0.0
    areas = np.array([blob_center(f, color)[1] for f in frames], float)
    if areas.max() == 0:
        return 0.0, 0.0
    return float((areas > 0).mean()), float((areas / areas.max()).mean())


def _complexity(frame: np.ndarray) -> float:
    """1 - share of the colour vocabulary present in the first frame (fewer objects: simpler)."""
    from models.encoders.scene import COLOR_HUES

    present = sum(int(color_mask(frame, c).sum() >= 3) for c in COLOR_HUES)
    return 1.0 - present / len(COLOR_HUES)


@dataclass
class EmbeddedJudge:
    """The offline judge. ``name``/``model`` go into cache keys and mask provenance."""

    success: Criteria | None = None
    trained_on: list[str] = field(default_factory=list)  # uids of the labelled share
    name: str = "embedded"
    model: str = f"xembody-judge-v{JUDGE_VERSION}"
    _question_vecs: dict | None = field(default=None, repr=False)
    # The library conditions it answers from frames alone (the judge server's free-text questions):
    # calibration needs the recording's joint states and calibration for the residual.
    answerable: ClassVar[tuple[str, ...]] = tuple(n for n in LIBRARY if n != "calibration_correct")

    # -- routing ------------------------------------------------------------------------------------
    def route(self, question: str) -> str:
        q = question.strip().lower()
        for c in LIBRARY.values():
            if q in (c.question.lower(), c.name):
                return c.name
        from models.encoders.frozen import text_encoder

        enc = text_encoder()
        if self._question_vecs is None:
            names = list(LIBRARY)
            self._question_vecs = {"names": names, "vecs": enc.encode([LIBRARY[n].question for n in names])}
        v = enc.encode([question])[0]
        vecs = self._question_vecs["vecs"]
        cos = vecs @ v / (np.linalg.norm(vecs, axis=1) * np.linalg.norm(v) + 1e-9)
        i = int(np.argmax(cos))
        if cos[i] < ROUTE_MIN_COS:
            raise BackendError(
                f"embedded judge: no head answers {question!r} (nearest: {self._question_vecs['names'][i]}, "
                f"cosine {cos[i]:.2f} < {ROUTE_MIN_COS}); use an OpenAI-compatible VLM backend",
                "unsupported",
            )
        return self._question_vecs["names"][i]

    # -- answering ----------------------------------------------------------------------------------
    def measure(self, request: JudgeRequest) -> Measured:
        """What the success criteria read from a request (the evidence, per robot reach)."""
        return Measured.of(evidence(request), request.context.get("reach_m"), request.instruction)

    def success_prob(self, request: JudgeRequest) -> float:
        if self.success is None:
            raise BackendError("embedded judge: the success head is not trained (run fit first)", "untrained")
        return self.success.prob(self.measure(request))

    def answer(self, request: JudgeRequest) -> JudgeAnswer:
        head = self.route(request.question)
        frames = split_tiles(request)
        color = ground_instruction(request.instruction).object_color
        if head in ("task_success", "task_relevance"):
            p = self.success_prob(request)
            if head == "task_success":
                verdict = "Yes, the task is completed." if p >= 0.5 else "No, the task is not completed."
                return JudgeAnswer(p, f"{verdict} (p = {p:.2f})")
            return JudgeAnswer(p, f"Score: {10 * p:.1f} / 10")
        if head == "calibration_correct":
            raise BackendError("embedded judge: calibration is decided by the deterministic residual", "unsupported")
        if head == "visual_clarity":
            v = _clarity(frames)
        elif head in ("occlusion", "target_visibility"):
            seen, area = _visibility(frames, color)
            v = seen if head == "occlusion" else 0.5 * seen + 0.5 * area
        elif head == "scene_complexity":
            v = _complexity(frames[0])
        else:  # pragma: no cover - route only returns library names
            raise BackendError(f"embedded judge: no head '{head}'", "unsupported")
        return JudgeAnswer(float(v), f"Score: {10 * v:.1f} / 10")

    # -- training and storage -----------------------------------------------------------------------
    def fit(self, requests: list[JudgeRequest], success: list[bool], uids: list[str]) -> EmbeddedJudge:
        """Learn the success criteria's typical distances and plate tolerance on a labelled share
        (requests of the ``task_success`` question)."""
        self.success = Criteria.fit([self.measure(r) for r in requests], list(map(bool, success)))
        self.trained_on = sorted(uids)
        return self

    def save(self, folder: Path) -> Path:
        folder = Path(folder)
        c = self.success
        doc = {
            "version": JUDGE_VERSION,
            "model": self.model,
            "criteria": list(CRITERIA),
            "success": None if c is None else {"typical": c.typical, "plate_tol_m": c.plate_tol_m},
            "trained_on": self.trained_on,
        }
        path = folder / "judge.json"
        atomic_write_bytes(path, json.dumps(doc, indent=1, sort_keys=True).encode())
        return path

    @classmethod
    def load(cls, folder: Path) -> EmbeddedJudge:
        path = Path(folder) / "judge.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no judge checkpoint; train one (materialize 'curation_judge')")
        doc = json.loads(path.read_text())
        if doc.get("version") != JUDGE_VERSION:
            raise ValueError(f"{path}: judge checkpoint version {doc.get('version')} != {JUDGE_VERSION}; retrain")
        s = doc["success"]
        head = None if s is None else Criteria({k: float(v) for k, v in s["typical"].items()}, float(s["plate_tol_m"]))
        return cls(head, list(doc.get("trained_on", [])), model=doc.get("model", cls.model))
