"""Preparation: trajectory splits, normalization statistics and the window index."""

import hashlib
import json

from dagster import (
    AssetCheckResult,
    AssetCheckSeverity,
    AssetExecutionContext,
    AutomationCondition,
    Config,
    ConfigurableResource,
    DataVersion,
    MaterializeResult,
    MetadataValue,
    asset,
    asset_check,
)
from pydantic import Field

from assets.windows.prepare import build_splits, build_stats, build_window_index, normalized_range
from assets.windows.prepared import SPLITS_FILE, STATS_FILE, WINDOWS_FILE
from assets.windows.splits import SplitConfig
from assets.windows.windowing import WindowConfig
from pipelines.defs.ingest import synced_episodes
from pipelines.defs.resources import DatasetResource, StorageResource, prepared, publish


class PrepareResource(ConfigurableResource):
    """Window shape shared by every stage that cuts or checks action chunks."""

    n_obs_steps: int = WindowConfig.n_obs_steps
    chunk_size: int = WindowConfig.chunk_size
    max_share_outside: float = 0.05  # of normalized train action values outside [-1, 1], unclipped

    def window_config(self) -> WindowConfig:
        return WindowConfig(n_obs_steps=self.n_obs_steps, chunk_size=self.chunk_size)


class SplitsConfig(Config):
    """Run config of ``dataset_splits``."""

    seed: int = Field(SplitConfig.seed, description="seed of the trajectory-level 70/15/15 assignment")
    target_robots: list[str] = Field(list(SplitConfig.target_robots), description="held-out target platforms")
    target_few_shot: float = Field(
        SplitConfig.target_few_shot,
        description="share of each target robot's episodes given to training as few-shot data; the rest is test",
    )

    def split_config(self) -> SplitConfig:
        return SplitConfig(
            seed=self.seed, target_robots=tuple(self.target_robots), target_few_shot=self.target_few_shot
        )


@asset(
    deps=[synced_episodes],
    group_name="prepare",
    automation_condition=AutomationCondition.eager(),
    description="Trajectory-level 70/15/15 splits of the source robots (seeded); held-out target robots are test "
    "data but for a 10 % few-shot share.",
)
def dataset_splits(
    context: AssetExecutionContext, config: SplitsConfig, storage: StorageResource, dataset: DatasetResource
) -> MaterializeResult:
    data = prepared(storage, dataset)
    splits = build_splits(data.episodes(), config.split_config())
    doc = {
        "version": data.report()["fingerprint"],
        "config": {"seed": config.seed, "targets": config.target_robots, "target_few_shot": config.target_few_shot},
        "episodes": splits,
    }
    h = data.write_json(SPLITS_FILE, doc)
    publish(storage, dataset, SPLITS_FILE)
    counts: dict[str, int] = {}
    for s in splits.values():
        key = f"{s['platform']}/{s['split']}"
        counts[key] = counts.get(key, 0) + 1
    return MaterializeResult(
        metadata={"episodes": len(splits), "counts": MetadataValue.json(counts), "sha": h}, data_version=DataVersion(h)
    )


@asset_check(asset=dataset_splits, blocking=True, description="No episode in two splits; every kept episode has one.")
def splits_disjoint(storage: StorageResource, dataset: DatasetResource) -> AssetCheckResult:
    data = prepared(storage, dataset)
    rep, doc = data.report(), data.splits_doc()
    kept = {f"{k['robot']}/{k['episode']}" for k in rep["kept"]}
    assigned = doc["episodes"]
    by_split: dict[str, set] = {}
    for uid, s in assigned.items():
        by_split.setdefault(s["split"], set()).add(uid)
    overlap = sum(len(a & b) for i, a in enumerate(by_split.values()) for b in list(by_split.values())[i + 1 :])
    return AssetCheckResult(
        passed=overlap == 0 and set(assigned) == kept,
        severity=AssetCheckSeverity.ERROR,
        metadata={"overlap": overlap, "unassigned": len(kept - set(assigned))},
    )


