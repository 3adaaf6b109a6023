"""The Dagster code location of xembody (loaded by workspace.yaml and `dagster dev`).

Resources read their settings from the environment through ``dg.EnvVar`` where a variable is
set (``XEMBODY_DATA``, ``XEMBODY_PROFILE``, ``XEMBODY_MLFLOW``), so the UI shows where a value
comes from; otherwise the defaults apply (``data/`` under the working directory, profile
``small``). Any run may override them in its run config.

The inbox (docs/operations.md): ``XEMBODY_INBOX`` (folder, default ``<data>/inbox``),
``XEMBODY_INBOX_SETTLE_S``, ``XEMBODY_RETRAIN_THRESHOLD`` and ``XEMBODY_INBOX_MAPPING`` bind the
``inbox`` resource; ``XEMBODY_INBOX_INTERVAL_S`` (default 30) and ``XEMBODY_INBOX_SENSOR``
(``running``/``stopped``, default running) set the sensor. ``XEMBODY_REBUILD_CRON`` (default
``0 3 * * 1``), ``XEMBODY_REBUILD_TZ`` (default UTC) and ``XEMBODY_REBUILD_SCHEDULE`` (default
running) set the ``weekly_rebuild`` schedule.
"""

import os
from pathlib import Path

from dagster import (
    AssetSelection,
    DefaultScheduleStatus,
    DefaultSensorStatus,
    Definitions,
    EnvVar,
    define_asset_job,
)

from pipelines.defs.closed_loop import closed_loop_eval, closed_loop_references
from pipelines.defs.curate import CURATION_ASSETS, CURATION_CHECKS, CurationResource
from pipelines.defs.inbox import (
    INBOX_JOB,
    STAGE_TAG,
    InboxResource,
    inbox_job,
    inbox_recordings,
    inbox_sensor,
    rebuild_schedule,
)
from pipelines.defs.ingest import (
    raw_recordings,
    recordings_match_manifest,
    robot_partitions,
    source_conservation,
    source_episodes,
    synced_conservation,
    synced_episodes,
)
from pipelines.defs.policy import (
    ChampionGateResource,
    TrainingResource,
    frame_features,
    kinematic_validation,
    memory_bank,
    memory_bank_no_leakage,
    policies,
    policy_metrics_finite,
)
from pipelines.defs.prepare import (
    PrepareResource,
    dataset_splits,
    episode_windows,
    normalization_stats,
    splits_disjoint,
    stats_from_train_only,
    windows_normalize_finite,
)
from pipelines.defs.report import experiment_report
from pipelines.defs.resources import MlflowResource, ProjectResource, executor_def, project_resources
from pipelines.defs.validate import recorded_validation

RECORDINGS_JOB = "xembody_recordings"
MAIN_JOB = "xembody_main"

recordings_job = define_asset_job(
    RECORDINGS_JOB,
    selection=AssetSelection.assets(raw_recordings, source_episodes),
    description="Generate the built-in recordings of one robot partition and ingest them (source_episodes).",
)
main_job = define_asset_job(
    MAIN_JOB,
    # Not the partitioned assets: a job has one partitions definition (the inbox's are dynamic).
    selection=AssetSelection.all() - AssetSelection.assets(raw_recordings, source_episodes, inbox_recordings),
    tags={STAGE_TAG: "main"},
    description="Everything downstream of the ingested parts (their union, preparation, ...), for all robots at once.",
)


def _from_env(field: str, var: str) -> dict:
    """``{field: EnvVar(var)}`` when ``var`` is set, else nothing (the field keeps its default)."""
    return {field: EnvVar(var)} if os.environ.get(var) else {}


def _int_from_env(field: str, var: str) -> dict:
    return {field: EnvVar.int(var)} if os.environ.get(var) else {}


def _status(var: str, default: str) -> str:
    """``running`` or ``stopped`` from ``var`` (default ``default``)."""
    value = os.environ.get(var, "").strip().lower() or default
    if value not in ("running", "stopped"):
        raise ValueError(f"{var} must be 'running' or 'stopped', got {os.environ[var]!r}")
    return value


def _interval(var: str, default: int) -> int:
    raw = os.environ.get(var, "").strip()
    try:
        value = int(raw) if raw else default
    except ValueError:
        raise ValueError(f"{var} must be a whole number of seconds, got {raw!r}") from None
    if value < 1:
        raise ValueError(f"{var} must be >= 1 second, got {value}")
    return value


