"""The inbox: new recordings dropped into a folder are ingested one partition each, and the main job
retrains once enough new episodes were kept; plus the cron rebuild of the main job.

Domain logic (scanning, settling, keys, cursor, threshold) is in ``assets.episodes.inbox``;
docs/operations.md describes the behaviour and the settings.
"""

import time
from pathlib import Path
from typing import TYPE_CHECKING

from dagster import (
    AssetCheckResult,
    AssetCheckSeverity,
    AssetCheckSpec,
    AssetExecutionContext,
    AssetKey,
    AssetRecordsFilter,
    ConfigurableResource,
    DagsterInstance,
    DagsterRunStatus,
    DataVersion,
    DefaultScheduleStatus,
    DefaultSensorStatus,
    DynamicPartitionsDefinition,
    MaterializeResult,
    MetadataValue,
    RunRequest,
    RunsFilter,
    ScheduleDefinition,
    ScheduleEvaluationContext,
    SensorDefinition,
    SensorEvaluationContext,
    SensorResult,
    SkipReason,
    asset,
    define_asset_job,
    in_process_executor,
    schedule,
    sensor,
)
from pydantic import Field

from assets.episodes.inbox import (
    InboxCursor,
    InboxSpec,
    Outcome,
    count_outcomes,
    ingest_recording,
    plan_tick,
    rebuild_skip_reason,
    retrain_batch,
    scan_inbox,
)
from assets.episodes.ingest import REPORT_FILE, IngestConfig
from models.experiment.presets import get_preset
from pipelines.defs.resources import ProjectResource, StorageResource

if TYPE_CHECKING:  # what define_asset_job returns
    from dagster._core.definitions.unresolved_asset_job_definition import UnresolvedAssetJobDefinition

INBOX_JOB = "xembody_inbox"
INBOX_SENSOR = "inbox_sensor"
STAGE_TAG = "xembody/stage"  # "inbox" on inbox runs, "main" on main runs: for tag_concurrency_limits
TRIGGER_TAG = "xembody/trigger"  # what requested a main run: "inbox" (sensor) or "schedule"
ACCEPTED_CHECK = "recording_accepted"

inbox_partitions = DynamicPartitionsDefinition(name="inbox")


class InboxResource(ConfigurableResource):
    """The inbox folder the inbox sensor watches, when it retrains, and how its recordings are read."""

    folder: str = Field("", description='the inbox folder; "": <data>/inbox')
    settle_s: int = Field(10, description="seconds a recording must stay unchanged (size, mtime) before ingestion")
    retrain_threshold: int = Field(
        20, description="kept inbox episodes that trigger a retraining of the main job; 0: never"
    )
    max_new_per_tick: int = Field(20, description="new recordings requested per sensor tick at most")
    mapping: str = Field("", description="ROS 2 topic mapping (YAML) for ROS 2 MCAP files and rosbag2 folders")
    control_rate_hz: float = Field(-1.0, description="control rate of RLDS shards that record none; < 0: none")
    writer: str = Field("stream", description='"stream" (fast) or "lerobot" (LeRobotDataset.save_episode)')

    def path(self, storage: StorageResource) -> Path:
        return Path(self.folder).resolve() if self.folder else storage.path("inbox")

    def spec(self, storage: StorageResource) -> InboxSpec:
        return InboxSpec(
            folder=self.path(storage),
            settle_s=float(self.settle_s),
            retrain_threshold=self.retrain_threshold,
            max_new_per_tick=self.max_new_per_tick,
        )

    def ingest_config(self) -> IngestConfig:
        return IngestConfig(
            mapping=self.mapping or None,
            control_rate_hz=None if self.control_rate_hz < 0 else self.control_rate_hz,
            writer=self.writer,
        )


PRESET_TAG = "xembody/preset"


def preset_run_config(preset: str) -> dict:
    """Run config that trains the main job with the named preset (``models.experiment.presets``)."""
    return {"resources": {"training": {"config": {"preset": get_preset(preset).name}}}}


def inbox_out_root(project: ProjectResource) -> Path:
    """Where inbox partitions are ingested: ``<data>/prepared/<profile>/inbox/<key>/``."""
    return project.storage.path("prepared", project.profile().name, "inbox")


