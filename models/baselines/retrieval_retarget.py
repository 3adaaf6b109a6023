"""A training-free cross-embodiment baseline: retrieve a source experience, retarget it in Drake.

For a query window on a target robot we score every source-platform train window by
``S_i = w_language cos(q, q_i) - w_position |x - x_i| + w_embodiment cos(b, b_i)`` — instruction
(bag of words), tool position relative to the robot's reach, and embodiment descriptor — and map the action
chunk of the best item onto the target through end-effector space (``sim_eval.retarget``),
repaired to the target's limits. With the compatibility gate on, the best of the top-k whose
retargeted motion validates in Drake is used instead (a hard, kinematic version of the
paper's learned gate). No parameters are learned, so the comparison with learned policies
is honest about what retrieval plus kinematics alone achieve.

Metrics (paper 000): APE = RMS of the normalized action-chunk error over valid steps;
CEG = APE on target platforms minus APE on the source platforms' test split; RCS = share of
the top-k retrieved items that are compatible with the target (same task family, from the
ground-truth labels, and the retargeted motion validates in Drake).
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from assets.core.feature_keys import ACTION, EE_POSE, OBS_STATE
from assets.windows.prepare import EpisodeArrays, normalizer
from assets.windows.windowing import WindowConfig, window_indices
from sim_eval.retarget import retarget
from sim_eval.robots.descriptor import descriptor_for

_WORD = re.compile(r"[a-z]+")


@dataclass(frozen=True)
class RetrievalConfig:
    # Weights of the score (not RAVLAConfig's α β γ, which weigh vision, language and embodiment features).
    w_language: float = 1.0  # instruction similarity (bag of words)
    w_position: float = 0.5  # tool-position similarity (minus the distance)
    w_embodiment: float = 0.5  # embodiment-descriptor similarity (0: not embodiment-aware)
    top_k: int = 5
    memory_stride: int = 4
    memory_fraction: float = 0.8  # each seed retrieves from a random 80 % of the memory bank
    max_queries: int = 24
    rcs_queries: int = 8
    gate: bool = True  # compatibility gate: take the best of the top-k whose retargeted motion validates


@dataclass
class Item:
    robot: str
    uid: str
    start: int
    text: np.ndarray
    pos: np.ndarray
    emb: np.ndarray
    episode: EpisodeArrays
    task: str | None


@dataclass
class PolicyEval:
    ape_target: float
    ape_source: float
    rcs: float
    ape_by_robot: dict[str, float]
    decoded: dict[str, list[np.ndarray]] = field(default_factory=dict)  # target robot -> chunks
    q_starts: dict[str, list[np.ndarray]] = field(default_factory=dict)

    @property
    def ceg(self) -> float:
        return self.ape_target - self.ape_source


class Vocabulary:
    def __init__(self, texts: list[str]):
        words = sorted({w for t in texts for w in _WORD.findall(t.lower())})
        self.index = {w: i for i, w in enumerate(words)}

    def vector(self, text: str) -> np.ndarray:
        v = np.zeros(len(self.index) + 1)
        for w, c in Counter(_WORD.findall(text.lower())).items():
            v[self.index.get(w, len(self.index))] += c
        return v / max(np.linalg.norm(v), 1e-12)


def unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def position_feature(robot: str, ee_xyz: np.ndarray) -> np.ndarray:
    ws = descriptor_for(robot).workspace
    return np.asarray(ee_xyz, float) / ws["p95_reach"]  # where the tool is, in units of the robot's reach


def make_items(
    episodes: list[EpisodeArrays], meta: dict[str, dict], vocab: Vocabulary, stride: int, starts_of=None
) -> list[Item]:
    items = []
    emb_cache: dict[str, np.ndarray] = {}
    for e in episodes:
        if EE_POSE not in e.features:
            continue
        m = meta[e.uid]
        if e.robot not in emb_cache:
            emb_cache[e.robot] = unit(descriptor_for(e.robot).to_vector().astype(float))
        starts = starts_of(e) if starts_of else range(0, e.n_ticks, stride)
        for s in starts:
            items.append(
                Item(
                    e.robot,
                    e.uid,
                    int(s),
                    vocab.vector(m["instruction"]),
                    position_feature(e.robot, e.features[EE_POSE][s, :3]),
                    emb_cache[e.robot],
                    e,
                    m.get("task"),
                )
            )
    return items


def scores(q: Item, memory: list[Item], cfg: RetrievalConfig) -> np.ndarray:
    T = np.stack([m.text for m in memory])
    P = np.stack([m.pos for m in memory])
    E = np.stack([m.emb for m in memory])
    pos_sim = -np.linalg.norm(P - q.pos, axis=1)  # closer tool positions score higher
    return cfg.w_language * (T @ q.text) + cfg.w_position * pos_sim + cfg.w_embodiment * (E @ q.emb)


def _chunk(e: EpisodeArrays, start: int, wcfg: WindowConfig) -> tuple[np.ndarray, np.ndarray]:
    _, _, ai, am = window_indices(start, e.n_ticks, wcfg)
    return e.features[ACTION][ai], am


@dataclass
class Decoded:
    actions: np.ndarray  # the target robot's chunk as the policy produced it (before any repair)
    repaired: np.ndarray  # the validator's repair of it (clipped, time-scaled): what would be sent
    reached: bool  # IK reached every retargeted tool target
    raw_executable: bool  # ``actions`` passed validation on the target as they are


def retarget_from(q_dst: np.ndarray, robot: str, best: Item, wcfg: WindowConfig) -> Decoded:
    """``best``'s action chunk retargeted onto ``robot``, starting from the joint state ``q_dst``.

    ``actions`` is the retargeted chunk itself, so what is scored (APE) and gated (Drake) is what
    the policy produced; the validator's repair is kept beside it."""
    a_src, _ = _chunk(best.episode, best.start, wcfg)
    q_src = best.episode.features[OBS_STATE][best.start]
    res = retarget(a_src, best.robot, robot, q_src, q_dst, fit_workspace=best.robot != robot)
    return Decoded(res.actions, res.validation.repaired, not res.ik_failures, bool(res.validation.executable))


