"""Training the embedded judge on a labelled share, and measuring it on the share it never saw.

* **The labelled share** is ``share`` (default 20 %) of the kept episodes, drawn (seeded hash
  order) only from episodes no evaluation uses as test data: source-robot train and val, and the
  target robots' few-shot share. Its ground truth (``meta/xembody_labels.jsonl``) gives the
  success criteria their typical distances and plate tolerance, and chooses the calibration
  residual's threshold (the midpoint of the widest gap between the two classes' residuals on the
  share). Nothing else of the labels is read here.
* **The evaluation** runs on every other episode: failure detection (positive = the task failed)
  and calibration-error detection (positive = miscalibrated), for the judge at each frame count
  and layout, against seed 002's baselines: embedding-similarity top-k (frozen EfficientNet-Lite0
  features of the same frames, ranked by cosine to the labelled share's positives, k = the true
  number of positives), random with the known class ratio, and a coin flip.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from assets.curation.engine import EngineConfig, EpisodeRef, decode_stage, load_stage
from assets.curation.queries import LIBRARY, Query
from assets.episodes.sidecars import read_episode_labels
from models.judge.model import EmbeddedJudge

DEFAULT_SHARE = 0.20
EVAL_FRAMES = (2, 4, 6, 8, 10)
SUCCESS_QUERY = Query("task_success", (LIBRARY["task_success"],))


def episode_labels(refs: list[EpisodeRef]) -> dict[str, dict]:
    """uid -> ground-truth labels (evaluation and the labelled share only)."""
    out: dict[str, dict] = {}
    for d in sorted({r.dataset_dir for r in refs}):
        labels = read_episode_labels(d)
        for r in refs:
            if r.dataset_dir == d and r.episode_index in labels:
                out[r.uid] = labels[r.episode_index]
    return out


def judge_share(
    refs: list[EpisodeRef], splits: dict[str, dict], share: float = DEFAULT_SHARE, seed: int = 0
) -> list[str]:
    """The labelled share: ``round(share * n)`` uids, never a test-split episode (seeded hash order)."""
    if not 0.0 < share <= 0.2 + 1e-9:
        raise ValueError(f"the judge's labelled share must lie in (0, 0.2], got {share}")
    eligible = [r.uid for r in refs if r.uid in splits and splits[r.uid]["split"] != "test"]
    n = min(len(eligible), int(round(share * len(refs))))
    order = sorted(eligible, key=lambda u: hashlib.sha256(f"{seed}:{u}".encode()).hexdigest())
    return sorted(order[:n])


def residual_threshold(residuals: np.ndarray, miscalibrated: np.ndarray) -> float:
    """The midpoint of the widest gap between sorted residuals that best separates the classes
    (fewest errors on the share; ties: the widest gap)."""
    r = np.asarray(residuals, float)
    y = np.asarray(miscalibrated, bool)
    order = np.argsort(r)
    r, y = r[order], y[order]
    best = (np.inf, -np.inf, float(r[-1]) + 1.0)
    for i in range(len(r) - 1):
        t = 0.5 * (r[i] + r[i + 1])
        errors = int(((r > t) != y).sum())
        gap = r[i + 1] - r[i]
        if (errors, -gap) < (best[0], -best[1]):
            best = (errors, gap, t)
    return float(best[2])


@dataclass
class TrainedJudge:
    judge: EmbeddedJudge
    residual_threshold: float
    share: list[str]
    positives: int  # failures in the share
    notes: list[str] = field(default_factory=list)  # what could not be learned from the share


def train_judge(refs: list[EpisodeRef], labels: dict[str, dict], share: list[str], cfg: EngineConfig) -> TrainedJudge:
    """Fit the success head and choose the residual threshold on the labelled share."""
    from assets.curation.engine import residual
    from assets.episodes.frame_reader import read_tick_frames

    by_uid = {r.uid: r for r in refs}
    reqs, success, residuals, miscal = [], [], [], []
    for uid in share:
        ref = by_uid[uid]
        item = load_stage(ref, cfg)
        frames = read_tick_frames(ref.dataset_dir, ref.episode_index, item.ticks)
        reqs.append(decode_stage(item, SUCCESS_QUERY, cfg, frames).requests[0][1])
        success.append(bool(labels[uid]["success"]))
        if ref.calibration is not None:
            residuals.append(residual(ref.robot, frames, item.q, item.gripper, ref.calibration).score)
            miscal.append("miscalibration" in labels[uid].get("defects", []))
    judge = EmbeddedJudge(trained_on=sorted(share))
    notes = []
    try:
        judge.fit(reqs, success, share)
    except ValueError as e:
        notes.append(f"success criteria not learned from the share's {len(share)} episodes: {e}")
    if len(set(miscal)) == 2:
        threshold = residual_threshold(np.array(residuals), np.array(miscal))
    else:
        threshold = EngineConfig().residual_threshold
        notes.append(f"residual threshold {threshold} is the default: the share holds one calibration class only")
    return TrainedJudge(judge, threshold, share, success.count(False), notes)


def binary_metrics(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    """Accuracy, precision, recall and F1 of the positive class (0 where undefined)."""
    t, p = np.asarray(y_true, bool), np.asarray(y_pred, bool)
    tp, fp, fn = int((t & p).sum()), int((~t & p).sum()), int((t & ~p).sum())
    prec = tp / (tp + fp) if tp + fp else 0.0
    rec = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    return {"accuracy": float((t == p).mean()) if t.size else 0.0, "precision": prec, "recall": rec, "f1": f1}


def random_baseline(y_true: np.ndarray, rate: float, trials: int = 200, seed: int = 0) -> dict[str, float]:
    """Mean metrics of guessing positive with probability ``rate`` (known ratio, or 0.5: coin flip)."""
    rng = np.random.default_rng(seed)
    runs = [binary_metrics(y_true, rng.random(len(y_true)) < rate) for _ in range(trials)]
    return {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}


def topk_baseline(emb_eval: np.ndarray, emb_pos: np.ndarray, y_true: np.ndarray) -> dict[str, float]:
    """Embedding-similarity top-k: the k = (true positives) episodes most similar to the labelled positives."""
    k = int(np.asarray(y_true, bool).sum())
    q = emb_pos.mean(0)
    a = emb_eval / (np.linalg.norm(emb_eval, axis=1, keepdims=True) + 1e-9)
    sim = a @ (q / (np.linalg.norm(q) + 1e-9))
    pred = np.zeros(len(y_true), bool)
    pred[np.argsort(-sim, kind="stable")[:k]] = True
    return binary_metrics(y_true, pred)
