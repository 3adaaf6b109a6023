"""The report group: comparison tables and plots of the policy runs, from MLflow."""

from dagster import AssetExecutionContext, MaterializeResult, MetadataValue

from pipelines.defs.common import stage_asset
from pipelines.defs.policy import payoff_markdown, policies, policies_doc
from pipelines.defs.resources import MlflowResource, ProjectResource
from pipelines.defs.validate import recorded_validation


@stage_asset(
    "report",
    [policies, recorded_validation],
    "Comparison tables (mean ± SD over seeds, paired t-tests) and plots, from MLflow, as files and "
    "as artifacts of the policies' parent run; Table 4 (curation pays off?) where `policies` ran the "
    "curation comparison.",
)
def experiment_report(
    context: AssetExecutionContext, project: ProjectResource, mlflow: MlflowResource
) -> MaterializeResult:
    from models.experiment.comparison import CURATION_FILE, write_report

    cl = mlflow.client()
    doc = policies_doc(project)
    name = project.profile().name
    out = project.storage.path("reports", name)
    payoff = doc.get("curation_payoff") or {}
    files = write_report(
        cl,
        mlflow.experiment,
        out,
        parent_run=doc["parent_run"],
        run_ids=[r["run_id"] for r in doc["runs"]],
        curation_runs=[r["run_id"] for r in payoff.get("runs", [])],
        curation_note=payoff_markdown(doc.get("curation_payoff")) if "runs" not in payoff else "",
    )
    project.storage.push("reports", name)
    for f in files:
        cl.log_artifact(doc["parent_run"], str(f), "report")
    text = (out / "baselines.txt").read_text() if (out / "baselines.txt").is_file() else ""
    curation = (out / CURATION_FILE).read_text() if (out / CURATION_FILE).is_file() else ""
    return MaterializeResult(
        metadata={
            "files": MetadataValue.json([str(f) for f in files]),
            "table_1": MetadataValue.md(f"```\n{text}\n```"),
            "table_4_curation_pays_off": MetadataValue.md(f"```\n{curation}\n```"),
        }
    )


__all__ = ["experiment_report"]
