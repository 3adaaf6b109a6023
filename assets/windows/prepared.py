"""The prepared data of one dataset profile, as the preparation stage leaves it on disk.

Layout under ``<data>/prepared/<profile>/``::

    synced/ingest_report.json     the union of the ingested parts: what was kept and quarantined, and
                                  where every dataset is (``assets.episodes.catalog``)
    synced/parts/<robot>/         one robot's built-in recordings, ingested: its ingest_report.json and
                                  lerobot/<robot>/, a LeRobot v3.0 dataset
    synced/extra/                 the configured extra sources, ingested the same way
    inbox/<key>/                  one accepted inbox recording, ingested the same way
    splits.json                   trajectory-level splits and platforms
    normalization_stats.json      train-split statistics per (robot, action convention, feature)
    curated_episodes.json         the curation mask (kept / filtered per episode, with provenance)
    windows.parquet               the window index

``PreparedData`` is the one reader (and writer of the JSON documents) that every later stage
uses, so no stage needs to know another stage's file names.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from assets.core.files import atomic_write_bytes
from assets.episodes.ingest import REPORT_FILE
from assets.windows.prepare import EpisodeArrays, load_episode_info, load_episodes

SPLITS_FILE = "splits.json"
STATS_FILE = "normalization_stats.json"
WINDOWS_FILE = "windows.parquet"
CURATED_FILE = "curated_episodes.json"


class NotMaterializedError(FileNotFoundError):
    """A stage's output is missing: the asset that writes it has not been materialized."""


@dataclass(frozen=True)
class PreparedData:
    root: Path  # <data>/prepared/<profile>

    @property
    def synced_dir(self) -> Path:
        return self.root / "synced"

    def path(self, name: str) -> Path:
        return self.root / name

    def read_json(self, name: str, asset: str) -> dict:
        """A JSON document of this folder; a missing one names the asset that writes it."""
        p = self.root / name
        if not p.is_file():
            raise NotMaterializedError(f"{p}: missing; materialize '{asset}' first")
        return json.loads(p.read_text())

    def write_json(self, name: str, obj, allow_nan: bool = False) -> str:
        """Write ``obj`` atomically (sorted keys); returns the first 16 hex digits of its sha256."""
        data = json.dumps(obj, sort_keys=True, indent=1, allow_nan=allow_nan).encode()
        atomic_write_bytes(self.root / name, data)
        return hashlib.sha256(data).hexdigest()[:16]

    def report(self) -> dict:
        return self.read_json(f"synced/{REPORT_FILE}", "synced_episodes")

    def datasets(self) -> list[tuple[str, Path]]:
        """``(robot, folder)`` of every synced LeRobot dataset, in the report's order (a robot may have
        several: its recordings, and inbox recordings of it). The union report records each folder
        relative to this prepared folder (``rel``), so a copy of it on another machine (the cache of an
        object-store root) reads its own; a report without ``rel`` (one ingest into ``synced/``) names
        absolute paths, and a moved folder is looked up under ``synced/lerobot/<robot>``."""
        out = []
        for name, info in self.report()["datasets"].items():
            robot = info.get("robot", name)
            if "rel" in info:
                out.append((robot, self.root / info["rel"]))
                continue
            p = Path(info["path"])
            moved = self.synced_dir / "lerobot" / robot
            out.append((robot, p if p.is_dir() or not moved.is_dir() else moved))
        return out

    def dataset_dirs(self) -> list[Path]:
        """The synced LeRobot dataset folders (``datasets`` without the robots)."""
        return [d for _, d in self.datasets()]

    def locate(self, uid: str) -> tuple[Path, int] | None:
        """``(dataset folder, episode_index)`` of the kept episode ``uid`` (``<robot>/<episode_key>``); None
        when none of its robot's datasets holds it."""
        from assets.episodes.sidecars import read_episode_meta

        robot = uid.split("/", 1)[0]
        for r, d in self.datasets():
            if r != robot:
                continue
            for m in read_episode_meta(d):
                if f"{m['robot']}/{m['episode_key']}" == uid:
                    return d, int(m["episode_index"])
        return None

    def episodes(self) -> list[EpisodeArrays]:
        """Numeric columns of every kept episode, all robots."""
        out: list[EpisodeArrays] = []
        for d in self.dataset_dirs():
            out.extend(load_episodes(d))
        return out

    def curated_episodes(self) -> list[EpisodeArrays]:
        """The kept episodes that curation kept too (all of them before curation has run)."""
        keep = self.splits()
        return [e for e in self.episodes() if e.uid in keep]

    def registered_episodes(self, curated: bool = True) -> list[EpisodeArrays]:
        """``curated_episodes`` of robots in the embodiment registry: the learning stages need each
        robot's descriptor (Drake), so an ``unregistered_robot`` episode stays out of them. With
        ``curated=False``, every kept episode of those robots, whatever the curation mask says (the
        curation comparison's mixed arm, ``models.experiment.curation_payoff``)."""
        from sim_eval.robots.registry import robot_names

        known = set(robot_names())
        episodes = self.curated_episodes() if curated else self.episodes()
        return [e for e in episodes if e.robot in known]

    def episode_info(self) -> dict[str, dict]:
        info: dict[str, dict] = {}
        for d in self.dataset_dirs():
            info.update(load_episode_info(d))
        return info

    def splits_doc(self) -> dict:
        return self.read_json(SPLITS_FILE, "dataset_splits")

    def splits(self, curated: bool = True) -> dict[str, dict[str, str]]:
        """uid -> {"split": train|val|test, "platform": source|target}; with ``curated`` (the default)
        only the episodes the curation mask keeps, once ``curated_episodes`` has been materialized."""
        splits = self.splits_doc()["episodes"]
        mask = self.curated_mask() if curated else None
        if mask is None:
            return splits
        kept = {uid for uid, e in mask["episodes"].items() if e["status"] == "kept"}
        unknown = sorted(set(mask["episodes"]) ^ set(splits))
        if unknown:
            raise ValueError(
                f"{self.root / CURATED_FILE}: the mask does not cover the same episodes as {SPLITS_FILE} "
                f"(e.g. {unknown[0]}); re-materialize 'curated_episodes'"
            )
        return {uid: s for uid, s in splits.items() if uid in kept}

    def curated_mask(self) -> dict | None:
        """The curation mask, or None where curation has not run."""
        p = self.root / CURATED_FILE
        return json.loads(p.read_text()) if p.is_file() else None

    def stats(self) -> dict:
        return self.read_json(STATS_FILE, "normalization_stats")

    def write_windows(self, table: pa.Table) -> None:
        path = self.root / WINDOWS_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        pq.write_table(table, tmp)
        tmp.replace(path)

    def windows(self) -> pa.Table:
        p = self.root / WINDOWS_FILE
        if not p.is_file():
            raise NotMaterializedError(f"{p}: missing; materialize 'episode_windows' first")
        return pq.read_table(p)
