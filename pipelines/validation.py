"""Stage 4: Drake validation of recorded and decoded actions, the policy runs, the champion alias and the report."""

import json
from pathlib import Path

import numpy as np
from dagster import (
    AssetCheckResult,
    AssetCheckSeverity,
    AssetExecutionContext,
    AutomationCondition,
    ConfigurableResource,
    MaterializeResult,
    MetadataValue,
    asset,
    asset_check,
)

from assets.core.files import atomic_write_bytes
from assets.windows.prepare import load_episode_info
from assets.windows.windowing import WindowConfig
from pipelines.prepare import (
    PrepareResource,
    _all_episodes,
    _prepared,
    _splits,
    dataset_splits,
    normalization_stats,
    synced_episodes,
)
from pipelines.resources import DatasetResource, MlflowResource, StorageResource
from sim_eval import tracking as T
from sim_eval.reports import validation_metrics, validation_plot
from sim_eval.validation import validate_chunk

VALIDATION_CHUNK = 16


class PolicyResource(ConfigurableResource):
    """Policy runs: seeds, and the gate a run must pass before it may become `champion`."""

    seeds: list[int] = [0, 1, 2, 3, 4]
    model_name: str = "xembody-policy"
    min_executable_rate: float = 0.8


def _validate_episode_chunks(robot: str, actions: np.ndarray, states: np.ndarray):
    out = []
    for s in range(0, len(actions), VALIDATION_CHUNK):
        out.append(validate_chunk(robot, actions[s:s + VALIDATION_CHUNK], states[s], check_collision=True))
    return out


@asset(deps=[synced_episodes], group_name="validate", automation_condition=AutomationCondition.eager(),
       description="Recorded source and target actions replayed on each robot in Drake (16-step chunks): "
       "executable rate and violations by kind, logged to MLflow.")
def recorded_validation(context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource,
                        mlflow: MlflowResource) -> MaterializeResult:
    rep, eps = _all_episodes(storage, dataset)
    results: dict[str, list] = {}
    per_episode = {}
    for e in eps:
        rs = _validate_episode_chunks(e.robot, e.features["action"], e.features["observation.state"])
        results.setdefault(e.robot, []).extend(rs)
        per_episode[e.uid] = {"chunks": len(rs), "executable": int(sum(r.executable for r in rs)),
                              "violations": {k: int(sum(r.counts.get(k, 0) for r in rs)) for k in rs[0].counts}}
    metrics = validation_metrics(results)
    cl = mlflow.client()
    run = cl.create_run(mlflow.experiment_id(cl), run_name=f"recorded-data/{dataset.get().name}", tags={
        T.POLICY_TAG: "recorded_validation", "dagster.run_id": context.run.run_id, "xembody.dataset_version": rep["fingerprint"]})
    rid = run.info.run_id
    for k, v in metrics.items():
        cl.log_metric(rid, k, v)
    report = {"dataset_version": rep["fingerprint"], "metrics": metrics, "episodes": per_episode}
    T.log_json_artifact(cl, rid, report, "recorded_validation.json")
    T.log_figure(cl, rid, validation_plot(results, "Recorded actions replayed in Drake"), "recorded_validation.png")
    cl.set_terminated(rid)
    atomic_write_bytes(_prepared(storage, dataset) / "recorded_validation.json",
                       json.dumps(report, indent=1, sort_keys=True).encode())
    return MaterializeResult(metadata={
        "executable_rate": metrics.get("drake/executable_rate", float("nan")),
        "chunks": int(metrics.get("drake/chunks", 0)),
        "per_robot": MetadataValue.json({r: metrics[f"drake/{r}/executable_rate"] for r in results}),
        "mlflow_run": rid,
    })


