"""The Dagster code location of xembody (loaded by workspace.yaml and `dagster dev`)."""

from dagster import AssetSelection, Definitions, ScheduleDefinition, define_asset_job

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
from pipelines.validation import (
    PolicyResource,
    experiment_report,
    kinematic_validation,
    policies,
    recorded_validation,
)
from pipelines.recordings import raw_recordings, recordings_match_manifest, robot_partitions
from pipelines.resources import DatasetResource, MlflowResource, StorageResource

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

defs = Definitions(
    assets=[raw_recordings, synced_episodes, dataset_splits, normalization_stats, episode_windows,
            recorded_validation, policies, experiment_report],
    asset_checks=[recordings_match_manifest, synced_conservation, splits_disjoint, stats_from_train_only,
                  windows_normalize_finite, kinematic_validation],
    jobs=[recordings_job, main_job],
    schedules=[weekly_rebuild],
    resources={"storage": StorageResource(), "dataset": DatasetResource(), "prepare": PrepareResource(),
               "mlflow": MlflowResource(), "policy": PolicyResource()},
)

__all__ = ["MAIN_JOB", "RECORDINGS_JOB", "defs", "robot_partitions"]
