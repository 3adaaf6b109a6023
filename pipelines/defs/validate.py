"""Stage 4a: the recorded actions of every kept episode replayed on its robot in Drake."""

from dagster import AssetExecutionContext, MaterializeResult, MetadataValue

from models.experiment.validation_runs import RECORDED_VALIDATION_FILE, log_recorded_validation
from pipelines.defs.common import stage_asset
from pipelines.defs.ingest import synced_episodes
from pipelines.defs.prepare import PrepareResource
from pipelines.defs.resources import MlflowResource, ProjectResource


@stage_asset(
    "validate",
    [synced_episodes],
    "Recorded source and target actions replayed on each robot in Drake (chunks of the window "
    "chunk size): executable rate and violations by kind, logged to MLflow.",
)
def recorded_validation(
    context: AssetExecutionContext, project: ProjectResource, prepare: PrepareResource, mlflow: MlflowResource
) -> MaterializeResult:
    data = project.prepared()
    cl = mlflow.client()
    rec = log_recorded_validation(
        cl,
        mlflow.experiment_id(cl),
        f"recorded-data/{project.profile().name}",
        data.episodes(),
        prepare.chunk_size,
        data.report()["fingerprint"],
        tags={"dagster.run_id": context.run.run_id},
    )
    for uid, why in rec.skipped.items():
        context.log.warning(f"recorded_validation: {uid} skipped ({why})")
    data.write_json(RECORDED_VALIDATION_FILE, rec.report, allow_nan=True)
    project.publish(RECORDED_VALIDATION_FILE)
    metrics = rec.metrics
    return MaterializeResult(
        metadata={
            "executable_rate": metrics.get("drake/executable_rate", float("nan")),
            "chunks": int(metrics.get("drake/chunks", 0)),
            "per_robot": MetadataValue.json({r: metrics[f"drake/{r}/executable_rate"] for r in rec.robots}),
            "replay": MetadataValue.json({k: v for k, v in metrics.items() if "/replay_" in k}),
            "skipped": MetadataValue.json(rec.skipped),
            "mlflow_run": rec.run_id,
        }
    )


__all__ = ["recorded_validation"]
