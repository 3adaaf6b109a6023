"""The embedded judge: a small vision-language model the project trains itself, behind ``Backend``.

No pretrained VLM can be installed here, so the offline default answers the library's questions
from what it sees in the request (``models/judge/evidence.py``: the instructed object found by
colour, its motion on the table against the instruction, the last frames compared) and decides
with heads trained on a labelled share of episodes:

* ``task_success``: a logistic head over the evidence, trained on the labelled share (class
  weights balanced; evidence distances divided by the robot's reach so arms of all sizes share
  one head);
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
JUDGE_VERSION = "4"
BASE_FEATURES = (
    "object_seen",
    "log_moved_per_reach",
    "direction_error_rad",
    "log_plate_per_reach",
    "has_plate",
    "log_tail_change",
    "log_half_to_end_change",
)
SUCCESS_FEATURES = (*BASE_FEATURES, "moved_atypical", "direction_atypical")
TYPICAL_OF = {"moved_atypical": 1, "direction_atypical": 2}  # column of the base feature each one measures
MIN_GROUP = 3  # successes of a task kind needed for its own typical motion (else: all successes)
LOG_FLOOR = 0.01  # of distances per reach: below this an object has not moved (or sits on its plate)


@dataclass
class Typicality:
    """How far and how straight successful episodes of each task kind move the object, learned
    from the labelled share's successes: mean and spread of the log distance per reach and of the
    direction error per task kind (``judge_evidence.task_kind``)."""

    mean: dict[str, list[float]]  # kind -> [moved, direction]
    sd: dict[str, list[float]]

    @classmethod
    def fit(cls, base: np.ndarray, kinds: list[str], success: np.ndarray) -> Typicality:
        cols = list(TYPICAL_OF.values())
        ok = np.asarray(success, bool) & (base[:, 0] > 0)  # successes whose object was seen
        mean, sd = {}, {}
        for kind in TASK_KINDS:
            rows = ok & (np.asarray(kinds) == kind)
            rows = rows if rows.sum() >= MIN_GROUP else ok
            if not rows.any():
                rows = np.ones(len(base), bool)
            mean[kind] = base[rows][:, cols].mean(0).tolist()
            sd[kind] = (base[rows][:, cols].std(0) + 0.1).tolist()
        return cls(mean, sd)

    def __call__(self, base: np.ndarray, kind: str) -> np.ndarray:
        cols = list(TYPICAL_OF.values())
        return np.abs(base[cols] - np.array(self.mean[kind])) / np.array(self.sd[kind])


def success_features(ev: np.ndarray, reach_m: float | None) -> np.ndarray:
    """The success head's inputs from an evidence vector (``EVIDENCE_NAMES`` order).

    Distances are divided by the robot's reach and taken in log scale (a missed grasp moves the
    object by millimetres, a task by decimetres); the direction error is the angle between the
    object's motion and the instructed one (0: straight as asked, pi: backwards)."""
    e = dict(zip(EVIDENCE_NAMES, ev))
    r = float(reach_m) if reach_m else 1.0
    measured = e["object_moved_m"] >= 0
    moved = np.log(max(float(e["object_moved_m"]), 0.0) / r + LOG_FLOOR) if measured else np.log(LOG_FLOOR)
    angle = float(np.arctan2(e["moved_sideways_m"], e["moved_along_m"])) if measured else 0.0
    has_plate = e["has_plate"] > 0 and e["plate_distance_m"] >= 0
    plate = np.log(float(e["plate_distance_m"]) / r + LOG_FLOOR) if has_plate else np.log(LOG_FLOOR)
    return np.array(
        [
            e["object_seen_first"] * e["object_seen_last"],
            moved,
            angle,
            plate,
            e["has_plate"],
            np.log(e["tail_change"] + 1e-3),
            np.log(e["half_to_end_change"] + 1e-3),
        ]
    )


@dataclass
class LogisticHead:
    """P(y = 1 | x) = sigmoid(w . (x - mu) / sd + b)."""

    w: np.ndarray
    b: float
    mu: np.ndarray
    sd: np.ndarray

    def prob(self, x: np.ndarray) -> np.ndarray:
        z = ((np.atleast_2d(x) - self.mu) / self.sd) @ self.w + self.b
        return 1.0 / (1.0 + np.exp(-z))

    @classmethod
    def fit(cls, X: np.ndarray, y: np.ndarray, l2: float = 1.0) -> LogisticHead:
        """Class-balanced L2 logistic regression (sklearn's lbfgs)."""
        from sklearn.linear_model import LogisticRegression

        y = np.asarray(y, int)
        if len(set(y.tolist())) < 2:
            raise ValueError(f"the labelled share needs both classes to train a head (got {len(y)} of one class)")
        mu, sd = X.mean(0), X.std(0) + 1e-6
        kw = {} if l2 == 1.0 else {"alpha": l2}  # sklearn >= 1.10 names the L2 strength alpha (= 1 / C)
        clf = LogisticRegression(class_weight="balanced", max_iter=5000, **kw)
        clf.fit((X - mu) / sd, y)
        return cls(clf.coef_[0].astype(float), float(clf.intercept_[0]), mu, sd)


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

    success: LogisticHead | None = None
    typical: Typicality | None = None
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
    def features(self, request: JudgeRequest) -> np.ndarray:
        """The success head's input: the evidence features and how typical the motion is."""
        base = success_features(evidence(request), request.context.get("reach_m"))
        if self.typical is None:
            raise BackendError("embedded judge: the success head is not trained (run fit first)", "untrained")
        return np.concatenate([base, self.typical(base, task_kind(request.instruction))])

    def success_prob(self, request: JudgeRequest) -> float:
        if self.success is None:
            raise BackendError("embedded judge: the success head is not trained (run fit first)", "untrained")
        return float(self.success.prob(self.features(request))[0])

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
        """Train the success head on a labelled share (requests of the ``task_success`` question)."""
        base = np.stack([success_features(evidence(r), r.context.get("reach_m")) for r in requests])
        self.typical = Typicality.fit(base, [task_kind(r.instruction) for r in requests], np.asarray(success, bool))
        X = np.stack([self.features(r) for r in requests])
        self.success = LogisticHead.fit(X, np.asarray(success, int))
        self.trained_on = sorted(uids)
        return self

    def save(self, folder: Path) -> Path:
        folder = Path(folder)
        head = self.success
        doc = {
            "version": JUDGE_VERSION,
            "model": self.model,
            "features": list(SUCCESS_FEATURES),
            "success": None
            if head is None
            else {"w": head.w.tolist(), "b": head.b, "mu": head.mu.tolist(), "sd": head.sd.tolist()},
            "typical": None if self.typical is None else {"mean": self.typical.mean, "sd": self.typical.sd},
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
        head = (
            None if s is None else LogisticHead(np.array(s["w"]), float(s["b"]), np.array(s["mu"]), np.array(s["sd"]))
        )
        t = doc.get("typical")
        typical = None if t is None else Typicality(t["mean"], t["sd"])
        return cls(head, typical, list(doc.get("trained_on", [])), model=doc.get("model", cls.model))
