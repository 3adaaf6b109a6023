"""The policy group: frozen-encoder features, the memory bank, and the policy runs with their Drake gate
and the `champion` alias."""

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

from pipelines.defs.ingest import synced_episodes
from pipelines.defs.prepare import PrepareResource, dataset_splits, normalization_stats
from pipelines.defs.resources import DatasetResource, MlflowResource, StorageResource, prepared, publish

MEMORY_DIR = "memory_bank"


class PolicyInputsResource(ConfigurableResource):
    """What the learned policy reads: the image encoder's resolution, which window starts each role
    uses, the retrieval weights the stored index is built for, and the feature cache folder."""

    image_px: int = 96  # EfficientNet-Lite0 input; measured in benchmarks/image_encoder.py
    feature_stride: int = 2
    train_stride: int = 2
    memory_stride: int = 4
    eval_stride: int = 8
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 1.0
    cache: str = "features"  # under the storage root; content-hash keyed, shared by profiles

    def sampling(self):
        from models.ravla.windows import WindowSampling

        return WindowSampling(self.feature_stride, self.train_stride, self.memory_stride, self.eval_stride)

    def base_config(self, prepare: PrepareResource, **overrides):
        from models.ravla.configuration_ravla import RAVLAConfig

        return RAVLAConfig(
            chunk_size=prepare.chunk_size, alpha=self.alpha, beta=self.beta, gamma=self.gamma, **overrides
        )


def features_path(storage: StorageResource, dataset: DatasetResource):
    """Where ``frame_features`` writes the features of the configured profile."""
    from models.encoders.dataset_features import FEATURES_FILE

    return prepared(storage, dataset).path(FEATURES_FILE)


@asset(
    deps=[synced_episodes, dataset_splits, "curated_episodes"],
    group_name="policy",
    automation_condition=AutomationCondition.eager(),
    description="Frozen EfficientNet-Lite0 features of the frames the windows read and MiniLM features of every "
    "instruction and embodiment prompt, cached by content hash (a re-run of unchanged data encodes nothing).",
)
def frame_features(
    context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource, inputs: PolicyInputsResource
) -> MaterializeResult:
    from tqdm import tqdm

    from models.encoders.dataset_features import compute_features, save_features

    data = prepared(storage, dataset)
    episodes = data.registered_episodes()
    total = sum(len(range(0, e.n_ticks, inputs.feature_stride)) for e in episodes)
    with tqdm(total=total, desc="frame features", unit="frame", disable=None) as bar:
        feats, rep = compute_features(
            data,
            episodes,
            data.episode_info(),
            inputs.sampling(),
            storage.path(inputs.cache),
            inputs.image_px,
            progress=bar.update,
        )
    sha = save_features(features_path(storage, dataset), feats)
    publish(storage, dataset, features_path(storage, dataset).name)
    context.log.info(f"{rep.frames} frames ({rep.image_misses} newly encoded), {rep.texts} texts")
    return MaterializeResult(
        metadata={
            "frames": rep.frames,
            "newly_encoded": rep.image_misses,
            "texts": rep.texts,
            "image_encoder": rep.image_encoder,
            "text_encoder": rep.text_encoder,
            "sha": sha,
        }
    )