@asset(
    deps=[synced_episodes, dataset_splits, "curated_episodes"],
    group_name="prepare",
    automation_condition=AutomationCondition.eager(),
    description="Mergeable normalization statistics per (robot, action convention, feature) from the train "
    "split only: exact moments + quantile sketches kept per episode; q01/q99 map features to [-1, 1].",
)
def normalization_stats(
    context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource
) -> MaterializeResult:
    data = prepared(storage, dataset)
    stats = build_stats(data.curated_episodes(), data.splits(), data.report()["fingerprint"])
    h = data.write_json(STATS_FILE, stats)
    publish(storage, dataset, STATS_FILE)
    return MaterializeResult(
        metadata={"groups": MetadataValue.json({k: len(g["episodes"]) for k, g in stats["groups"].items()}), "sha": h},
        data_version=DataVersion(h),
    )


@asset_check(asset=normalization_stats, blocking=True, description="Statistics come from train episodes only.")
def stats_from_train_only(storage: StorageResource, dataset: DatasetResource) -> AssetCheckResult:
    data = prepared(storage, dataset)
    stats, splits = data.stats(), data.splits()
    used = [u for g in stats["groups"].values() for u in g["episodes"]]
    leaked = [u for u in used if splits[u]["split"] != "train"]
    return AssetCheckResult(
        passed=not leaked and bool(used),
        severity=AssetCheckSeverity.ERROR,
        metadata={"episodes_used": len(used), "non_train": MetadataValue.json(leaked[:20])},
    )


@asset(
    deps=[synced_episodes, dataset_splits, "curated_episodes"],
    group_name="prepare",
    automation_condition=AutomationCondition.eager(),
    description="Window index (episode, start): n_obs_steps of history + an action chunk, masked past the end.",
)
def episode_windows(
    context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource, prepare: PrepareResource
) -> MaterializeResult:
    data = prepared(storage, dataset)
    table = build_window_index(data.curated_episodes(), data.splits(), prepare.window_config())
    data.write_windows(table)
    publish(storage, dataset, WINDOWS_FILE)
    h = hashlib.sha256(json.dumps(table.to_pydict(), sort_keys=True).encode()).hexdigest()[:16]
    by_split: dict[str, int] = {}
    for s in table.column("split").to_pylist():
        by_split[s] = by_split.get(s, 0) + 1
    return MaterializeResult(
        metadata={
            "windows": table.num_rows,
            "by_split": MetadataValue.json(by_split),
            "sha": h,
            "n_obs_steps": prepare.n_obs_steps,
            "chunk_size": prepare.chunk_size,
        },
        data_version=DataVersion(h),
    )


@asset_check(
    asset=episode_windows,
    blocking=True,
    additional_deps=[normalization_stats],
    description="Normalized actions of the train windows, before any clipping: all finite, and no more than "
    "`prepare.max_share_outside` of them outside [-1, 1] (q01/q99 statistics leave about 2 % outside).",
)
def windows_normalize_finite(
    storage: StorageResource, dataset: DatasetResource, prepare: PrepareResource
) -> AssetCheckResult:
    data = prepared(storage, dataset)
    rep = normalized_range(data.episodes(), data.windows(), data.stats(), prepare.window_config())
    share = rep.share_outside("train")
    return AssetCheckResult(
        passed=rep.non_finite == 0 and rep.windows.get("train", 0) > 0 and share <= prepare.max_share_outside,
        severity=AssetCheckSeverity.ERROR,
        metadata={
            "windows_checked": MetadataValue.json(rep.windows),
            "non_finite": rep.non_finite,
            "share_outside_train": share,
            "share_outside": MetadataValue.json({s: rep.share_outside(s) for s in rep.values}),
            "threshold": prepare.max_share_outside,
            "robots_without_stats": MetadataValue.json(rep.robots_without_stats),
        },
    )
