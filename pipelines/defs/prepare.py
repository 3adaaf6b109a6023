"""Preparation: trajectory splits, normalization statistics and the window index."""

import hashlib
import json
from dataclasses import asdict

from dagster import (
    AssetCheckResult,
    AssetExecutionContext,
    Config,
    ConfigurableResource,
    DataVersion,
    MaterializeResult,
    MetadataValue,
)
from pydantic import Field

from assets.windows.prepare import build_splits, build_stats, build_window_index, normalized_range
from assets.windows.prepared import SPLITS_FILE, STATS_FILE, WINDOWS_FILE
from assets.windows.splits import SplitConfig, audit_splits
from assets.windows.windowing import WindowConfig
from pipelines.defs.common import blocking_check, check_result, stage_asset
from pipelines.defs.ingest import synced_episodes
from pipelines.defs.resources import ProjectResource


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


@stage_asset(
    "prepare",
    [synced_episodes],
    "Trajectory-level 70/15/15 splits of the source robots (seeded); held-out target robots are test "
    "data but for a 10 % few-shot share.",
)
def dataset_splits(context: AssetExecutionContext, config: SplitsConfig, project: ProjectResource) -> MaterializeResult:
    data = project.prepared()
    splits = build_splits(data.episodes(), config.split_config())
    doc = {
        "version": data.report()["fingerprint"],
        "config": {"seed": config.seed, "targets": config.target_robots, "target_few_shot": config.target_few_shot},
        "episodes": splits,
    }
    h = data.write_json(SPLITS_FILE, doc)
    project.publish(SPLITS_FILE)
    counts: dict[str, int] = {}
    for s in splits.values():
        key = f"{s['platform']}/{s['split']}"
        counts[key] = counts.get(key, 0) + 1
    return MaterializeResult(
        metadata={"episodes": len(splits), "counts": MetadataValue.json(counts), "sha": h}, data_version=DataVersion(h)
    )


# What every stage after the curation reads: the synced episodes, their splits and the curated mask.
READS_CURATED = [synced_episodes, dataset_splits, "curated_episodes"]


@blocking_check(dataset_splits, "No episode in two splits; every kept episode has one, no other episode any.")
def splits_disjoint(project: ProjectResource) -> AssetCheckResult:
    data = project.prepared()
    kept = (f"{k['robot']}/{k['episode']}" for k in data.report()["kept"])
    pairs = ((uid, s["split"]) for uid, s in data.splits_doc()["episodes"].items())
    audit = audit_splits(pairs, kept)
    return check_result(audit.ok, **asdict(audit))


@stage_asset(
    "prepare",
    READS_CURATED,
    "Mergeable normalization statistics per (robot, action convention, feature) from the train "
    "split only: exact moments + quantile sketches kept per episode; q01/q99 map features to [-1, 1].",
)
def normalization_stats(context: AssetExecutionContext, project: ProjectResource) -> MaterializeResult:
    data = project.prepared()
    stats = build_stats(data.curated_episodes(), data.splits(), data.report()["fingerprint"])
    h = data.write_json(STATS_FILE, stats)
    project.publish(STATS_FILE)
    return MaterializeResult(
        metadata={"groups": MetadataValue.json({k: len(g["episodes"]) for k, g in stats["groups"].items()}), "sha": h},
        data_version=DataVersion(h),
    )


@blocking_check(normalization_stats, "Statistics come from train episodes only.")
def stats_from_train_only(project: ProjectResource) -> AssetCheckResult:
    data = project.prepared()
    stats, splits = data.stats(), data.splits()
    used = [u for g in stats["groups"].values() for u in g["episodes"]]
    leaked = [u for u in used if splits[u]["split"] != "train"]
    return check_result(not leaked and bool(used), episodes_used=len(used), non_train=leaked[:20])


@stage_asset(
    "prepare",
    READS_CURATED,
    "Window index (episode, start): n_obs_steps of history + an action chunk, masked past the end.",
)
def episode_windows(
    context: AssetExecutionContext, project: ProjectResource, prepare: PrepareResource
) -> MaterializeResult:
    data = project.prepared()
    table = build_window_index(data.curated_episodes(), data.splits(), prepare.window_config())
    data.write_windows(table)
    project.publish(WINDOWS_FILE)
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


@blocking_check(
    episode_windows,
    additional_deps=[normalization_stats],
    description="Normalized actions of the train windows, before any clipping: all finite, and no more than "
    "`prepare.max_share_outside` of them outside [-1, 1] (q01/q99 statistics leave about 2 % outside).",
)
def windows_normalize_finite(project: ProjectResource, prepare: PrepareResource) -> AssetCheckResult:
    data = project.prepared()
    rep = normalized_range(data.episodes(), data.windows(), data.stats(), prepare.window_config())
    share = rep.share_outside("train")
    return check_result(
        rep.non_finite == 0 and rep.windows.get("train", 0) > 0 and share <= prepare.max_share_outside,
        windows_checked=rep.windows,
        non_finite=rep.non_finite,
        share_outside_train=share,
        share_outside={s: rep.share_outside(s) for s in rep.values},
        threshold=prepare.max_share_outside,
        robots_without_stats=rep.robots_without_stats,
    )
