"""Drake validation of whole recordings and of policy runs, with the results logged to MLflow.

The Drake side (tool-pose replay, chunk validation) is ``sim_eval.replay``; this module reads the
prepared episodes' feature columns, and logs what the validation found to a tracking client.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from assets.core.feature_keys import ACTION, OBS_STATE
from models.experiment import tracking as T
from models.experiment.reports import validation_metrics, validation_plot
from sim_eval.replay import (
    episode_summary,
    replay_ee_states,
    replay_metrics,
    state_is_ee_pose,
    unregistered_reason,
    validate_episode,
)
from sim_eval.robots.registry import robot_names
from sim_eval.validation import ValidationResult, validate_chunk


def validate_recordings(
    episodes: Iterable, chunk_size: int
) -> tuple[dict[str, list[ValidationResult]], dict, dict[str, str]]:
    """Every episode's recorded actions replayed on its robot.

    Returns the results per robot, a summary per episode (with the replay of recorded tool poses
    for end-effector states, ``replay_ee_states``) and the episodes skipped, uid -> reason.
    """
    results: dict[str, list[ValidationResult]] = {}
    per_episode: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    known = set(robot_names())
    for e in episodes:
        if e.robot not in known:
            skipped[e.uid] = unregistered_reason(e.robot)
            continue
        states, replay = e.features[OBS_STATE], None
        if state_is_ee_pose(getattr(e, "state_names", ())):
            replay, states = replay_ee_states(e.robot, states)
        rs = validate_episode(e.robot, e.features[ACTION], states, chunk_size)
        results.setdefault(e.robot, []).extend(rs)
        per_episode[e.uid] = episode_summary(rs) | ({"replay": replay} if replay else {})
    return results, per_episode, skipped


RECORDED_VALIDATION_FILE = "recorded_validation.json"


@dataclass(frozen=True)
class RecordedValidation:
    """What ``log_recorded_validation`` found and logged."""

    run_id: str  # the MLflow run
    metrics: dict[str, float]
    report: dict  # the run's JSON artifact: dataset version, chunk size, metrics, episodes, skipped
    robots: tuple[str, ...]  # the robots validated

    @property
    def skipped(self) -> dict[str, str]:
        return self.report["skipped"]


def log_recorded_validation(
    cl,
    experiment_id: str,
    run_name: str,
    episodes: Iterable,
    chunk_size: int,
    dataset_version: str,
    tags: Mapping[str, str] | None = None,
) -> RecordedValidation:
    """Replay every episode's recorded actions on its robot in Drake (``validate_recordings``, chunks of
    ``chunk_size``) and log one MLflow run (kind ``recorded_validation``): the metrics, the report as
    ``recorded_validation.json`` and the plot as ``recorded_validation.png``."""
    results, per_episode, skipped = validate_recordings(episodes, chunk_size)
    metrics = validation_metrics(results) | replay_metrics(per_episode)
    report = {
        "dataset_version": dataset_version,
        "chunk_size": chunk_size,
        "metrics": metrics,
        "episodes": per_episode,
        "skipped": skipped,
    }
    run_tags = {T.POLICY_TAG: "recorded_validation", "xembody.dataset_version": dataset_version, **(tags or {})}
    with T.tracked_run(cl, experiment_id, run_name, run_tags) as rid:
        T.log_metrics(cl, rid, metrics)
        T.log_json_artifact(cl, rid, report, RECORDED_VALIDATION_FILE)
        plot = validation_plot(results, "Recorded actions replayed in Drake")
        T.log_figure(cl, rid, plot, "recorded_validation.png")
    return RecordedValidation(rid, metrics, report, tuple(results))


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