@asset(
    deps=[frame_features, normalization_stats, dataset_splits],
    group_name="policy",
    automation_condition=AutomationCondition.eager(),
    description="Experience of the source robots' training split only: one item per window (features, embodiment, "
    "normalized action chunk, episode) as Parquet, with a faiss index for the retrieval score.",
)
def memory_bank(
    context: AssetExecutionContext,
    storage: StorageResource,
    dataset: DatasetResource,
    prepare: PrepareResource,
    inputs: PolicyInputsResource,
) -> MaterializeResult:
    from models.encoders.dataset_features import load_features
    from models.experiment.policy_experiment import policy_data
    from models.ravla.windows import episode_tensors, window_set
    from models.retrieval.index import RetrievalWeights
    from models.retrieval.memory_bank import MemoryBank

    data = prepared(storage, dataset)
    pdata = policy_data(data)
    cfg = inputs.base_config(prepare)
    feats = load_features(features_path(storage, dataset))
    tensors = [episode_tensors(e, pdata.info, pdata.stats, cfg) for e in pdata.memory]
    bank = MemoryBank.build(window_set(tensors, inputs.memory_stride, feats, cfg, kinematic_map=False))
    manifest = bank.save(data.path(MEMORY_DIR), pdata.splits, RetrievalWeights(inputs.alpha, inputs.beta, inputs.gamma))
    publish(storage, dataset, MEMORY_DIR)
    context.log.info(f"memory bank: {manifest['items']} items from {manifest['episodes']} episodes")
    return MaterializeResult(
        metadata={
            "items": manifest["items"],
            "episodes": manifest["episodes"],
            "robots": MetadataValue.json(manifest["robots"]),
            "path": str(data.path(MEMORY_DIR)),
        }
    )


@asset_check(
    asset=memory_bank,
    blocking=True,
    description="No item of a target robot, or of a val/test episode, is in the memory bank.",
)
def memory_bank_no_leakage(storage: StorageResource, dataset: DatasetResource) -> AssetCheckResult:
    from models.retrieval.memory_bank import leakage

    data = prepared(storage, dataset)
    problems = leakage(data.path(MEMORY_DIR), data.splits())
    return AssetCheckResult(
        passed=not problems,
        severity=AssetCheckSeverity.ERROR,
        metadata={"problems": len(problems), "examples": MetadataValue.json(problems[:10])},
    )


POLICIES_FILE = "policies.json"
RAW_RATE = "drake/raw_executable_rate"


class PolicyResource(ConfigurableResource):
    """The gate a policy run must pass before it may become `champion`, and the registered model's name."""

    model_name: str = "xembody-policy"
    min_executable_rate: float = 0.8


class PoliciesConfig(Config):
    """Run config of ``policies``."""

    seeds: list[int] = Field([0, 1, 2, 3, 4], description="one run per method and seed")
    methods: list[str] = Field(
        [], description="methods to run (empty: all of models.experiment.policy_experiment.METHODS)"
    )
    epochs: int = Field(30, description="training epochs of every learned method (AdamW, lr 1e-4, batch 32)")
    fine_tune_epochs: int = Field(10, description="epochs on the target few-shot share (fine-tuning baseline)")
    gate_label_pairs: int = Field(400, description="(query, item) pairs labelled in Drake to supervise the gate")
    rcs_windows_per_robot: int = Field(
        8, description="target windows per robot whose retrieved items are checked (RCS)"
    )
    decoded_per_robot: int = Field(24, description="decoded target chunks per robot kept for Drake validation")
    log_models: str = Field(
        "proposed", description='which learned runs log an MLflow model: "proposed" (the full method), "all", "none"'
    )


