"""Stage 2: semantic curation (RoboSQ) between ingestion and training.

``curation_judge`` trains the embedded judge on a labelled share, ``semantic_scores`` asks the
query of every episode through the pipelined engine, ``curated_episodes`` applies the operator
and writes the mask every later stage reads; ``curation_evaluation`` measures the judge on the
share it never saw (MLflow experiment ``curation``).
"""

import json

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

from assets.core.files import atomic_write_bytes
from pipelines.defs.ingest import synced_episodes
from pipelines.defs.prepare import dataset_splits
from pipelines.defs.resources import DatasetResource, MlflowResource, StorageResource, prepared, publish

CURATION_DIR = "curation"


class CurationResource(ConfigurableResource):
    """Which backend answers, and where answers are cached."""

    backend: str = "embedded"  # embedded | openai
    base_url: str = "http://127.0.0.1:8000/v1"
    model: str = ""
    api_key_env: str = "OPENAI_API_KEY"
    timeout_s: float = 30.0
    max_retries: int = 3
    concurrency: int = 2
    judge_share: float = 0.2
    cache: str = "curation_cache.sqlite"  # under the storage root: answers are content-addressed

    def build(self, judge_dir):
        from models.judge.curation_stage import make_backend

        return make_backend(
            self.backend,
            judge_dir,
            self.base_url,
            self.model,
            self.api_key_env,
            self.timeout_s,
            self.max_retries,
            self.concurrency,
        )


class ScoresConfig(Config):
    query: str = Field("clean", description="built-in query (clean, quality, task_success, ...) or a question")
    frames: int = Field(6, description="frames sampled per episode")
    layout: str = Field("tile", description="tile | stream")


class CuratedConfig(Config):
    mode: str = Field("filter", description="filter | score | sort | topk")
    tau: float = Field(0.5, description="filter threshold on the query score")
    k: int = Field(100, description="top-k")


class EvaluationConfig(Config):
    frames: list[int] = Field([2, 4, 6, 8, 10], description="frame counts evaluated")
    layouts: list[str] = Field(["tile", "stream"], description="prompt layouts evaluated")
    baselines: bool = Field(True, description="also run the embedding top-k baseline (encodes the frames)")


def _dir(storage: StorageResource, dataset: DatasetResource):
    return prepared(storage, dataset).path(CURATION_DIR)


def _refs(storage: StorageResource, dataset: DatasetResource):
    from assets.curation.engine import list_episodes

    return list_episodes(prepared(storage, dataset).dataset_dirs())


@asset(
    deps=[synced_episodes, dataset_splits],
    group_name="curate",
    automation_condition=AutomationCondition.eager(),
    description="The embedded judge trained on a labelled share (<= 20 %, never a test episode); its checkpoint "
    "is an MLflow model (experiment `curation`).",
)
def curation_judge(
    context: AssetExecutionContext,
    storage: StorageResource,
    dataset: DatasetResource,
    curation: CurationResource,
    mlflow: MlflowResource,
) -> MaterializeResult:
    from models.judge.curation_stage import log_judge
    from models.judge.training import episode_labels, judge_share, train_judge

    data = prepared(storage, dataset)
    refs = _refs(storage, dataset)
    labels = episode_labels(refs)
    share = judge_share(refs, data.splits(curated=False), curation.judge_share)
    trained = train_judge(refs, labels, share, _engine_cfg(6, "tile", curation))
    folder = _dir(storage, dataset) / "judge"
    trained.judge.save(folder)
    doc = {
        "residual_threshold": trained.residual_threshold,
        "share": share,
        "positives": trained.positives,
        "notes": trained.notes,
    }
    for note in trained.notes:
        context.log.warning(note)
    atomic_write_bytes(folder / "training.json", json.dumps(doc, indent=1).encode())
    run_id = log_judge(mlflow.client(), mlflow.config(), folder, doc)
    publish(storage, dataset, f"{CURATION_DIR}/judge")
    context.log.info(f"judge trained on {len(share)} episodes ({trained.positives} failures); run {run_id}")
    return MaterializeResult(
        metadata={
            "share": len(share),
            "failures_in_share": trained.positives,
            "residual_threshold": trained.residual_threshold,
            "mlflow_run": run_id,
            "notes": MetadataValue.json(trained.notes),
        }
    )


def _engine_cfg(frames: int, layout: str, curation: CurationResource, threshold: float | None = None):
    from assets.curation.engine import EngineConfig

    kw = {} if threshold is None else {"residual_threshold": threshold}
    return EngineConfig(frames=frames, layout=layout, concurrency=curation.concurrency, **kw)


def _threshold(storage: StorageResource, dataset: DatasetResource) -> float:
    p = _dir(storage, dataset) / "judge" / "training.json"
    if not p.is_file():
        raise FileNotFoundError(f"{p}: missing; materialize 'curation_judge' first")
    return float(json.loads(p.read_text())["residual_threshold"])


@asset(
    deps=[curation_judge],
    group_name="curate",
    automation_condition=AutomationCondition.eager(),
    description="The query's answers for every kept episode (load -> decode -> infer, pipelined; answers cached "
    "by content hash, frames, prompt, backend and model).",
)
def semantic_scores(
    context: AssetExecutionContext,
    config: ScoresConfig,
    storage: StorageResource,
    dataset: DatasetResource,
    curation: CurationResource,
) -> MaterializeResult:
    from models.judge.curation_stage import SCORES_FILE, run_scores

    out = _dir(storage, dataset)
    cfg = _engine_cfg(config.frames, config.layout, curation, _threshold(storage, dataset))
    backend = curation.build(out / "judge")
    summary = run_scores(
        _refs(storage, dataset), config.query, backend, cfg, storage.path(curation.cache), out, log=context.log.info
    )
    publish(storage, dataset, f"{CURATION_DIR}/{SCORES_FILE}")
    return MaterializeResult(
        metadata={k: MetadataValue.json(v) if isinstance(v, dict) else v for k, v in summary.items()}
    )