@asset(
    partitions_def=inbox_partitions,
    group_name="ingest",
    kinds={"lerobot"},
    check_specs=[
        AssetCheckSpec(
            ACCEPTED_CHECK,
            asset="inbox_recordings",
            description="At least one episode of the recording was kept (else it is in quarantine/ with its report).",
        )
    ],
    description="One recording dropped into the inbox (partition key: name + content hash), quality-gated and "
    "synced like synced_episodes into its own LeRobot datasets; accepted ones join the next synced_episodes, "
    "a recording with nothing kept is moved to <inbox>/quarantine/<key>/ with its report.",
)
def inbox_recordings(
    context: AssetExecutionContext, project: ProjectResource, inbox: InboxResource
) -> MaterializeResult:
    key = context.partition_key
    res = ingest_recording(
        inbox.path(project.storage), key, inbox_out_root(project), inbox.ingest_config(), context.log.debug
    )
    if not res.accepted:
        context.log.warning(f"inbox recording {key} quarantined ({res.reasons}): moved to {res.source}")
    return MaterializeResult(
        metadata={
            "status": res.status,
            "source": MetadataValue.path(res.source),
            "format": res.kind,
            "inputs": res.episodes_in,
            "kept": res.kept,
            "quarantined": res.quarantined,
            "frames": res.frames,
            "quarantine_reasons": MetadataValue.json(res.reasons),
            "kept_by_robot": MetadataValue.json(res.kept_by_robot),
            "up_to_date": res.up_to_date,
            "seconds": res.seconds,
            "report": MetadataValue.path(str(Path(res.out_dir) / REPORT_FILE)),
        },
        data_version=DataVersion(res.fingerprint),
        check_results=[
            AssetCheckResult(
                check_name=ACCEPTED_CHECK,
                passed=res.accepted,
                severity=AssetCheckSeverity.WARN,
                metadata={"kept": res.kept, "quarantined": res.quarantined, "source": MetadataValue.path(res.source)},
            )
        ],
    )


inbox_job = define_asset_job(
    INBOX_JOB,
    selection=[inbox_recordings],
    executor_def=in_process_executor,  # one step: a step process would only import everything twice
    tags={STAGE_TAG: "inbox"},
    description="Ingest one inbox recording (one dynamic partition of inbox_recordings).",
)


def _inbox_outcomes(instance: DagsterInstance, after_storage_id: int) -> list[Outcome]:
    """The inbox materializations after ``after_storage_id``, oldest first."""
    out: list[Outcome] = []
    while True:
        flt = AssetRecordsFilter(asset_key=inbox_recordings.key, after_storage_id=after_storage_id or None)
        records = instance.fetch_materializations(flt, limit=500, ascending=True).records
        for r in records:
            m = r.asset_materialization
            if m is None or m.partition is None:
                continue
            kept = m.metadata.get("kept")
            out.append(Outcome(r.storage_id, m.partition, int(kept.value) if kept is not None else 0))
        if len(records) < 500:
            return out
        after_storage_id = records[-1].storage_id


def inbox_sensor(
    main_job: "UnresolvedAssetJobDefinition",
    minimum_interval_seconds: int = 30,
    default_status: DefaultSensorStatus = DefaultSensorStatus.RUNNING,
    preset: str = "demo",
) -> SensorDefinition:
    """The sensor that watches the inbox: registers and ingests new settled recordings, and
    requests ``main_job`` with the training ``preset`` once ``inbox.retrain_threshold`` kept episodes
    have arrived."""
    cost = get_preset(preset).summary()

    @sensor(
        name=INBOX_SENSOR,
        jobs=[inbox_job, main_job],
        minimum_interval_seconds=minimum_interval_seconds,
        default_status=default_status,
        description="Watches the inbox folder (XEMBODY_INBOX, default <data>/inbox): each new recording, once "
        "unchanged for inbox.settle_s, becomes a partition of inbox_recordings and is ingested; after "
        f"inbox.retrain_threshold kept episodes, the main job retrains with preset {cost} (XEMBODY_RETRAIN_PRESET).",
    )
    def _inbox_sensor(context: SensorEvaluationContext, storage: StorageResource, inbox: InboxResource) -> SensorResult:
        spec = inbox.spec(storage)
        cursor = InboxCursor.from_json(context.cursor)
        outcomes = _inbox_outcomes(context.instance, cursor.after_storage_id)
        for o in outcomes:
            if o.kept == 0 and o.key not in cursor.counted:
                context.log.warning(f"inbox recording {o.key}: nothing kept, quarantined (see its materialization)")
        cursor = count_outcomes(cursor, outcomes)
        plan = plan_tick(cursor, scan_inbox(spec.folder), time.time(), spec.settle_s, spec.max_new_per_tick)
        cursor, batch = retrain_batch(plan.cursor, spec.retrain_threshold)
        for name, key in plan.duplicates:
            context.log.info(f"inbox: {name} has the content of {key}, already requested; not ingested again")
        requests = [
            RunRequest(run_key=key, partition_key=key, job_name=INBOX_JOB, tags={"xembody/inbox_name": name})
            for key, name in plan.new
        ]
        if batch is not None:
            context.log.info(f"inbox: {batch.episodes} new episodes in {len(batch.keys)} recordings: retraining")
            requests.append(
                RunRequest(
                    run_key=batch.run_key,
                    job_name=main_job.name,
                    run_config=preset_run_config(preset),
                    tags={TRIGGER_TAG: "inbox", PRESET_TAG: preset, "xembody/inbox_episodes": str(batch.episodes)},
                )
            )
        skip = None
        if not requests:
            where = "" if spec.folder.is_dir() else f" (folder {spec.folder} does not exist)"
            skip = SkipReason(
                f"inbox{where}: {len(plan.waiting)} recording(s) settling, {len(plan.known)} already requested, "
                f"{cursor.pending_episodes}/{spec.retrain_threshold} episodes towards the next retraining"
            )
        return SensorResult(
            run_requests=requests,
            skip_reason=skip,
            cursor=cursor.to_json(),
            dynamic_partitions_requests=[inbox_partitions.build_add_request([k for k, _ in plan.new])]
            if plan.new
            else [],
        )

    return _inbox_sensor