@asset(
    deps=[synced_episodes, dataset_splits, normalization_stats, frame_features, memory_bank],
    group_name="policy",
    automation_condition=AutomationCondition.eager(),
    description="The retrieval-augmented VLA, its baselines and ablations, trained on the source robots and scored "
    "on held-out target robots: one MLflow run per method and seed (nested under a parent run) with per-epoch "
    "losses, APE, CEG, RCS, the decoded target chunks and, for the full method, the policy as an MLflow model.",
)
def policies(
    context: AssetExecutionContext,
    config: PoliciesConfig,
    storage: StorageResource,
    dataset: DatasetResource,
    prepare: PrepareResource,
    inputs: PolicyInputsResource,
    mlflow: MlflowResource,
) -> MaterializeResult:
    from models.experiment.policy_experiment import METHODS, Budgets, experiment_inputs, run_policy_experiment

    unknown = sorted(set(config.methods) - set(METHODS))
    if unknown:
        raise ValueError(f"policies: unknown method(s) {unknown}; known: {sorted(METHODS)}")
    if config.log_models not in ("proposed", "all", "none"):
        raise ValueError(f'policies: log_models must be "proposed", "all" or "none"; got {config.log_models!r}')
    methods = {m: spec for m, spec in METHODS.items() if not config.methods or m in config.methods}
    data, p, log_model = experiment_inputs(
        prepared(storage, dataset),
        methods,
        inputs.base_config(prepare, epochs=config.epochs, fine_tune_epochs=config.fine_tune_epochs),
        inputs.sampling(),
        features_path(storage, dataset),
        MEMORY_DIR,
        config.log_models,
    )
    for uid, why in sorted(data.left_out.items()):
        context.log.warning(f"policies: {uid} left out ({why})")
    cl = mlflow.client()
    tags = {"dagster.run_id": context.run.run_id, "xembody.dataset_version": data.version}
    budgets = Budgets(config.gate_label_pairs, config.rcs_windows_per_robot, config.decoded_per_robot)
    parent, runs = run_policy_experiment(
        cl,
        mlflow.experiment_id(cl),
        data,
        p,
        prepare.window_config(),
        config.seeds,
        f"policies/{dataset.get().name}",
        tags,
        methods,
        budgets,
        log=context.log.info,
        log_model=(lambda rid, model, cfg, method: log_model(cl, rid, model, cfg, method)) if log_model else None,
    )
    doc = {"parent_run": parent, "runs": [r.__dict__ for r in runs], "dataset_version": data.version}
    prepared(storage, dataset).write_json(POLICIES_FILE, doc, allow_nan=True)
    publish(storage, dataset, POLICIES_FILE)
    mean_ape = {
        m: sum(r.ape for r in runs if r.method == m) / max(1, sum(r.method == m for r in runs)) for m in methods
    }
    return MaterializeResult(
        metadata={
            "runs": len(runs),
            "parent_run": parent,
            "target_ape": MetadataValue.json(mean_ape),
            "left_out": MetadataValue.json(data.left_out),
        }
    )


def policies_doc(storage: StorageResource, dataset: DatasetResource) -> dict:
    return prepared(storage, dataset).read_json(POLICIES_FILE, "policies")


@asset_check(
    asset=policies,
    blocking=True,
    description="Every policy run has a finite target APE and CEG (RCS is n/a for methods without retrieval, and "
    "must be finite for the others).",
)
def policy_metrics_finite(storage: StorageResource, dataset: DatasetResource) -> AssetCheckResult:
    from models.experiment.policy_experiment import METHODS

    doc = policies_doc(storage, dataset)
    bad = []
    for r in doc["runs"]:
        spec = METHODS.get(r["method"])
        needs_rcs = spec is None or not spec.learned or spec.overrides.get("use_retrieval", True)
        for name in ("ape", "ceg") + (("rcs",) if needs_rcs else ()):
            if not math.isfinite(r[name]):
                bad.append(f"{r['method']} seed {r['seed']}: {name} = {r[name]}")
    return AssetCheckResult(
        passed=not bad,
        severity=AssetCheckSeverity.ERROR,
        metadata={"runs": len(doc["runs"]), "non_finite": MetadataValue.json(bad[:20])},
    )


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
    from models.experiment import tracking as T
    from models.experiment.validation_runs import validate_policy_run

    doc = policies_doc(storage, dataset)
    cl = mlflow.client()
    metrics = {r["run_id"]: validate_policy_run(cl, r["run_id"]) for r in doc["runs"]}
    # The gate judges the chunks as the policy decoded them, before the validator's repair.
    rates = {rid: m.get(RAW_RATE, math.nan) for rid, m in metrics.items()}
    # Candidate: the run with the lowest target APE among those that logged a deployable model.
    candidates = [r for r in doc["runs"] if r.get("has_model")] or doc["runs"]
    best = min(candidates, key=lambda r: r["ape"] if math.isfinite(r["ape"]) else math.inf)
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