@asset_check(
    asset=semantic_scores,
    blocking=True,
    description="Every episode has an answer to every condition or a recorded error (or a predicate's reason).",
)
def scores_complete(storage: StorageResource, dataset: DatasetResource) -> AssetCheckResult:
    from models.judge.curation_stage import read_scores

    doc = read_scores(_dir(storage, dataset))
    conds = [c["name"] for c in doc["query"]["conditions"]]
    bad = [
        a["uid"]
        for a in doc["answers"]
        if a["rejected"] is None
        and any(c not in a["values"] and c not in a["errors"] for c in conds)
        and "_engine" not in a["errors"]
    ]
    n_in = len(_refs(storage, dataset))
    return AssetCheckResult(
        passed=not bad and len(doc["answers"]) == n_in,
        severity=AssetCheckSeverity.ERROR,
        metadata={"episodes": len(doc["answers"]), "inputs": n_in, "unanswered": MetadataValue.json(bad[:20])},
    )


@asset(
    deps=[semantic_scores],
    group_name="curate",
    automation_condition=AutomationCondition.eager(),
    description="The curated view: a versioned episode mask (kept / filtered with the reason) with provenance; "
    "splits, statistics, windows, the memory bank and training read it. No video is re-encoded.",
)
def curated_episodes(
    context: AssetExecutionContext, config: CuratedConfig, storage: StorageResource, dataset: DatasetResource
) -> MaterializeResult:
    from assets.windows.prepared import CURATED_FILE
    from models.judge.curation_stage import mask_from_scores

    data = prepared(storage, dataset)
    mask = mask_from_scores(_dir(storage, dataset), config.mode, config.tau, config.k, data.report()["fingerprint"])
    h = data.write_json(CURATED_FILE, mask)
    publish(storage, dataset, CURATED_FILE)
    c = mask["counts"]
    context.log.info(f"curation kept {c['kept']} of {len(mask['episodes'])} episodes ({c['filtered']} filtered)")
    reasons: dict[str, int] = {}
    for e in mask["episodes"].values():
        if e["reason"]:
            key = e["reason"].split(" ")[0].rstrip(":")
            reasons[key] = reasons.get(key, 0) + 1
    return MaterializeResult(
        metadata={
            "kept": c["kept"],
            "filtered": c["filtered"],
            "errors": c["errors"],
            "reasons": MetadataValue.json(reasons),
            "query": mask["query"]["name"],
            "backend": f"{mask['backend']}:{mask['model']}",
            "sha": h,
        }
    )


@asset_check(
    asset=curated_episodes,
    blocking=True,
    description="Conservation: kept + filtered + quarantined = input episodes; provenance complete.",
)
def curated_conservation(storage: StorageResource, dataset: DatasetResource) -> AssetCheckResult:
    from assets.curation.mask import provenance_missing

    data = prepared(storage, dataset)
    mask, rep = data.curated_mask(), data.report()
    if mask is None:
        return AssetCheckResult(passed=False, metadata={"error": "no curated_episodes.json"})
    kept = sum(1 for e in mask["episodes"].values() if e["status"] == "kept")
    filtered = sum(1 for e in mask["episodes"].values() if e["status"] == "filtered")
    quarantined = len(rep["quarantined"])
    missing = provenance_missing(mask)
    return AssetCheckResult(
        passed=kept + filtered + quarantined == rep["episodes_in"] and not missing,
        severity=AssetCheckSeverity.ERROR,
        metadata={
            "inputs": rep["episodes_in"],
            "kept": kept,
            "filtered": filtered,
            "quarantined": quarantined,
            "provenance_missing": MetadataValue.json(missing[:20]),
        },
    )


@asset(
    deps=[curation_judge],
    group_name="curate",
    automation_condition=AutomationCondition.eager(),
    description="Failure and calibration-error detection on the share the judge never saw, against seed 002's "
    "baselines; F1 against frames per layout, confusion per failure kind (MLflow experiment `curation`).",
)
def curation_evaluation(
    context: AssetExecutionContext,
    config: EvaluationConfig,
    storage: StorageResource,
    dataset: DatasetResource,
    mlflow: MlflowResource,
) -> MaterializeResult:
    from models.judge.curation_stage import run_evaluation

    folder = _dir(storage, dataset)
    res, run_id = run_evaluation(
        _refs(storage, dataset),
        folder,
        tuple(config.frames),
        tuple(config.layouts),
        config.baselines,
        mlflow.client(),
        mlflow.config(),
        log=context.log.info,
    )
    publish(storage, dataset, f"{CURATION_DIR}/evaluation.json", f"{CURATION_DIR}/curation_f1.png")
    head = f"judge/{config.layouts[0]}/n{6 if 6 in config.frames else config.frames[-1]}"
    resid = f"residual/n{6 if 6 in config.frames else config.frames[-1]}"
    return MaterializeResult(
        metadata={
            "failure_f1": res["failure"].get(head, {}).get("f1", float("nan")),
            "calibration_f1": res["calibration"][resid]["f1"],
            "episodes": res["episodes"],
            "mlflow_run": run_id,
            "report": MetadataValue.path(str(folder / "evaluation.json")),
        }
    )


CURATION_ASSETS = [curation_judge, semantic_scores, curated_episodes, curation_evaluation]
CURATION_CHECKS = [scores_complete, curated_conservation]
