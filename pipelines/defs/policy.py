"""The policy group: frozen-encoder features, the memory bank, and the policy runs with their Drake gate
and the `champion` alias."""

import math
from dataclasses import replace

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

from models.encoders.frozen import DEFAULT_IMAGE_PX
from models.experiment.presets import PresetName, TrainingPreset, get_preset, presets_text
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.windows import WindowSampling
from pipelines.defs.ingest import synced_episodes
from pipelines.defs.prepare import PrepareResource, dataset_splits, normalization_stats
from pipelines.defs.resources import DatasetResource, MlflowResource, StorageResource, prepared, publish

MEMORY_DIR = "memory_bank"


class TrainingResource(ConfigurableResource):
    """How the policy group trains: the named budget (``preset``: which windows each role uses, epochs,
    seeds, Drake work; ``models.experiment.presets``), the image encoder's resolution, the retrieval
    weights the stored index is built for, and the feature cache folder. ``frame_features``,
    ``memory_bank`` and ``policies`` read the same preset, so their windows always agree."""

    preset: PresetName = Field(PresetName.demo, description=f"training budget by name ({presets_text()})")
    image_px: int = Field(DEFAULT_IMAGE_PX, description="EfficientNet-Lite0 input size (benchmarks/image_encoder.py)")
    alpha: float = Field(RAVLAConfig.alpha, description="retrieval weight of the visual block")
    beta: float = Field(RAVLAConfig.beta, description="retrieval weight of the language block")
    gamma: float = Field(RAVLAConfig.gamma, description="retrieval weight of the embodiment block")
    cache: str = Field("features", description="feature cache under the storage root (content-hash keyed)")

    def training_preset(self) -> TrainingPreset:
        return get_preset(self.preset)

    def sampling(self) -> WindowSampling:
        return self.training_preset().sampling

    def base_config(self, prepare: PrepareResource, **overrides) -> RAVLAConfig:
        return RAVLAConfig(
            chunk_size=prepare.chunk_size, alpha=self.alpha, beta=self.beta, gamma=self.gamma, **overrides
        )


def features_path(storage: StorageResource, dataset: DatasetResource):
    """Where ``frame_features`` writes the features of the configured profile."""
    from models.ravla.features import FEATURES_FILE

    return prepared(storage, dataset).path(FEATURES_FILE)


