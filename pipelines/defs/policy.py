"""The policy group: frozen-encoder features, the memory bank, and the policy runs with their Drake gate
and the `champion` alias."""

import math
from dataclasses import replace

from dagster import (
    AssetCheckResult,
    AssetExecutionContext,
    Config,
    ConfigurableResource,
    MaterializeResult,
    MetadataValue,
)
from pydantic import Field

from models.encoders.frozen import DEFAULT_IMAGE_PX
from models.experiment.curation_payoff import DEFAULT_METHOD as DEFAULT_PAYOFF_METHOD
from models.experiment.presets import PresetName, TrainingPreset, get_preset, presets_text
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.windows import WindowSampling
from pipelines.defs.common import blocking_check, check_result, stage_asset
from pipelines.defs.ingest import synced_episodes
from pipelines.defs.prepare import READS_CURATED, PrepareResource, dataset_splits, normalization_stats
from pipelines.defs.resources import MlflowResource, ProjectResource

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
    action_space: str = Field(
        RAVLAConfig.action_space,
        description='what the policy predicts: "keypose" (where the tool rests next, through the body\'s IK and '
        'timing law), "tool" (tool motion on a time grid) or "joint" (normalized joint actions); docs/policy.md',
    )
    keypose_head: str = Field(
        RAVLAConfig.keypose_head,
        description='how a keypose policy places a rest: "direct" (a regressed displacement) or "anchored" (a '
        "choice among the tool, the object, the plate and the last rest, plus a residual); docs/policy.md",
    )
    cache: str = Field("features", description="feature cache under the storage root (content-hash keyed)")
    curation_payoff: bool | None = Field(
        None,
        description="after the experiment, train one method on the curated vs every kept source-train episode "
        "(seed 002 Table IV); frame_features then encodes the filtered episodes too. Unset: the preset's "
        "(on in full, off in demo)",
    )

    def training_preset(self) -> TrainingPreset:
        preset = get_preset(self.preset)
        return preset if self.curation_payoff is None else replace(preset, curation_payoff=self.curation_payoff)

    def sampling(self) -> WindowSampling:
        return self.training_preset().sampling

    def base_config(self, prepare: PrepareResource, **overrides) -> RAVLAConfig:
        return RAVLAConfig(
            chunk_size=prepare.chunk_size,
            alpha=self.alpha,
            beta=self.beta,
            gamma=self.gamma,
            **{"action_space": self.action_space, "keypose_head": self.keypose_head, **overrides},
        )


def features_path(project: ProjectResource):
    """Where ``frame_features`` writes the features of the configured profile."""
    from models.ravla.features import FEATURES_FILE

    return project.prepared().path(FEATURES_FILE)


@stage_asset(
    "policy",
    READS_CURATED,
    "Frozen EfficientNet-Lite0 features of the frames the windows read and MiniLM features of every "
    "instruction and embodiment prompt, cached by content hash (a re-run of unchanged data encodes nothing).",
)
def frame_features(
    context: AssetExecutionContext, project: ProjectResource, training: TrainingResource
) -> MaterializeResult:
    from tqdm import tqdm

    from models.experiment.curation_payoff import filtered_source_train
    from models.ravla.features import compute_features, save_features

    data = project.prepared()
    episodes = data.registered_episodes()
    if training.training_preset().curation_payoff:  # the comparison's mixed arm trains on them too
        episodes += filtered_source_train(data)
    total = sum(len(range(0, e.n_ticks, training.sampling().feature_stride)) for e in episodes)
    with tqdm(total=total, desc="frame features", unit="frame", disable=None) as bar:
        feats, rep = compute_features(
            data,
            episodes,
            data.episode_info(),
            training.sampling(),
            project.storage.path(training.cache),
            training.image_px,
            progress=bar.update,
        )
    path = features_path(project)
    sha = save_features(path, feats)
    project.publish(path.name)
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


