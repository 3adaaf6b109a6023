"""Drake validation of whole recordings and of policy runs, with the results logged to MLflow."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from assets.core.feature_keys import ACTION, OBS_STATE
from sim_eval import tracking as T
from sim_eval.reports import validation_metrics, validation_plot
from sim_eval.validation import ValidationResult, validate_chunk


def validate_episode(robot: str, actions: np.ndarray, states: np.ndarray, chunk_size: int) -> list[ValidationResult]:
    """A recorded episode cut into consecutive chunks of ``chunk_size`` actions, each validated from
    the state recorded at its first tick."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    return [
        validate_chunk(robot, actions[s : s + chunk_size], states[s], check_collision=True)
        for s in range(0, len(actions), chunk_size)
    ]


def episode_summary(results: list[ValidationResult]) -> dict:
    kinds = results[0].counts if results else {}
    return {
        "chunks": len(results),
        "executable": int(sum(r.executable for r in results)),
        "violations": {k: int(sum(r.counts.get(k, 0) for r in results)) for k in kinds},
    }


def validate_recordings(episodes: Iterable, chunk_size: int) -> tuple[dict[str, list[ValidationResult]], dict]:
    """Every episode's recorded actions replayed on its robot: results per robot, summary per episode."""
    results: dict[str, list[ValidationResult]] = {}
    per_episode = {}
    for e in episodes:
        rs = validate_episode(e.robot, e.features[ACTION], e.features[OBS_STATE], chunk_size)
        results.setdefault(e.robot, []).extend(rs)
        per_episode[e.uid] = episode_summary(rs)
    return results, per_episode


def validate_policy_run(cl, run_id: str) -> dict[str, float]:
    """Validate a policy run's decoded chunks on their target robots, as the policy produced them.

    Logs ``drake/raw_*`` (the chunks as decoded: this is what the champion gate judges), the
    same for the validator's repair of each chunk (``drake/executable_rate`` …: what would be
    sent), and ``drake/raw_mean_repair`` (how far the repair moved the actions); returns them all.
    """
    decoded = T.load_decoded(cl, run_id)
    raw = {rb: [validate_chunk(rb, a, q) for a, q in zip(acts, qs)] for rb, (acts, qs) in decoded.items()}
    repaired = {rb: [validate_chunk(rb, r.repaired, q) for r, q in zip(rs, decoded[rb][1])] for rb, rs in raw.items()}
    metrics = validation_metrics(raw, stage="raw_") | validation_metrics(repaired)
    T.log_metrics(cl, run_id, metrics)
    report = {
        rb: [
            {
                "raw_executable": r.executable,
                "counts": r.counts,
                "repair_size": r.repair_size,
                "repaired_executable": fixed.executable,
            }
            for r, fixed in zip(rs, repaired[rb])
        ]
        for rb, rs in raw.items()
    }
    T.log_json_artifact(cl, run_id, {"metrics": metrics, "chunks": report}, "kinematic_validation.json")
    title = f"Decoded actions before repair, run {run_id[:8]}"
    T.log_figure(cl, run_id, validation_plot(raw, title), "kinematic_validation.png")
    return metrics