@asset(
    deps=[synced_episodes, dataset_splits, "curated_episodes"],
    group_name="policy",
    automation_condition=AutomationCondition.eager(),
    description="Frozen EfficientNet-Lite0 features of the frames the windows read and MiniLM features of every "
    "instruction and embodiment prompt, cached by content hash (a re-run of unchanged data encodes nothing).",
)
def frame_features(
    context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource, training: TrainingResource
) -> MaterializeResult:
    from tqdm import tqdm

    from models.ravla.features import compute_features, save_features

    data = prepared(storage, dataset)
    episodes = data.registered_episodes()
    total = sum(len(range(0, e.n_ticks, training.sampling().feature_stride)) for e in episodes)
    with tqdm(total=total, desc="frame features", unit="frame", disable=None) as bar:
        feats, rep = compute_features(
            data,
            episodes,
            data.episode_info(),
            training.sampling(),
            storage.path(training.cache),
            training.image_px,
            progress=bar.update,
        )
    sha = save_features(features_path(storage, dataset), feats)
    publish(storage, dataset, features_path(storage, dataset).name)
    context.log.info(f"{rep.frames} frames ({rep.image_misses} newly encoded), {rep.texts} texts")
    return MaterializeResult(
        metadata={
            "preset": str(training.preset),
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
    training: TrainingResource,
) -> MaterializeResult:
    from models.experiment.policy_experiment import policy_data
    from models.ravla.features import load_features
    from models.ravla.memory_bank import MemoryBank
    from models.ravla.windows import episode_tensors, window_set
    from models.retrieval.index import RetrievalWeights

    data = prepared(storage, dataset)
    pdata = policy_data(data)
    cfg = training.base_config(prepare)
    feats = load_features(features_path(storage, dataset))
    tensors = [episode_tensors(e, pdata.info, pdata.stats, cfg) for e in pdata.memory]
    bank = MemoryBank.build(window_set(tensors, training.sampling().memory_stride, feats, cfg, kinematic_map=False))
    manifest = bank.save(
        data.path(MEMORY_DIR), pdata.splits, RetrievalWeights(training.alpha, training.beta, training.gamma)
    )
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
    from models.ravla.memory_bank import leakage

    data = prepared(storage, dataset)
    problems = leakage(data.path(MEMORY_DIR), data.splits())
    return AssetCheckResult(
        passed=not problems,
        severity=AssetCheckSeverity.ERROR,
        metadata={"problems": len(problems), "examples": MetadataValue.json(problems[:10])},
    )


POLICIES_FILE = "policies.json"
RAW_RATE = "drake/raw_executable_rate"


class ChampionGateResource(ConfigurableResource):
    """The gate a policy run must pass before it may become `champion`, and the registered model's name."""

    model_name: str = "xembody-policy"
    min_executable_rate: float = 0.8


class PoliciesConfig(Config):
    """Run config of ``policies``: the budget is the ``training`` resource's preset; these narrow or override it."""

    seeds: list[int] = Field([], description="one run per method and seed (empty: the preset's seeds)")
    methods: list[str] = Field(
        [], description="methods to run (empty: all of models.experiment.policy_experiment.METHODS)"
    )
    epochs: int = Field(-1, description="training epochs of every learned method (< 0: the preset's)")
    fine_tune_epochs: int = Field(-1, description="epochs on the target few-shot share (< 0: the preset's)")
    gate_label_pairs: int = Field(
        -1, description="(query, item) pairs labelled in Drake for the gate (< 0: the preset's)"
    )
    rcs_windows_per_robot: int = Field(-1, description="target windows per robot checked for RCS (< 0: the preset's)")
    decoded_per_robot: int = Field(
        -1, description="decoded target chunks per robot validated in Drake (< 0: the preset's)"
    )
    log_models: str = Field(
        "proposed", description='which learned runs log an MLflow model: "proposed" (the full method), "all", "none"'
    )

    def preset(self, base: TrainingPreset) -> TrainingPreset:
        """``base`` with this run's overrides."""
        over = {"seeds": tuple(self.seeds)} if self.seeds else {}
        over |= {"epochs": self.epochs} if self.epochs >= 0 else {}
        over |= {"fine_tune_epochs": self.fine_tune_epochs} if self.fine_tune_epochs >= 0 else {}
        budgets = {
            k: getattr(self, k)
            for k in ("gate_label_pairs", "rcs_windows_per_robot", "decoded_per_robot")
            if getattr(self, k) >= 0
        }
        if budgets:
            over["budgets"] = replace(base.budgets, **budgets)
        return replace(base, **over)


@asset(
    deps=[synced_episodes, dataset_splits, normalization_stats, frame_features, memory_bank],
    group_name="policy",
    automation_condition=AutomationCondition.eager(),
    description="The retrieval-augmented VLA, its baselines and ablations, trained on the source robots and scored "
    "on held-out target robots: one MLflow run per method and seed (nested under a parent run) with per-epoch "
    "losses, APE, CEG, RCS, the decoded target chunks and, for the full method, the policy as an MLflow model. "
    f"Budget: the `training` resource's preset ({presets_text()}).",
)
def policies(
    context: AssetExecutionContext,
    config: PoliciesConfig,
    storage: StorageResource,
    dataset: DatasetResource,
    prepare: PrepareResource,
    training: TrainingResource,
    mlflow: MlflowResource,
) -> MaterializeResult:
    from models.experiment.policy_experiment import METHODS, experiment_inputs, run_policy_experiment

    unknown = sorted(set(config.methods) - set(METHODS))
    if unknown:
        raise ValueError(f"policies: unknown method(s) {unknown}; known: {sorted(METHODS)}")
    if config.log_models not in ("proposed", "all", "none"):
        raise ValueError(f'policies: log_models must be "proposed", "all" or "none"; got {config.log_models!r}')
    methods = {m: spec for m, spec in METHODS.items() if not config.methods or m in config.methods}
    preset = config.preset(training.training_preset())
    context.log.info(f"policies: preset {preset.summary()}")
    data, p, log_model = experiment_inputs(
        prepared(storage, dataset),
        methods,
        training.base_config(prepare, epochs=preset.epochs, fine_tune_epochs=preset.fine_tune_epochs),
        preset.sampling,
        features_path(storage, dataset),
        MEMORY_DIR,
        config.log_models,
    )
    for uid, why in sorted(data.left_out.items()):
        context.log.warning(f"policies: {uid} left out ({why})")
    cl = mlflow.client()
    tags = {"dagster.run_id": context.run.run_id, "xembody.dataset_version": data.version}
    parent, runs = run_policy_experiment(
        cl,
        mlflow.experiment_id(cl),
        data,
        p,
        prepare.window_config(),
        list(preset.seeds),
        f"policies/{dataset.get().name}",
        tags,
        methods,
        preset.budgets,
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
            "preset": str(training.preset),
            "epochs": preset.epochs,
            "seeds": MetadataValue.json(list(preset.seeds)),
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
    storage: StorageResource, dataset: DatasetResource, mlflow: MlflowResource, champion: ChampionGateResource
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
        cl, champion.model_name, best["run_id"], rate, champion.min_executable_rate, rate_name=RAW_RATE
    )
    return AssetCheckResult(
        passed=bool(math.isfinite(rate) and rate >= champion.min_executable_rate),
        severity=AssetCheckSeverity.ERROR,
        metadata={
            "candidate_run": best["run_id"],
            "candidate_method": best["method"],
            "raw_executable_rate": float(rate),
            "repaired_executable_rate": float(metrics[best["run_id"]].get("drake/executable_rate", math.nan)),
            "mean_repair": float(metrics[best["run_id"]].get("drake/raw_mean_repair", math.nan)),
            "threshold": champion.min_executable_rate,
            "champion_moved": decision.promoted,
            "decision": decision.reason,
            "raw_executable_rate_by_run": MetadataValue.json(rates),
        },
    )