# ---------------------------------------------------------------------------------------------
# the cron rebuild

REBUILDING = [
    DagsterRunStatus.SUCCESS,
    DagsterRunStatus.QUEUED,
    DagsterRunStatus.NOT_STARTED,
    DagsterRunStatus.STARTING,
    DagsterRunStatus.STARTED,
]


def _last_rebuild_at(instance: DagsterInstance, job_name: str) -> float | None:
    """Creation time of the latest main run that succeeded or is queued or running."""
    records = instance.get_run_records(RunsFilter(job_name=job_name, statuses=REBUILDING), limit=1)
    return records[0].create_timestamp.timestamp() if records else None


def _newest_recording_at(instance: DagsterInstance) -> float | None:
    """Time of the latest materialization of a recordings partition or an accepted inbox recording."""
    times = []
    raw = instance.fetch_materializations(AssetKey("raw_recordings"), limit=1).records
    times += [r.timestamp for r in raw]
    before = None
    for _ in range(20):  # look back over at most 10,000 inbox materializations for an accepted one
        flt = AssetRecordsFilter(asset_key=inbox_recordings.key, before_storage_id=before)
        records = instance.fetch_materializations(flt, limit=500).records
        accepted = [r for r in records if r.asset_materialization and _kept(r.asset_materialization) > 0]
        if accepted:
            times.append(accepted[0].timestamp)
            break
        if len(records) < 500:
            break
        before = records[-1].storage_id
    return max(times) if times else None


def _kept(m) -> int:
    v = m.metadata.get("kept")
    return int(v.value) if v is not None else 0


def rebuild_schedule(
    main_job: "UnresolvedAssetJobDefinition",
    cron_schedule: str = "0 3 * * 1",
    execution_timezone: str = "UTC",
    default_status: DefaultScheduleStatus = DefaultScheduleStatus.RUNNING,
    name: str = "weekly_rebuild",
    preset: str = "full",
) -> ScheduleDefinition:
    """Reruns ``main_job`` on ``cron_schedule``; a tick with no recording materialized since the
    last main run (succeeded, queued or running) is skipped, so a running schedule costs nothing
    while no data arrives. The run trains with the training ``preset``."""
    cost = get_preset(preset).summary()

    @schedule(
        name=name,
        cron_schedule=cron_schedule,
        execution_timezone=execution_timezone,
        job=main_job,
        default_status=default_status,
        description=f"Rebuilds and retrains everything downstream of the recordings ({cron_schedule}, "
        f"{execution_timezone}; XEMBODY_REBUILD_CRON) when a recording arrived since the last main run, with "
        f"preset {cost} (XEMBODY_REBUILD_PRESET).",
    )
    def _rebuild(context: ScheduleEvaluationContext):
        reason = rebuild_skip_reason(
            _last_rebuild_at(context.instance, main_job.name), _newest_recording_at(context.instance)
        )
        if reason:
            return SkipReason(reason)
        return RunRequest(run_config=preset_run_config(preset), tags={TRIGGER_TAG: "schedule", PRESET_TAG: preset})

    return _rebuild
