"""Stage 4b: the policy runs, their Drake validation and `champion` alias, and the experiment report."""

import math

from dagster import (
    AssetCheckResult,
    AssetCheckSeverity,
    AssetExecutionContext,
    AutomationCondition,
    Config,
    ConfigurableResource,
    MaterializeResult,
    MetadataValue,
    asset,
    asset_check,
)
from pydantic import Field

from pipelines.prepare import PrepareResource, dataset_splits, normalization_stats, synced_episodes
from pipelines.resources import DatasetResource, MlflowResource, StorageResource, prepared
from pipelines.validation import recorded_validation

POLICIES_FILE = "policies.json"
RAW_RATE = "drake/raw_executable_rate"


class PolicyResource(ConfigurableResource):
    """The gate a policy run must pass before it may become `champion`, and the registered model's name."""

    model_name: str = "xembody-policy"
    min_executable_rate: float = 0.8


class PoliciesConfig(Config):
    """Run config of ``policies``."""

    seeds: list[int] = Field([0, 1, 2, 3, 4], description="one run per method and seed")
    methods: list[str] = Field([], description="methods to run (empty: all of models.experiments.METHODS)")


@asset(
    deps=[synced_episodes, dataset_splits, normalization_stats],
    group_name="policy",
    automation_condition=AutomationCondition.eager(),
    description="Policy runs on held-out target robots, one MLflow run per method and seed (nested under a "
    "parent run): APE, CEG, RCS, and the decoded target action chunks as an artifact.",
)
def policies(
    context: AssetExecutionContext,
    config: PoliciesConfig,
    storage: StorageResource,
    dataset: DatasetResource,
    prepare: PrepareResource,
    mlflow: MlflowResource,
) -> MaterializeResult:
    from models.experiments import METHODS, policy_data, run_policy_experiment

    unknown = sorted(set(config.methods) - set(METHODS))
    if unknown:
        raise ValueError(f"policies: unknown method(s) {unknown}; known: {sorted(METHODS)}")
    methods = {m: spec for m, spec in METHODS.items() if not config.methods or m in config.methods}
    data = policy_data(prepared(storage, dataset))
    cl = mlflow.client()
    tags = {"dagster.run_id": context.run.run_id, "xembody.dataset_version": data.version}
    parent, runs = run_policy_experiment(
        cl,
        mlflow.experiment_id(cl),
        data,
        prepare.window_config(),
        config.seeds,
        f"policies/{dataset.get().name}",
        tags,
        methods,
        log=context.log.info,
    )
    doc = {"parent_run": parent, "runs": [r.__dict__ for r in runs], "dataset_version": data.version}
    prepared(storage, dataset).write_json(POLICIES_FILE, doc, allow_nan=True)
    mean_ape = {
        m: sum(r.ape for r in runs if r.method == m) / max(1, sum(r.method == m for r in runs)) for m in methods
    }
    return MaterializeResult(
        metadata={"runs": len(runs), "parent_run": parent, "target_ape": MetadataValue.json(mean_ape)}
    )


def _policies_doc(storage: StorageResource, dataset: DatasetResource) -> dict:
    return prepared(storage, dataset).read_json(POLICIES_FILE, "policies")


@asset_check(
    asset=policies,
    blocking=True,
    description="Decoded target actions validated in Drake as decoded (before repair); the best run gets the "
    "MLflow alias `champion` only if that raw executable rate passes the threshold and its target APE beats "
    "the current champion.",
)
def kinematic_validation(
    storage: StorageResource, dataset: DatasetResource, mlflow: MlflowResource, policy: PolicyResource
) -> AssetCheckResult:
    from sim_eval import tracking as T
    from sim_eval.run_validation import validate_policy_run

    doc = _policies_doc(storage, dataset)
    cl = mlflow.client()
    metrics = {r["run_id"]: validate_policy_run(cl, r["run_id"]) for r in doc["runs"]}
    # The gate judges the chunks as the policy decoded them, before the validator's repair.
    rates = {rid: m.get(RAW_RATE, math.nan) for rid, m in metrics.items()}
    # Candidate: the run with the lowest target APE.
    best = min(doc["runs"], key=lambda r: r["ape"] if math.isfinite(r["ape"]) else math.inf)
    rate = rates[best["run_id"]]
    decision = T.promote_if_better(
        cl, policy.model_name, best["run_id"], rate, policy.min_executable_rate, rate_name=RAW_RATE
    )
    return AssetCheckResult(
        passed=bool(math.isfinite(rate) and rate >= policy.min_executable_rate),
        severity=AssetCheckSeverity.ERROR,
        metadata={
            "candidate_run": best["run_id"],
            "candidate_method": best["method"],
            "raw_executable_rate": float(rate),
            "repaired_executable_rate": float(metrics[best["run_id"]].get("drake/executable_rate", math.nan)),
            "mean_repair": float(metrics[best["run_id"]].get("drake/raw_mean_repair", math.nan)),
            "threshold": policy.min_executable_rate,
            "champion_moved": decision.promoted,
            "decision": decision.reason,
            "raw_executable_rate_by_run": MetadataValue.json(rates),
        },
    )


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
    from sim_eval.comparison import write_report

    cl = mlflow.client()
    doc = _policies_doc(storage, dataset)
    out = storage.path("reports", dataset.get().name)
    files = write_report(
        cl, mlflow.experiment, out, parent_run=doc["parent_run"], run_ids=[r["run_id"] for r in doc["runs"]]
    )
    for f in files:
        cl.log_artifact(doc["parent_run"], str(f), "report")
    text = (out / "baselines.txt").read_text() if (out / "baselines.txt").is_file() else ""
    return MaterializeResult(
        metadata={
            "files": MetadataValue.json([str(f) for f in files]),
            "table_1": MetadataValue.md(f"```\n{text}\n```"),
        }
    )


__all__ = ["PoliciesConfig", "PolicyResource", "experiment_report", "kinematic_validation", "policies"]
