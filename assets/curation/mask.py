"""The curated view: a versioned episode mask with provenance. Video is never touched.

``curated_episodes.json`` (beside ``splits.json``) says, for every kept episode of ingestion,
whether curation kept it or filtered it and why, and records what produced the verdicts (query,
prompt hash, backend, model, sampled frames, time). ``PreparedData.splits()`` reads it, so
statistics, windows, the memory bank and training all see only the kept episodes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from datetime import UTC, datetime

from assets.curation.engine import EngineConfig, EpisodeAnswers
from assets.curation.queries import Query, Scored, apply_operator

MASK_VERSION = "1"


def scored(answers: list[EpisodeAnswers], query: Query) -> list[Scored]:
    """Each episode's query score; an episode with a rejected predicate or a missing answer has none."""
    out = []
    for a in answers:
        if a.rejected is not None:
            out.append(Scored(a.uid, None, {}, f"predicate: {a.rejected}"))
            continue
        missing = [c.name for c in query.conditions if c.name not in a.values]
        if missing:
            err = "; ".join(f"{k}: {v}" for k, v in sorted(a.errors.items())) or "no answer"
            out.append(Scored(a.uid, None, dict(a.values), f"no answer for {', '.join(missing)} ({err})"))
            continue
        out.append(Scored(a.uid, query.score(a.values), dict(a.values)))
    return out


def build_mask(
    answers: list[EpisodeAnswers],
    query: Query,
    mode: str,
    tau: float,
    k: int,
    cfg: EngineConfig,
    backend: str,
    model: str,
    prompt_hash: str,
    inputs_version: str,
) -> dict:
    """The mask document of one operator over one run's answers."""
    s = scored(answers, query)
    kept, filtered = apply_operator(mode, s, tau=tau, k=k)
    rank = {uid: i for i, uid in enumerate(kept)}
    by_uid = {a.uid: a for a in answers}
    episodes = {}
    for x in s:
        a = by_uid[x.uid]
        episodes[x.uid] = {
            "status": "kept" if x.uid in rank else "filtered",
            "score": None if x.score is None else round(float(x.score), 6),
            "values": {c: round(float(v), 6) for c, v in x.values.items()},
            "reason": filtered.get(x.uid),
            "rank": rank.get(x.uid),
            "ticks": a.ticks,
            "residual": a.residual,
            "errors": a.errors,
        }
    body = {
        "version": MASK_VERSION,
        "inputs_version": inputs_version,
        "query": asdict(query),
        "query_fingerprint": query.fingerprint(),
        "prompt_hash": prompt_hash,
        "mode": mode,
        "tau": tau,
        "k": k,
        "engine": asdict(cfg),
        "backend": backend,
        "model": model,
        "episodes": episodes,
        "counts": {
            "kept": len(kept),
            "filtered": len(episodes) - len(kept),
            "errors": sum(1 for a in answers if a.errors),
        },
    }
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]
    return {**body, "mask_sha": digest, "created": datetime.now(UTC).isoformat(timespec="seconds")}


def prompt_hash(query: Query, cfg: EngineConfig) -> str:
    """Hash of the questions as a model reads them (the prompt template's version included)."""
    from assets.curation.backend import JudgeRequest
    from assets.curation.sampling import grid_shape

    # The layout's own sentence is part of the prompt (per-episode context is not).
    ctx = {"n_frames": cfg.frames, "grid": list(grid_shape(cfg.frames))} if cfg.layout == "tile" else {}
    prompts = [
        JudgeRequest(c.question, c.kind, "<instruction>", cfg.layout, [], ctx).prompt() for c in query.conditions
    ]
    return hashlib.sha256("\n---\n".join(prompts).encode()).hexdigest()[:16]


def kept_uids(mask: dict) -> set[str]:
    return {uid for uid, e in mask["episodes"].items() if e["status"] == "kept"}


def provenance_missing(mask: dict) -> list[str]:
    """Provenance fields a mask lacks (empty: complete)."""
    need = ("query", "query_fingerprint", "prompt_hash", "backend", "model", "engine", "created", "mode")
    out = [k for k in need if mask.get(k) in (None, "", {})]
    out += [f"episodes.{uid}.ticks" for uid, e in mask["episodes"].items() if not e["ticks"] and e["reason"] is None]
    return out
