"""The Dagster code location of xembody (loaded by workspace.yaml and `dagster dev`).

Resources read their settings from the environment through ``dg.EnvVar`` where a variable is
set (``XEMBODY_DATA``, ``XEMBODY_PROFILE``, ``XEMBODY_MLFLOW``), so the UI shows where a value
comes from; otherwise the defaults apply (``data/`` under the working directory, profile
``small``). Any run may override them in its run config.
"""

import os

from dagster import AssetSelection, Definitions, EnvVar, ScheduleDefinition, define_asset_job

from pipelines.curation import CURATION_ASSETS, CURATION_CHECKS, CurationResource
from pipelines.memory import PolicyInputsResource, frame_features, memory_bank, memory_bank_no_leakage
from pipelines.policies import (
    PolicyResource,
    experiment_report,
    kinematic_validation,
    policies,
    policy_metrics_finite,
)
from pipelines.prepare import (
    PrepareResource,
    dataset_splits,
    episode_windows,
    normalization_stats,
    splits_disjoint,
    stats_from_train_only,
    synced_conservation,
    synced_episodes,
    windows_normalize_finite,
)
from pipelines.recordings import raw_recordings, recordings_match_manifest, robot_partitions
from pipelines.resources import DatasetResource, MlflowResource, StorageResource
from pipelines.validation import recorded_validation

RECORDINGS_JOB = "xembody_recordings"
MAIN_JOB = "xembody_main"

recordings_job = define_asset_job(
    RECORDINGS_JOB,
    selection=AssetSelection.assets(raw_recordings),
    description="Generate the built-in recordings for one robot partition.",
)
main_job = define_asset_job(
    MAIN_JOB,
    selection=AssetSelection.all() - AssetSelection.assets(raw_recordings),
    description="Everything downstream of the recordings (ingestion, preparation, ...), for all robots at once.",
)
weekly_rebuild = ScheduleDefinition(job=main_job, cron_schedule="0 3 * * 1", name="weekly_rebuild")


def _from_env(field: str, var: str) -> dict:
    """``{field: EnvVar(var)}`` when ``var`` is set, else nothing (the field keeps its default)."""
    return {field: EnvVar(var)} if os.environ.get(var) else {}


def default_resources() -> dict:
    mlflow = _from_env("root", "XEMBODY_MLFLOW")
    if not mlflow and os.environ.get("XEMBODY_DATA"):  # the tracking store lives with the data
        mlflow = {"root": os.path.join(os.environ["XEMBODY_DATA"], "mlflow")}
    return {
        "storage": StorageResource(**_from_env("root", "XEMBODY_DATA")),
        "dataset": DatasetResource(**_from_env("profile", "XEMBODY_PROFILE")),
        "prepare": PrepareResource(),
        "inputs": PolicyInputsResource(),
        "mlflow": MlflowResource(**mlflow),
        "policy": PolicyResource(),
        "curation": CurationResource(),
    }


defs = Definitions(
    assets=[
        raw_recordings,
        synced_episodes,
        dataset_splits,
        *CURATION_ASSETS,
        normalization_stats,
        episode_windows,
        recorded_validation,
        frame_features,
        memory_bank,
        policies,
        experiment_report,
    ],
    asset_checks=[
        recordings_match_manifest,
        synced_conservation,
        splits_disjoint,
        *CURATION_CHECKS,
        stats_from_train_only,
        windows_normalize_finite,
        memory_bank_no_leakage,
        policy_metrics_finite,
        kinematic_validation,
    ],
    jobs=[recordings_job, main_job],
    schedules=[weekly_rebuild],
    resources=default_resources(),
)

__all__ = ["MAIN_JOB", "RECORDINGS_JOB", "defs", "robot_partitions"]
