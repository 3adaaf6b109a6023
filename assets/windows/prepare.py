"""From the synced LeRobot datasets to splits, normalization statistics and the window index.

Reads LeRobot v3.0 parquet files directly with pyarrow (no torch, no video decoding): the
windowing and statistics stages need only the numeric columns.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from assets.core.feature_keys import ACTION, EE_DELTA, EE_POSE, OBS_STATE
from assets.episodes.lerobot_writer import read_episode_meta
from assets.windows.splits import SplitConfig, assign_splits
from assets.windows.stats import FeatureSketch, Normalizer, merge_all
from assets.windows.windowing import WindowConfig, window_indices, window_starts

STAT_FEATURES = (OBS_STATE, ACTION, EE_DELTA)
LOADED_FEATURES = STAT_FEATURES + (EE_POSE,)


@dataclass
class EpisodeArrays:
    uid: str  # "<robot>/<episode_key>"
    robot: str
    episode_index: int
    convention: str
    features: dict[str, np.ndarray]  # name -> (T, D)
    state_names: tuple[str, ...] = ()  # the names of the state columns where the dataset gives them
    dataset_dir: Path | None = None  # the LeRobot dataset it was read from (episode_index is its index there)

    @property
    def n_ticks(self) -> int:
        return int(next(iter(self.features.values())).shape[0])


def load_episodes(dataset_dir: Path) -> list[EpisodeArrays]:
    """Numeric columns of every episode in one robot's LeRobot dataset."""
    dataset_dir = Path(dataset_dir)
    meta = {m["episode_index"]: m for m in read_episode_meta(dataset_dir)}
    files = sorted((dataset_dir / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"{dataset_dir}: no parquet data files")
    table = pa.concat_tables([pq.read_table(f) for f in files])
    cols = [c for c in LOADED_FEATURES if c in table.column_names]
    state_names = _column_names(dataset_dir, OBS_STATE)
    out = []
    # One sort of the rows by (episode, frame) and each column converted once, then a slice per episode: linear
    # in the dataset's rows (a filter of the whole table per episode grew with episodes x rows; issue #22).
    ep = table.column("episode_index").to_numpy()
    order = np.lexsort((table.column("frame_index").to_numpy(), ep))
    ep_sorted = ep[order]
    full = {c: np.stack(table.column(c).to_numpy(zero_copy_only=False)).astype(float)[order] for c in cols}
    for idx in sorted(meta):
        lo, hi = np.searchsorted(ep_sorted, idx, "left"), np.searchsorted(ep_sorted, idx, "right")
        feats = {c: full[c][lo:hi] for c in cols}
        m = meta[idx]
        out.append(
            EpisodeArrays(
                uid=f"{m['robot']}/{m['episode_key']}",
                robot=m["robot"],
                episode_index=idx,
                convention=m.get("action_convention") or "unknown",
                features=feats,
                state_names=state_names,
                dataset_dir=dataset_dir,
            )
        )
    return out


def _column_names(dataset_dir: Path, key: str) -> tuple[str, ...]:
    """A feature's column names from meta/info.json (a list, or LeRobot's ``{"motors": [...]}``)."""
    info = dataset_dir / "meta" / "info.json"
    names = json.loads(info.read_text()).get("features", {}).get(key, {}).get("names") if info.is_file() else None
    if isinstance(names, dict):
        names = next(iter(names.values()), None)
    return tuple(str(n) for n in names) if isinstance(names, list) else ()


def load_episode_info(dataset_dir: Path) -> dict[str, dict]:
    """uid -> instruction, (ground-truth, evaluation-only) task family and the first camera's recorded
    calibration (None without a camera) of each episode."""
    from assets.episodes.lerobot_writer import LABELS_FILE

    dataset_dir = Path(dataset_dir)
    labels = {}
    lp = dataset_dir / LABELS_FILE
    if lp.is_file():
        for line in lp.read_text().splitlines():
            d = json.loads(line)
            labels[d["episode_index"]] = d.get("labels") or {}
    out = {}
    for m in read_episode_meta(dataset_dir):
        lab = labels.get(m["episode_index"], {})
        out[f"{m['robot']}/{m['episode_key']}"] = {
            "instruction": m["instruction"],
            "task": lab.get("task_family"),
            "robot": m["robot"],
            "calibration": next(iter(sorted((m.get("calibration") or {}).items())), (None, None))[1],
        }
    return out


def build_splits(episodes: list[EpisodeArrays], cfg: SplitConfig) -> dict[str, dict[str, str]]:
    return assign_splits([(e.robot, e.uid) for e in episodes], cfg)


def episode_sketches(episodes: list[EpisodeArrays]) -> dict[str, dict[str, list]]:
    """Per-episode sketches (the mergeable unit), keyed by episode uid then feature."""
    return {e.uid: {f: FeatureSketch.of(v).to_dict() for f, v in e.features.items()} for e in episodes}


def build_stats(episodes: list[EpisodeArrays], splits: dict[str, dict[str, str]], version: str) -> dict:
    """Statistics per (robot, action convention, feature) from the train split only."""
    per_ep = episode_sketches(episodes)  # includes observation.ee_pose: cheap, and useful for retrieval
    groups: dict[str, dict] = {}
    for e in episodes:
        if splits[e.uid]["split"] != "train":
            continue
        key = f"{e.robot}|{e.convention}"
        g = groups.setdefault(
            key, {"robot": e.robot, "action_convention": e.convention, "episodes": [], "features": {}}
        )
        g["episodes"].append(e.uid)
    for g in groups.values():
        for feat in STAT_FEATURES:
            sks = [FeatureSketch.from_dict(per_ep[u][feat]) for u in g["episodes"] if feat in per_ep[u]]
            if sks:
                merged = merge_all(sks)
                g["features"][feat] = {"summary": merged.summary(), "sketch": merged.to_dict()}
    return {"version": version, "source_split": "train", "groups": groups, "episode_sketches": per_ep}


_NORMALIZERS: OrderedDict[tuple, tuple[dict, Normalizer]] = OrderedDict()
NORMALIZER_CACHE = 256  # (stats, robot, convention, feature) normalizers kept; a stats dict is not changed once built


def normalizer(stats: dict, robot: str, convention: str, feature: str) -> Normalizer:
    """The normalizer of one robot's feature. Building it reads the quantiles off the feature's sketch, which
    costs more the more episodes the statistics merged; it is built once per statistics object and kept
    (the entry holds the statistics themselves, so a new object at a recycled address is never mistaken
    for it)."""
    key = (id(stats), robot, convention, feature)
    hit = _NORMALIZERS.get(key)
    if hit is not None and hit[0] is stats:
        _NORMALIZERS.move_to_end(key)
        return hit[1]
    try:
        g = stats["groups"][f"{robot}|{convention}"]
        norm = Normalizer.from_sketch(FeatureSketch.from_dict(g["features"][feature]["sketch"]))
    except KeyError:
        raise KeyError(
            f"no normalization stats for robot '{robot}', convention '{convention}', feature '{feature}'"
        ) from None
    _NORMALIZERS[key] = (stats, norm)
    while len(_NORMALIZERS) > NORMALIZER_CACHE:
        _NORMALIZERS.popitem(last=False)
    return norm


def build_window_index(episodes: list[EpisodeArrays], splits: dict[str, dict[str, str]], cfg: WindowConfig) -> pa.Table:
    rows: dict[str, list] = {
        k: [] for k in ("robot", "uid", "episode_index", "start", "n_ticks", "valid_actions", "split", "platform")
    }
    for e in episodes:
        T = e.n_ticks
        s = splits[e.uid]
        for start in window_starts(T, cfg):
            rows["robot"].append(e.robot)
            rows["uid"].append(e.uid)
            rows["episode_index"].append(e.episode_index)
            rows["start"].append(int(start))
            rows["n_ticks"].append(T)
            rows["valid_actions"].append(int(min(cfg.chunk_size, T - start)))
            rows["split"].append(s["split"])
            rows["platform"].append(s["platform"])
    table = pa.table(rows)
    return table.replace_schema_metadata({"window_config": json.dumps(asdict(cfg))})


@dataclass
class RangeReport:
    """How normalized actions of the windows sit against [-1, 1], before any clipping."""

    windows: dict[str, int]  # split -> windows measured
    values: dict[str, int]  # split -> valid (unmasked) action entries
    outside: dict[str, int]  # split -> entries with |y| > 1
    non_finite: int
    robots_without_stats: list[str]

    def share_outside(self, split: str) -> float:
        n = self.values.get(split, 0)
        return self.outside.get(split, 0) / n if n else float("nan")


def normalized_range(episodes: list[EpisodeArrays], table: pa.Table, stats: dict, cfg: WindowConfig) -> RangeReport:
    """Normalize every window's valid action rows with its robot's statistics, unclipped, and count
    what falls outside [-1, 1] per split. With q01/q99 statistics about 2 % of train values fall
    outside by construction (on `small`: 1.6 %); far more means statistics that do not fit the data."""
    by_uid = {e.uid: e for e in episodes}
    rep = RangeReport({}, {}, {}, 0, [])
    missing: set[str] = set()
    cols = (table.column(c).to_pylist() for c in ("uid", "start", "split"))
    for uid, start, split in zip(*cols):
        e = by_uid[uid]
        try:
            norm = normalizer(stats, e.robot, e.convention, ACTION)
        except KeyError:
            missing.add(e.robot)  # a robot with no train episode has no statistics
            continue
        _, _, ai, am = window_indices(start, e.n_ticks, cfg)
        y = norm.normalize(e.features[ACTION][ai[am]], clip=False)
        finite = np.isfinite(y)
        rep.non_finite += int((~finite).sum())
        rep.windows[split] = rep.windows.get(split, 0) + 1
        rep.values[split] = rep.values.get(split, 0) + int(y.size)
        rep.outside[split] = rep.outside.get(split, 0) + int((np.abs(y[finite]) > 1.0).sum())
    rep.robots_without_stats = sorted(missing)
    return rep