def decode(q: Item, best: Item, wcfg: WindowConfig) -> Decoded:
    """The retrieved chunk retargeted onto the query's robot, starting from the query's state."""
    return retarget_from(q.episode.features[OBS_STATE][q.start], q.robot, best, wcfg)


def ape(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray, stats: dict, robot: str, convention: str) -> float:
    """RMS error of the normalized chunks over valid ticks; not clipped, so an action far outside
    the robot's range counts in full."""
    norm = normalizer(stats, robot, convention, ACTION)
    err = norm.normalize(pred[mask], clip=False) - norm.normalize(truth[mask], clip=False)
    return float(np.sqrt(np.mean(err**2)))


def evaluate(
    memory_eps: list[EpisodeArrays],
    target_eps: list[EpisodeArrays],
    source_test_eps: list[EpisodeArrays],
    meta: dict[str, dict],
    stats: dict,
    cfg: RetrievalConfig,
    wcfg: WindowConfig,
    seed: int,
) -> PolicyEval:
    rng = np.random.default_rng(seed)
    vocab = Vocabulary([m["instruction"] for m in meta.values()])
    memory = make_items(memory_eps, meta, vocab, cfg.memory_stride)
    if not memory:
        raise ValueError("the memory bank is empty: no source-platform train episodes with end-effector poses")
    keep = rng.random(len(memory)) < cfg.memory_fraction
    memory = [m for m, k in zip(memory, keep) if k] or memory

    def run(query_eps: list[EpisodeArrays], collect: bool):
        items = make_items(query_eps, meta, vocab, wcfg.chunk_size // 2 or 1)
        if len(items) > cfg.max_queries:
            items = [items[i] for i in sorted(rng.choice(len(items), cfg.max_queries, replace=False))]
        errs: dict[str, list[float]] = {}
        decoded: dict[str, list[np.ndarray]] = {}
        q_starts: dict[str, list[np.ndarray]] = {}
        for q in items:
            s = scores(q, memory, cfg)
            order = np.argsort(-s)[: cfg.top_k if cfg.gate else 1]
            res = None
            for i in order:  # the gate: the first (highest-scoring) item executable on the target wins
                cand = decode(q, memory[int(i)], wcfg)
                if res is None:
                    res = cand
                if not cfg.gate or cand.raw_executable:
                    res = cand
                    break
            truth, mask = _chunk(q.episode, q.start, wcfg)
            errs.setdefault(q.robot, []).append(ape(res.actions, truth, mask, stats, q.robot, q.episode.convention))
            if collect:
                decoded.setdefault(q.robot, []).append(res.actions)
                q_starts.setdefault(q.robot, []).append(q.episode.features[OBS_STATE][q.start])
        return items, errs, decoded, q_starts

    t_items, t_errs, decoded, q_starts = run(target_eps, True)
    _, s_errs, _, _ = run(source_test_eps, False)
    # RCS over the top-k of a few target queries: same task family (ground truth, evaluation only)
    # and the retargeted motion validates on the target as it is (before any repair).
    compat = []
    for q in t_items[: cfg.rcs_queries]:
        order = np.argsort(-scores(q, memory, cfg))[: cfg.top_k]
        for i in order:
            m = memory[int(i)]
            same_task = m.task is not None and m.task == q.task
            if not same_task:
                compat.append(False)
                continue
            d = decode(q, m, wcfg)
            compat.append(bool(d.reached and d.raw_executable))
    by_robot = {r: float(np.mean(v)) for r, v in t_errs.items()}
    all_t = [x for v in t_errs.values() for x in v]
    all_s = [x for v in s_errs.values() for x in v]
    return PolicyEval(
        ape_target=float(np.mean(all_t)) if all_t else float("nan"),
        ape_source=float(np.mean(all_s)) if all_s else float("nan"),
        rcs=float(np.mean(compat)) if compat else float("nan"),
        ape_by_robot=by_robot,
        decoded=decoded,
        q_starts=q_starts,
    )