# Both start running (docs/operations.md): the schedule's ticks skip when no recording arrived
# since the last main run, so running costs nothing idle and the UI shows its next tick; the sensor
# only lists the inbox folder while nothing arrives.
weekly_rebuild = rebuild_schedule(
    main_job,
    cron_schedule=os.environ.get("XEMBODY_REBUILD_CRON", "").strip() or "0 3 * * 1",
    execution_timezone=os.environ.get("XEMBODY_REBUILD_TZ", "").strip() or "UTC",
    default_status=DefaultScheduleStatus(_status("XEMBODY_REBUILD_SCHEDULE", "running").upper()),
    preset=os.environ.get("XEMBODY_REBUILD_PRESET", "").strip() or "full",
)
watch_inbox = inbox_sensor(
    main_job,
    minimum_interval_seconds=_interval("XEMBODY_INBOX_INTERVAL_S", 30),
    default_status=DefaultSensorStatus(_status("XEMBODY_INBOX_SENSOR", "running").upper()),
    preset=os.environ.get("XEMBODY_RETRAIN_PRESET", "").strip() or "demo",
)


def default_resources() -> dict:
    mlflow = _from_env("root", "XEMBODY_MLFLOW") | _from_env("tracking_uri", "XEMBODY_MLFLOW_URI")
    data = os.environ.get("XEMBODY_DATA", "")
    if "root" not in mlflow and data and "://" not in data:  # the tracking store lives with local data
        mlflow["root"] = os.path.join(data, "mlflow")
    return {
        **project_resources(
            _from_env("root", "XEMBODY_DATA") | _from_env("cache", "XEMBODY_CACHE"),
            _from_env("profile", "XEMBODY_PROFILE"),
        ),
        "prepare": PrepareResource(),
        "training": TrainingResource(**_from_env("preset", "XEMBODY_PRESET")),
        "mlflow": MlflowResource(**mlflow),
        "champion": ChampionGateResource(),
        "curation": CurationResource(),
        "inbox": InboxResource(
            **_from_env("folder", "XEMBODY_INBOX"),
            **_int_from_env("settle_s", "XEMBODY_INBOX_SETTLE_S"),
            **_int_from_env("retrain_threshold", "XEMBODY_RETRAIN_THRESHOLD"),
            **_from_env("mapping", "XEMBODY_INBOX_MAPPING"),
        ),
    }


def resources_for(data: str | Path, profile: str, **overrides) -> dict:
    """Every resource pointed at the data folder ``data`` and the dataset ``profile`` (the tracking store
    and the feature cache inside it), no environment involved; ``overrides`` replace resources by key (an
    overridden ``storage`` or ``dataset`` is the one ``project`` nests)."""
    data = str(data)
    nested = project_resources({"root": data}, {"profile": profile})
    nested |= {k: overrides.pop(k) for k in ("storage", "dataset") if k in overrides}
    resources = {
        **nested,
        "project": ProjectResource(storage=nested["storage"], dataset=nested["dataset"]),
        "prepare": PrepareResource(),
        "training": TrainingResource(),
        "mlflow": MlflowResource(root=os.path.join(data, "mlflow")),
        "champion": ChampionGateResource(),
        "curation": CurationResource(),
    }
    return resources | overrides


defs = Definitions(
    assets=[
        raw_recordings,
        inbox_recordings,
        source_episodes,
        synced_episodes,
        dataset_splits,
        *CURATION_ASSETS,
        normalization_stats,
        episode_windows,
        recorded_validation,
        frame_features,
        memory_bank,
        policies,
        closed_loop_eval,
        experiment_report,
    ],
    asset_checks=[
        recordings_match_manifest,
        source_conservation,
        synced_conservation,
        splits_disjoint,
        *CURATION_CHECKS,
        stats_from_train_only,
        windows_normalize_finite,
        memory_bank_no_leakage,
        policy_metrics_finite,
        kinematic_validation,
        closed_loop_references,
    ],
    jobs=[recordings_job, inbox_job, main_job],
    schedules=[weekly_rebuild],
    sensors=[watch_inbox],
    resources=default_resources(),
    executor=executor_def(os.environ.get("XEMBODY_EXECUTOR", ""), os.environ.get("XEMBODY_DASK_SCHEDULER", "")),
)

__all__ = ["INBOX_JOB", "MAIN_JOB", "RECORDINGS_JOB", "defs", "resources_for", "robot_partitions"]
