"""Stage 2: semantic curation (RoboSQ) between ingestion and training.

``curation_judge`` trains the embedded judge on a labelled share, ``semantic_scores`` asks the
query of every episode through the pipelined engine, ``curated_episodes`` applies the operator
and writes the mask every later stage reads; ``curation_evaluation`` measures the judge on the
share it never saw (MLflow experiment ``curation``).
"""

import json

from dagster import (
    AssetCheckResult,
    AssetExecutionContext,
    Config,
    ConfigurableResource,
    MaterializeResult,
    MetadataValue,
)
from pydantic import Field

from assets.core.files import atomic_write_bytes
from assets.curation.engine import EngineConfig
from assets.curation.openai_backend import LOCAL_BASE_URL, OpenAIConfig
from assets.curation.queries import OperatorConfig
from assets.curation.sampling import LAYOUTS
from models.judge.training import DEFAULT_SHARE, EVAL_FRAMES
from pipelines.defs.common import blocking_check, check_result, json_metadata, stage_asset
from pipelines.defs.ingest import synced_episodes
from pipelines.defs.prepare import dataset_splits
from pipelines.defs.resources import MlflowResource, ProjectResource

CURATION_DIR = "curation"


class CurationResource(ConfigurableResource):
    """Which backend answers, and where answers are cached. The defaults are the domain's: the OpenAI
    backend's (``OpenAIConfig``), the engine's (``EngineConfig``) and the judge's labelled share."""

    backend: str = "embedded"  # embedded | openai
    base_url: str = LOCAL_BASE_URL
    model: str = ""
    api_key_env: str = OpenAIConfig.api_key_env
    timeout_s: float = OpenAIConfig.timeout_s
    max_retries: int = OpenAIConfig.max_retries
    concurrency: int = Field(EngineConfig.concurrency, description="episodes in flight, and backend calls at once")
    judge_share: float = Field(DEFAULT_SHARE, description="share of the episodes labelled to train the judge")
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
    frames: int = Field(EngineConfig.frames, description="frames sampled per episode")
    layout: str = Field(EngineConfig.layout, description="tile | stream")


class CuratedConfig(Config):
    mode: str = Field(OperatorConfig.mode, description="filter | score | sort | topk")
    tau: float = Field(OperatorConfig.tau, description="filter threshold on the query score")
    k: int = Field(OperatorConfig.k, description="topk: the k best episodes are kept")


class EvaluationConfig(Config):
    frames: list[int] = Field(list(EVAL_FRAMES), description="frame counts evaluated")
    layouts: list[str] = Field(list(LAYOUTS), description="prompt layouts evaluated")
    baselines: bool = Field(True, description="also run the embedding top-k baseline (encodes the frames)")


def _dir(project: ProjectResource):
    return project.prepared().path(CURATION_DIR)


def _refs(project: ProjectResource):
    from assets.curation.engine import list_episodes

    return list_episodes(project.prepared().dataset_dirs())


@stage_asset(
    "curate",
    [synced_episodes, dataset_splits],
    "The embedded judge trained on a labelled share (<= 20 %, never a test episode); its checkpoint "
    "is an MLflow model (experiment `curation`).",
)
def curation_judge(
    context: AssetExecutionContext, project: ProjectResource, curation: CurationResource, mlflow: MlflowResource
) -> MaterializeResult:
    from models.judge.curation_stage import log_judge
    from models.judge.training import episode_labels, judge_share, train_judge

    data = project.prepared()
    refs = _refs(project)
    labels = episode_labels(refs)
    share = judge_share(refs, data.splits(curated=False), curation.judge_share)
    trained = train_judge(refs, labels, share, _engine_cfg(EngineConfig.frames, EngineConfig.layout, curation))
    folder = _dir(project) / "judge"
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
    project.publish(f"{CURATION_DIR}/judge")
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
    kw = {} if threshold is None else {"residual_threshold": threshold}
    return EngineConfig(frames=frames, layout=layout, concurrency=curation.concurrency, **kw)


def _threshold(project: ProjectResource) -> float:
    p = _dir(project) / "judge" / "training.json"
    if not p.is_file():
        raise FileNotFoundError(f"{p}: missing; materialize 'curation_judge' first")
    return float(json.loads(p.read_text())["residual_threshold"])


