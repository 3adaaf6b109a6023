"""The Dagster code location of xembody (loaded by workspace.yaml and `dagster dev`)."""

from __future__ import annotations

from dagster import AssetSelection, Definitions, define_asset_job

from pipelines.recordings import raw_recordings, recordings_match_manifest, robot_partitions  # noqa: F401
from pipelines.resources import DatasetResource, StorageResource

MAIN_JOB = "xembody_main"

main_job = define_asset_job(
    MAIN_JOB,
    selection=AssetSelection.all(),
    description="The whole xembody DAG for one robot partition (run every partition for the full dataset).",
)

defs = Definitions(
    assets=[raw_recordings],
    asset_checks=[recordings_match_manifest],
    jobs=[main_job],
    resources={"storage": StorageResource(), "dataset": DatasetResource()},
)
