"""The report group: comparison tables and plots of the policy runs, from MLflow."""

from dagster import AssetExecutionContext, AutomationCondition, MaterializeResult, MetadataValue, asset

from pipelines.defs.policy import policies, policies_doc
from pipelines.defs.resources import DatasetResource, MlflowResource, StorageResource
from pipelines.defs.validate import recorded_validation


@asset(
    deps=[policies, recorded_validation],
    group_name="report",
    automation_condition=AutomationCondition.eager(),
    description="Comparison tables (mean ± SD over seeds, paired t-tests) and plots, from MLflow, as files and "
    "as artifacts of the policies' parent run.",
)
def experiment_report(
    context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource, mlflow: MlflowResource
) -> MaterializeResult:
    from models.experiment.comparison import write_report

    cl = mlflow.client()
    doc = policies_doc(storage, dataset)
    out = storage.path("reports", dataset.get().name)
    files = write_report(
        cl, mlflow.experiment, out, parent_run=doc["parent_run"], run_ids=[r["run_id"] for r in doc["runs"]]
    )
    storage.push("reports", dataset.get().name)
    for f in files:
        cl.log_artifact(doc["parent_run"], str(f), "report")
    text = (out / "baselines.txt").read_text() if (out / "baselines.txt").is_file() else ""
    return MaterializeResult(
        metadata={
            "files": MetadataValue.json([str(f) for f in files]),
            "table_1": MetadataValue.md(f"```\n{text}\n```"),
        }
    )


__all__ = ["experiment_report"]