@stage_asset(
    "policy",
    [frame_features, normalization_stats, dataset_splits],
    "Experience of the source robots' training split only: one item per window (features, embodiment, "
    "normalized action chunk, episode) as Parquet, with a faiss index for the retrieval score.",
)
def memory_bank(
    context: AssetExecutionContext, project: ProjectResource, prepare: PrepareResource, training: TrainingResource
) -> MaterializeResult:
    from models.experiment.policy_experiment import build_memory_bank, policy_data
    from models.ravla.features import load_features
    from models.ravla.windows import episode_tensors
    from models.retrieval.index import RetrievalWeights

    data = project.prepared()
    pdata = policy_data(data)
    cfg = training.base_config(prepare)
    feats = load_features(features_path(project))
    tensors = [episode_tensors(e, pdata.info, pdata.stats, cfg) for e in pdata.memory]
    bank = build_memory_bank(tensors, training.sampling().memory_stride, feats, cfg)
    manifest = bank.save(
        data.path(MEMORY_DIR), pdata.splits, RetrievalWeights(training.alpha, training.beta, training.gamma)
    )
    project.publish(MEMORY_DIR)
    context.log.info(f"memory bank: {manifest['items']} items from {manifest['episodes']} episodes")
    return MaterializeResult(
        metadata={
            "items": manifest["items"],
            "episodes": manifest["episodes"],
            "robots": MetadataValue.json(manifest["robots"]),
            "path": str(data.path(MEMORY_DIR)),
        }
    )


@blocking_check(memory_bank, "No item of a target robot, or of a val/test episode, is in the memory bank.")
def memory_bank_no_leakage(project: ProjectResource) -> AssetCheckResult:
    from models.ravla.memory_bank import leakage

    data = project.prepared()
    problems = leakage(data.path(MEMORY_DIR), data.splits())
    return check_result(not problems, problems=len(problems), examples=problems[:10])


POLICIES_FILE = "policies.json"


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
    curation_method: str = Field(
        DEFAULT_PAYOFF_METHOD,
        description="the method of the curation comparison (when the preset runs it): any learned method "
        "without target fine-tuning",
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


@stage_asset(
    "policy",
    [synced_episodes, dataset_splits, normalization_stats, frame_features, memory_bank],
    "The retrieval-augmented VLA, its baselines and ablations, trained on the source robots and scored "
    "on held-out target robots: one MLflow run per method and seed (nested under a parent run) with per-epoch "
    "losses, APE, CEG, RCS, the decoded target chunks and, for the full method, the policy as an MLflow model. "
    "Where the preset says so (`curation_payoff`), then the curation comparison: one method on the curated vs "
    "every kept source-train episode, per seed, with paired p-values (models/experiment/curation_payoff.py). "
    f"Budget: the `training` resource's preset ({presets_text()}).",
)
def policies(
    context: AssetExecutionContext,
    config: PoliciesConfig,
    project: ProjectResource,
    prepare: PrepareResource,
    training: TrainingResource,
    mlflow: MlflowResource,
) -> MaterializeResult:
    from models.experiment.curation_payoff import payoff_experiment, payoff_method
    from models.experiment.policy_experiment import METHODS, experiment_inputs, run_policy_experiment

    unknown = sorted(set(config.methods) - set(METHODS))
    if unknown:
        raise ValueError(f"policies: unknown method(s) {unknown}; known: {sorted(METHODS)}")
    if config.log_models not in ("proposed", "all", "none"):
        raise ValueError(f'policies: log_models must be "proposed", "all" or "none"; got {config.log_models!r}')
    methods = {m: spec for m, spec in METHODS.items() if not config.methods or m in config.methods}
    preset = config.preset(training.training_preset())
    if preset.curation_payoff:
        payoff_method(config.curation_method)  # a bad name fails before anything trains
    context.log.info(f"policies: preset {preset.summary()}")
    if len(methods) < len(METHODS):  # the run config names a subset: the preset's cost line overstates it
        context.log.info(
            f"policies: this run trains {len(methods)} of the {len(METHODS)} methods: {', '.join(methods)}"
        )
    data, p, log_model = experiment_inputs(
        project.prepared(),
        methods,
        training.base_config(prepare, epochs=preset.epochs, fine_tune_epochs=preset.fine_tune_epochs),
        preset.sampling,
        features_path(project),
        MEMORY_DIR,
        config.log_models,
        windows=preset.curation_payoff,
        image_px=training.image_px,
    )
    for uid, why in sorted(data.left_out.items()):
        context.log.warning(f"policies: {uid} left out ({why})")
    cl = mlflow.client()
    experiment_id = mlflow.experiment_id(cl)
    tags = {"dagster.run_id": context.run.run_id, "xembody.dataset_version": data.version}
    parent, runs = run_policy_experiment(
        cl,
        experiment_id,
        data,
        p,
        prepare.window_config(),
        list(preset.seeds),
        f"policies/{project.profile().name}",
        tags,
        methods,
        preset.budgets,
        log=context.log.info,
        log_model=(lambda rid, model, cfg, method: log_model(cl, rid, model, cfg, method)) if log_model else None,
    )
    doc = {"parent_run": parent, "runs": [r.__dict__ for r in runs], "dataset_version": data.version}
    if preset.curation_payoff:
        from models.ravla.features import load_features

        doc["curation_payoff"] = payoff_experiment(
            cl,
            experiment_id,
            project.prepared(),
            data,
            p,
            load_features(features_path(project)),
            preset.sampling,
            list(preset.seeds),
            tags,
            config.curation_method,
            preset.budgets,
            parent_run_id=parent,
            run_name=f"curation payoff/{project.profile().name}",
            log=context.log.info,
        )
    project.prepared().write_json(POLICIES_FILE, doc, allow_nan=True)
    project.publish(POLICIES_FILE)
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
            "curation_payoff": MetadataValue.md(payoff_markdown(doc.get("curation_payoff"))),
        }
    )