def _policy_inputs(storage, dataset):
    rep, eps = _all_episodes(storage, dataset)
    splits = _splits(storage, dataset)["episodes"]
    stats = json.loads((_prepared(storage, dataset) / "normalization_stats.json").read_text())
    info = {}
    for d in rep["datasets"].values():
        info.update(load_episode_info(Path(d["path"])))
    memory = [e for e in eps if splits[e.uid]["platform"] == "source" and splits[e.uid]["split"] == "train"]
    targets = [e for e in eps if splits[e.uid]["platform"] == "target" and splits[e.uid]["split"] != "train"]
    if not targets:  # a small dataset may have every target episode in train: evaluate on all of them
        targets = [e for e in eps if splits[e.uid]["platform"] == "target"]
    source_test = [e for e in eps if splits[e.uid]["platform"] == "source" and splits[e.uid]["split"] == "test"]
    return rep, stats, info, memory, targets, source_test


METHODS = {
    # name: (table, retrieval config overrides)
    "Retrieval + Retargeting (no training)": ("both", {}),
    "w/o Compatibility Gate": ("ablations", {"gate": False}),
    "w/o Embodiment-Aware Retrieval": ("ablations", {"gamma": 0.0}),
}


@asset(deps=[synced_episodes, dataset_splits, normalization_stats], group_name="policy",
       automation_condition=AutomationCondition.eager(),
       description="Policy runs on held-out target robots, one MLflow run per method and seed (nested under a "
       "parent run): APE, CEG, RCS, and the decoded target action chunks as an artifact.")
def policies(context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource,
             prepare: PrepareResource, mlflow: MlflowResource, policy: PolicyResource) -> MaterializeResult:
    from models.retrieval_baseline import RetrievalConfig, evaluate

    rep, stats, info, memory, targets, source_test = _policy_inputs(storage, dataset)
    wcfg = WindowConfig(prepare.n_obs_steps, prepare.chunk_size)
    cl = mlflow.client()
    exp = mlflow.experiment_id(cl)
    tags = {"dagster.run_id": context.run.run_id, "xembody.dataset_version": rep["fingerprint"]}
    parent = cl.create_run(exp, run_name=f"policies/{dataset.get().name}", tags={**tags, T.POLICY_TAG: "parent"})
    runs = []
    for method, (table, overrides) in METHODS.items():
        cfg = RetrievalConfig(**overrides)
        for seed in policy.seeds:
            ev = evaluate(memory, targets, source_test or memory, info, stats, cfg, wcfg, seed)
            r = cl.create_run(exp, run_name=f"{method} / seed {seed}", tags={
                **tags, T.POLICY_TAG: "policy", T.METHOD_TAG: method, T.TABLE_TAG: table, T.SEED_TAG: str(seed),
                "mlflow.parentRunId": parent.info.run_id})
            rid = r.info.run_id
            for k, v in {"target/ape": ev.ape_target, "source/ape": ev.ape_source, "target/ceg": ev.ceg,
                         "target/rcs": ev.rcs, **{f"target/{rb}/ape": v for rb, v in ev.ape_by_robot.items()}}.items():
                if np.isfinite(v):
                    cl.log_metric(rid, k, float(v))
            cl.log_param(rid, "retrieval", json.dumps(cfg.__dict__, sort_keys=True))
            decoded = {rb: np.stack(v) for rb, v in ev.decoded.items()}
            q0 = {rb: np.stack(v) for rb, v in ev.q_starts.items()}
            _log_decoded(cl, rid, decoded, q0)
            cl.set_terminated(rid)
            runs.append({"run_id": rid, "method": method, "seed": seed, "ape": ev.ape_target, "ceg": ev.ceg,
                         "rcs": ev.rcs})
            context.log.info(f"{method} seed {seed}: target APE {ev.ape_target:.3f}, CEG {ev.ceg:.3f}, RCS {ev.rcs:.3f}")
    cl.set_terminated(parent.info.run_id)
    doc = {"parent_run": parent.info.run_id, "runs": runs, "dataset_version": rep["fingerprint"]}
    atomic_write_bytes(_prepared(storage, dataset) / "policies.json", json.dumps(doc, indent=1).encode())
    mean_ape = {m: float(np.mean([r["ape"] for r in runs if r["method"] == m])) for m in METHODS}
    return MaterializeResult(metadata={"runs": len(runs), "parent_run": parent.info.run_id,
                                       "target_ape": MetadataValue.json(mean_ape)})