@stage_asset(
    "curate",
    [curation_judge],
    "The query's answers for every kept episode (load -> decode -> infer, pipelined; answers cached "
    "by content hash, frames, prompt, backend and model).",
)
def semantic_scores(
    context: AssetExecutionContext, config: ScoresConfig, project: ProjectResource, curation: CurationResource
) -> MaterializeResult:
    from models.judge.curation_stage import SCORES_FILE, run_scores

    out = _dir(project)
    cfg = _engine_cfg(config.frames, config.layout, curation, _threshold(project))
    backend = curation.build(out / "judge")
    cache = project.storage.path(curation.cache)
    summary = run_scores(_refs(project), config.query, backend, cfg, cache, out, log=context.log.info)
    project.publish(f"{CURATION_DIR}/{SCORES_FILE}")
    return MaterializeResult(metadata=json_metadata(summary))


@blocking_check(
    semantic_scores, "Every episode has an answer to every condition or a recorded error (or a predicate's reason)."
)
def scores_complete(project: ProjectResource) -> AssetCheckResult:
    from models.judge.curation_stage import read_scores

    doc = read_scores(_dir(project))
    conds = [c["name"] for c in doc["query"]["conditions"]]
    bad = [
        a["uid"]
        for a in doc["answers"]
        if a["rejected"] is None
        and any(c not in a["values"] and c not in a["errors"] for c in conds)
        and "_engine" not in a["errors"]
    ]
    n_in = len(_refs(project))
    return check_result(
        not bad and len(doc["answers"]) == n_in, episodes=len(doc["answers"]), inputs=n_in, unanswered=bad[:20]
    )


@stage_asset(
    "curate",
    [semantic_scores],
    "The curated view: a versioned episode mask (kept / filtered with the reason) with provenance; "
    "splits, statistics, windows, the memory bank and training read it. No video is re-encoded.",
)
def curated_episodes(
    context: AssetExecutionContext, config: CuratedConfig, project: ProjectResource
) -> MaterializeResult:
    from assets.windows.prepared import CURATED_FILE
    from models.judge.curation_stage import mask_from_scores

    data = project.prepared()
    mask = mask_from_scores(_dir(project), config.mode, config.tau, config.k, data.report()["fingerprint"])
    h = data.write_json(CURATED_FILE, mask)
    project.publish(CURATED_FILE)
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


@blocking_check(curated_episodes, "Conservation: kept + filtered + quarantined = input episodes; provenance complete.")
def curated_conservation(project: ProjectResource) -> AssetCheckResult:
    from assets.curation.mask import provenance_missing

    data = project.prepared()
    mask, rep = data.curated_mask(), data.report()
    if mask is None:
        return AssetCheckResult(passed=False, metadata={"error": "no curated_episodes.json"})
    kept = sum(1 for e in mask["episodes"].values() if e["status"] == "kept")
    filtered = sum(1 for e in mask["episodes"].values() if e["status"] == "filtered")
    quarantined = len(rep["quarantined"])
    missing = provenance_missing(mask)
    return check_result(
        kept + filtered + quarantined == rep["episodes_in"] and not missing,
        inputs=rep["episodes_in"],
        kept=kept,
        filtered=filtered,
        quarantined=quarantined,
        provenance_missing=missing[:20],
    )


@stage_asset(
    "curate",
    [curation_judge],
    "Failure and calibration-error detection on the share the judge never saw, against seed 002's "
    "baselines; F1 against frames per layout, confusion per failure kind (MLflow experiment `curation`).",
)
def curation_evaluation(
    context: AssetExecutionContext, config: EvaluationConfig, project: ProjectResource, mlflow: MlflowResource
) -> MaterializeResult:
    from models.judge.curation_stage import run_evaluation

    folder = _dir(project)
    res, run_id = run_evaluation(
        _refs(project),
        folder,
        tuple(config.frames),
        tuple(config.layouts),
        config.baselines,
        mlflow.client(),
        mlflow.config(),
        log=context.log.info,
    )
    project.publish(f"{CURATION_DIR}/evaluation.json", f"{CURATION_DIR}/curation_f1.png")
    n = EngineConfig.frames if EngineConfig.frames in config.frames else config.frames[-1]
    head, resid = f"judge/{config.layouts[0]}/n{n}", f"residual/n{n}"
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