def payoff_markdown(record: dict | None) -> str:
    """The curation comparison's table (or why it did not run) for the asset's metadata."""
    if record is None:
        return "not run: the preset's `curation_payoff` is off (on in `full`; benchmarks/curation_payoff.py)"
    if "skipped" in record:
        return f"not run: {record['skipped']}"
    return f"```\n{record['table']}\n```"


def policies_doc(project: ProjectResource) -> dict:
    return project.prepared().read_json(POLICIES_FILE, "policies")


@blocking_check(
    policies,
    "Every policy run has a finite target APE and CEG (RCS is n/a for methods without retrieval, and "
    "must be finite for the others).",
)
def policy_metrics_finite(project: ProjectResource) -> AssetCheckResult:
    from models.experiment.policy_experiment import METHODS

    doc = policies_doc(project)
    bad = []
    for r in doc["runs"]:
        spec = METHODS.get(r["method"])
        needs_rcs = spec is None or (
            spec.reference is None and (not spec.learned or spec.overrides.get("use_retrieval", True))
        )
        for name in ("ape", "ceg") + (("rcs",) if needs_rcs else ()):
            if not math.isfinite(r[name]):
                bad.append(f"{r['method']} seed {r['seed']}: {name} = {r[name]}")
    return check_result(not bad, runs=len(doc["runs"]), non_finite=bad[:20])


@blocking_check(
    policies,
    "Decoded target actions validated in Drake as decoded (before repair); the best run gets the "
    "MLflow alias `champion` only if that raw executable rate passes the threshold and its target APE beats "
    "the current champion.",
)
def kinematic_validation(
    project: ProjectResource, mlflow: MlflowResource, champion: ChampionGateResource
) -> AssetCheckResult:
    from models.experiment import tracking as T
    from models.experiment.champion import RAW_RATE, gate_passes, pick_candidate
    from models.experiment.validation_runs import validate_policy_run

    doc = policies_doc(project)
    cl = mlflow.client()
    metrics = {r["run_id"]: validate_policy_run(cl, r["run_id"]) for r in doc["runs"]}
    rates = {rid: m.get(RAW_RATE, math.nan) for rid, m in metrics.items()}
    best = pick_candidate(doc["runs"])
    rate = rates[best["run_id"]]
    decision = T.promote_if_better(
        cl, champion.model_name, best["run_id"], rate, champion.min_executable_rate, rate_name=RAW_RATE
    )
    return check_result(
        gate_passes(rate, champion.min_executable_rate),
        candidate_run=best["run_id"],
        candidate_method=best["method"],
        raw_executable_rate=float(rate),
        repaired_executable_rate=float(metrics[best["run_id"]].get("drake/executable_rate", math.nan)),
        mean_repair=float(metrics[best["run_id"]].get("drake/raw_mean_repair", math.nan)),
        threshold=champion.min_executable_rate,
        champion_moved=decision.promoted,
        decision=decision.reason,
        raw_executable_rate_by_run=rates,
    )
