"""Stage 3: frozen-encoder features of the frames the policy reads, and the memory bank."""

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

from pipelines.prepare import PrepareResource, dataset_splits, normalization_stats, synced_episodes
from pipelines.resources import DatasetResource, StorageResource, prepared, publish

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


__all__ = [
    "MEMORY_DIR",
    "PolicyInputsResource",
    "features_path",
    "frame_features",
    "memory_bank",
    "memory_bank_no_leakage",
]
