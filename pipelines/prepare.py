"""Stage 1: raw recordings -> synced LeRobot episodes -> splits -> normalization stats -> windows."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from dagster import (
    AllPartitionMapping,
    AssetCheckResult,
    AssetCheckSeverity,
    AssetDep,
    AssetExecutionContext,
    AutomationCondition,
    ConfigurableResource,
    DataVersion,
    MaterializeResult,
    MetadataValue,
    asset,
    asset_check,
)

from assets.episodes.ingest import REPORT_FILE, IngestConfig, ingest
from assets.core.files import atomic_write_bytes
from assets.windows.prepare import build_splits, build_stats, build_window_index, load_episodes, normalizer
from assets.windows.splits import SplitConfig
from assets.windows.windowing import WindowConfig, gather, window_indices
from pipelines.recordings import raw_recordings
from pipelines.resources import DatasetResource, StorageResource


class PrepareResource(ConfigurableResource):
    """Settings of the preparation stage (sync tolerance, splits, windows)."""

    tolerance_s: float = -1.0  # < 0: half a period of each stream
    split_seed: int = 0
    target_robots: list[str] = ["pepper_arm", "so101"]
    n_obs_steps: int = 2
    chunk_size: int = 16
    use_videos: bool = True
    writer: str = "stream"  # "stream" (fast) or "lerobot" (LeRobotDataset.save_episode)

    def ingest_config(self) -> IngestConfig:
        return IngestConfig(tolerance_s=None if self.tolerance_s < 0 else self.tolerance_s, use_videos=self.use_videos,
                            writer=self.writer)

    def split_config(self) -> SplitConfig:
        return SplitConfig(seed=self.split_seed, target_robots=tuple(self.target_robots))

    def window_config(self) -> WindowConfig:
        return WindowConfig(n_obs_steps=self.n_obs_steps, chunk_size=self.chunk_size)


def _prepared(storage: StorageResource, dataset: DatasetResource) -> Path:
    return storage.path("prepared", dataset.get().name)


def _report(storage: StorageResource, dataset: DatasetResource) -> dict:
    p = _prepared(storage, dataset) / "synced" / REPORT_FILE
    if not p.is_file():
        raise FileNotFoundError(f"{p}: synced_episodes has not been materialized")
    return json.loads(p.read_text())


def _all_episodes(storage: StorageResource, dataset: DatasetResource):
    rep = _report(storage, dataset)
    eps = []
    for info in rep["datasets"].values():
        eps.extend(load_episodes(Path(info["path"])))
    return rep, eps


def _write_json(path: Path, obj) -> str:
    data = json.dumps(obj, sort_keys=True, indent=1, allow_nan=False).encode()
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()[:16]


@asset(
    deps=[AssetDep(raw_recordings, partition_mapping=AllPartitionMapping())],
    group_name="ingest",
    kinds={"lerobot"},
    automation_condition=AutomationCondition.eager(),
    description="Every recording time-synced to its control ticks and quality-gated; kept episodes written as "
    "LeRobot v3.0 datasets (one per robot), quarantined ones listed with the reason.",
)
def synced_episodes(context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource,
                    prepare: PrepareResource) -> MaterializeResult:
    profile = dataset.get()
    src = storage.path("recordings", profile.name)
    out = _prepared(storage, dataset) / "synced"
    rep = ingest([src], out, prepare.ingest_config(), progress=context.log.info)
    d = rep.to_dict()
    return MaterializeResult(
        metadata={
            "inputs": rep.episodes_in, "kept": len(rep.kept), "quarantined": len(rep.quarantined),
            "frames": rep.frames, "quarantine_reasons": MetadataValue.json(d["quarantine_reasons"]),
            "kept_by_robot": MetadataValue.json({r: i["episodes"] for r, i in rep.datasets.items()}),
            "fingerprint": rep.fingerprint, "up_to_date": rep.skipped, "seconds": round(rep.seconds, 2),
            "report": MetadataValue.path(str(out / REPORT_FILE)),
        },
        data_version=DataVersion(rep.fingerprint),
    )


@asset_check(asset=synced_episodes, blocking=True,
             description="Conservation: kept + quarantined = input episodes, and every input file is accounted for.")
def synced_conservation(storage: StorageResource, dataset: DatasetResource) -> AssetCheckResult:
    rep = _report(storage, dataset)
    kept, quar, n_in = len(rep["kept"]), len(rep["quarantined"]), rep["episodes_in"]
    sources = {k["source"] for k in rep["kept"]} | {q["source"] for q in rep["quarantined"]}
    missing = sorted(set(rep["inputs"]) - sources)
    return AssetCheckResult(passed=(kept + quar == n_in) and not missing, severity=AssetCheckSeverity.ERROR,
                            metadata={"inputs": n_in, "kept": kept, "quarantined": quar,
                                      "unaccounted_files": MetadataValue.json(missing[:20])})


@asset(deps=[synced_episodes], group_name="prepare", automation_condition=AutomationCondition.eager(),
       description="Trajectory-level 70/15/15 splits per robot (seeded) and the source vs held-out target platforms.")
def dataset_splits(context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource,
                   prepare: PrepareResource) -> MaterializeResult:
    rep, eps = _all_episodes(storage, dataset)
    splits = build_splits(eps, prepare.split_config())
    doc = {"version": rep["fingerprint"], "config": {"seed": prepare.split_seed, "targets": prepare.target_robots},
           "episodes": splits}
    h = _write_json(_prepared(storage, dataset) / "splits.json", doc)
    counts: dict[str, int] = {}
    for s in splits.values():
        key = f"{s['platform']}/{s['split']}"
        counts[key] = counts.get(key, 0) + 1
    return MaterializeResult(metadata={"episodes": len(splits), "counts": MetadataValue.json(counts), "sha": h},
                             data_version=DataVersion(h))


def _splits(storage: StorageResource, dataset: DatasetResource) -> dict:
    return json.loads((_prepared(storage, dataset) / "splits.json").read_text())


@asset_check(asset=dataset_splits, blocking=True, description="No episode in two splits; every kept episode has one.")
def splits_disjoint(storage: StorageResource, dataset: DatasetResource) -> AssetCheckResult:
    rep = _report(storage, dataset)
    doc = _splits(storage, dataset)
    kept = {f"{k['robot']}/{k['episode']}" for k in rep["kept"]}
    assigned = doc["episodes"]
    by_split: dict[str, set] = {}
    for uid, s in assigned.items():
        by_split.setdefault(s["split"], set()).add(uid)
    overlap = sum(len(a & b) for i, a in enumerate(by_split.values()) for b in list(by_split.values())[i + 1:])
    return AssetCheckResult(passed=overlap == 0 and set(assigned) == kept, severity=AssetCheckSeverity.ERROR,
                            metadata={"overlap": overlap, "unassigned": len(kept - set(assigned))})


@asset(deps=[synced_episodes, dataset_splits], group_name="prepare", automation_condition=AutomationCondition.eager(),
       description="Mergeable normalization statistics per (robot, action convention, feature) from the train "
       "split only: exact moments + quantile sketches kept per episode; q01/q99 map features to [-1, 1].")
def normalization_stats(context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource) -> MaterializeResult:
    rep, eps = _all_episodes(storage, dataset)
    splits = _splits(storage, dataset)["episodes"]
    stats = build_stats(eps, splits, rep["fingerprint"])
    h = _write_json(_prepared(storage, dataset) / "normalization_stats.json", stats)
    return MaterializeResult(
        metadata={"groups": MetadataValue.json({k: len(g["episodes"]) for k, g in stats["groups"].items()}), "sha": h},
        data_version=DataVersion(h),
    )


@asset_check(asset=normalization_stats, blocking=True, description="Statistics come from train episodes only.")
def stats_from_train_only(storage: StorageResource, dataset: DatasetResource) -> AssetCheckResult:
    stats = json.loads((_prepared(storage, dataset) / "normalization_stats.json").read_text())
    splits = _splits(storage, dataset)["episodes"]
    used = [u for g in stats["groups"].values() for u in g["episodes"]]
    leaked = [u for u in used if splits[u]["split"] != "train"]
    return AssetCheckResult(passed=not leaked and bool(used), severity=AssetCheckSeverity.ERROR,
                            metadata={"episodes_used": len(used), "non_train": MetadataValue.json(leaked[:20])})


@asset(deps=[synced_episodes, dataset_splits], group_name="prepare", automation_condition=AutomationCondition.eager(),
       description="Window index (episode, start): n_obs_steps of history + an action chunk, masked past the end.")
def episode_windows(context: AssetExecutionContext, storage: StorageResource, dataset: DatasetResource,
                    prepare: PrepareResource) -> MaterializeResult:
    _, eps = _all_episodes(storage, dataset)
    splits = _splits(storage, dataset)["episodes"]
    table = build_window_index(eps, splits, prepare.window_config())
    path = _prepared(storage, dataset) / "windows.parquet"
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp)
    tmp.replace(path)
    h = hashlib.sha256(json.dumps(table.to_pydict(), sort_keys=True).encode()).hexdigest()[:16]
    by_split: dict[str, int] = {}
    for s in table.column("split").to_pylist():
        by_split[s] = by_split.get(s, 0) + 1
    return MaterializeResult(metadata={"windows": table.num_rows, "by_split": MetadataValue.json(by_split), "sha": h,
                                       "n_obs_steps": prepare.n_obs_steps, "chunk_size": prepare.chunk_size},
                             data_version=DataVersion(h))


@asset_check(asset=episode_windows, blocking=True, additional_deps=[normalization_stats],
             description="Every train window's normalized actions are finite and inside [-1, 1].")
def windows_normalize_finite(storage: StorageResource, dataset: DatasetResource, prepare: PrepareResource) -> AssetCheckResult:
    _, eps = _all_episodes(storage, dataset)
    stats = json.loads((_prepared(storage, dataset) / "normalization_stats.json").read_text())
    table = pq.read_table(_prepared(storage, dataset) / "windows.parquet")
    by_uid = {e.uid: e for e in eps}
    cfg = prepare.window_config()
    bad = checked = 0
    for uid, start, split in zip(*(table.column(c).to_pylist() for c in ("uid", "start", "split"))):
        e = by_uid[uid]
        try:
            norm = normalizer(stats, e.robot, e.convention, "action")
        except KeyError:
            continue  # a robot with no train episode has no statistics
        _, _, ai, am = window_indices(start, e.n_ticks, cfg)
        y = norm.normalize(gather(e.features["action"], ai, am))
        checked += 1
        bad += int(not (np.all(np.isfinite(y)) and np.all(np.abs(y) <= 1.0)))
    return AssetCheckResult(passed=bad == 0 and checked > 0, severity=AssetCheckSeverity.ERROR,
                            metadata={"windows_checked": checked, "non_finite": bad})
