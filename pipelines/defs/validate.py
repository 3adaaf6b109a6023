"""Stage 4a: the recorded actions of every kept episode replayed on its robot in Drake."""

from dagster import AssetExecutionContext, AutomationCondition, MaterializeResult, MetadataValue, asset

from models.experiment import tracking as T
from models.experiment.reports import validation_metrics, validation_plot
from models.experiment.validation_runs import validate_recordings
from pipelines.defs.ingest import synced_episodes
from pipelines.defs.prepare import PrepareResource
from pipelines.defs.resources import DatasetResource, MlflowResource, StorageResource, prepared, publish
from sim_eval.replay import replay_metrics


@asset(
    deps=[synced_episodes],
    group_name="validate",
    automation_condition=AutomationCondition.eager(),
    description="Recorded source and target actions replayed on each robot in Drake (chunks of the window "
    "chunk size): executable rate and violations by kind, logged to MLflow.",
)
def recorded_validation(
    context: AssetExecutionContext,
    storage: StorageResource,
    dataset: DatasetResource,
    prepare: PrepareResource,
    mlflow: MlflowResource,
) -> MaterializeResult:
    data = prepared(storage, dataset)
    version = data.report()["fingerprint"]
    results, per_episode, skipped = validate_recordings(data.episodes(), prepare.chunk_size)
    for uid, why in skipped.items():
        context.log.warning(f"recorded_validation: {uid} skipped ({why})")
    metrics = validation_metrics(results) | replay_metrics(per_episode)
    cl = mlflow.client()
    tags = {
        T.POLICY_TAG: "recorded_validation",
        "dagster.run_id": context.run.run_id,
        "xembody.dataset_version": version,
    }
    with T.tracked_run(cl, mlflow.experiment_id(cl), f"recorded-data/{dataset.get().name}", tags) as rid:
        T.log_metrics(cl, rid, metrics)
        report = {
            "dataset_version": version,
            "chunk_size": prepare.chunk_size,
            "metrics": metrics,
            "episodes": per_episode,
            "skipped": skipped,
        }
        T.log_json_artifact(cl, rid, report, "recorded_validation.json")
        T.log_figure(cl, rid, validation_plot(results, "Recorded actions replayed in Drake"), "recorded_validation.png")
    data.write_json("recorded_validation.json", report, allow_nan=True)
    publish(storage, dataset, "recorded_validation.json")
    return MaterializeResult(
        metadata={
            "executable_rate": metrics.get("drake/executable_rate", float("nan")),
            "chunks": int(metrics.get("drake/chunks", 0)),
            "per_robot": MetadataValue.json({r: metrics[f"drake/{r}/executable_rate"] for r in results}),
            "replay": MetadataValue.json({k: v for k, v in metrics.items() if "/replay_" in k}),
            "skipped": MetadataValue.json(skipped),
            "mlflow_run": rid,
        }
    )


__all__ = ["recorded_validation"]