def _log_decoded(cl, run_id: str, decoded: dict, q0: dict) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "decoded_actions.npz"
        np.savez(p, **{f"{rb}__actions": a for rb, a in decoded.items()}, **{f"{rb}__q_start": q for rb, q in q0.items()})
        cl.log_artifact(run_id, str(p), "policy")


def load_decoded(cl, run_id: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        local = cl.download_artifacts(run_id, "policy/decoded_actions.npz", d)
        z = np.load(local)
        robots = sorted({k.split("__")[0] for k in z.files})
        return {rb: (z[f"{rb}__actions"], z[f"{rb}__q_start"]) for rb in robots}


def validate_policy_run(cl, run_id: str) -> dict[str, float]:
    """Validate a policy run's decoded chunks on their target robots; log drake/* metrics and artifacts."""
    decoded = load_decoded(cl, run_id)
    results = {rb: [validate_chunk(rb, a, q) for a, q in zip(acts, qs)] for rb, (acts, qs) in decoded.items()}
    metrics = validation_metrics(results)
    for k, v in metrics.items():
        cl.log_metric(run_id, k, v)
    report = {rb: [{"executable": r.executable, "counts": r.counts, "repair_size": r.repair_size} for r in rs]
              for rb, rs in results.items()}
    T.log_json_artifact(cl, run_id, {"metrics": metrics, "chunks": report}, "kinematic_validation.json")
    T.log_figure(cl, run_id, validation_plot(results, f"Decoded actions, run {run_id[:8]}"), "kinematic_validation.png")
    return metrics


@asset_check(asset=policies, blocking=True,
             description="Decoded target actions validated in Drake; the best run gets the MLflow alias `champion` "
             "only if its executable rate passes the threshold and its target APE beats the current champion.")
def kinematic_validation(storage: StorageResource, dataset: DatasetResource, mlflow: MlflowResource,
                         policy: PolicyResource) -> AssetCheckResult:
    doc = json.loads((_prepared(storage, dataset) / "policies.json").read_text())
    cl = mlflow.client()
    rates = {}
    for r in doc["runs"]:
        rates[r["run_id"]] = validate_policy_run(cl, r["run_id"]).get("drake/executable_rate", float("nan"))
    # Candidate: the run with the lowest target APE.
    best = min(doc["runs"], key=lambda r: r["ape"] if np.isfinite(r["ape"]) else np.inf)
    rate = rates[best["run_id"]]
    decision = T.promote_if_better(cl, policy.model_name, best["run_id"], rate, policy.min_executable_rate)
    return AssetCheckResult(
        passed=bool(np.isfinite(rate) and rate >= policy.min_executable_rate),
        severity=AssetCheckSeverity.ERROR,
        metadata={"candidate_run": best["run_id"], "candidate_method": best["method"],
                  "executable_rate": float(rate), "threshold": policy.min_executable_rate,
                  "champion_moved": decision.promoted, "decision": decision.reason,
                  "executable_rate_by_run": MetadataValue.json(rates)},
    )


@asset(deps=[policies, recorded_validation], group_name="report", automation_condition=AutomationCondition.eager(),
       description="Comparison tables (mean ± SD over seeds, paired t-tests) and plots, from MLflow, as files and "
       "as artifacts of the policies' parent run.")
def experiment_report(context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource,
                      mlflow: MlflowResource) -> MaterializeResult:
    from pipelines.compare import write_report

    cl = mlflow.client()
    doc = json.loads((_prepared(storage, dataset) / "policies.json").read_text())
    out = storage.path("reports", dataset.get().name)
    files = write_report(cl, mlflow.experiment, out, parent_run=doc["parent_run"],
                         run_ids=[r["run_id"] for r in doc["runs"]])
    for f in files:
        cl.log_artifact(doc["parent_run"], str(f), "report")
    text = (out / "baselines.txt").read_text() if (out / "baselines.txt").is_file() else ""
    return MaterializeResult(metadata={"files": MetadataValue.json([str(f) for f in files]),
                                       "table_1": MetadataValue.md(f"```\n{text}\n```")})


__all__ = ["PolicyResource", "experiment_report", "kinematic_validation", "policies", "recorded_validation"]
