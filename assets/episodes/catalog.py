"""The union of separately ingested parts: one report over every part's kept and quarantined episodes.

Ingestion runs by part (issue #22): each built-in robot's recordings (``synced/parts/<robot>``), each
accepted inbox recording (``inbox/<key>``) and the configured extra sources (``synced/extra``) are
ingested on their own, by ``assets.episodes.ingest.ingest``, into a folder that holds its
``ingest_report.json`` and its LeRobot datasets (``lerobot/<robot>``). New data is therefore ingested
once, alone, and parts can be ingested in parallel. ``union_report`` reads the parts' reports and
writes nothing: the learning stages read the union, which lists every dataset (a robot may have several:
its recordings and inbox recordings of it), every kept and every quarantined episode with its part, so
conservation holds over the union when it holds in each part.

The union's ``fingerprint`` is a hash of the parts' names and fingerprints: it changes exactly when a
part's inputs or settings change. Dataset paths are recorded relative to the prepared folder
(``rel``), so a later stage on another machine finds them under its own copy.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from assets.episodes.ingest import REPORT_FILE, UNREGISTERED, flag_kind

PARTS_DIR = "parts"  # synced/parts/<robot>: the built-in recordings of one robot
EXTRA_PART = "extra"  # synced/extra: the configured extra sources


class PartMissingError(FileNotFoundError):
    """A part the union needs has no ingest report yet."""


class PartStaleError(RuntimeError):
    """A part was ingested from other files than its source folder holds now."""


@dataclass(frozen=True)
class Part:
    """One separately ingested part: ``name`` (``<robot>``, ``inbox/<key>`` or ``extra``), the folder that holds
    its ``ingest_report.json`` and ``lerobot/<robot>`` datasets, and what to materialize when it is missing."""

    name: str
    folder: Path
    asset: str = "source_episodes"

    def report(self) -> dict:
        path = self.folder / REPORT_FILE
        if not path.is_file():
            raise PartMissingError(f"{path}: part '{self.name}' is not ingested yet; materialize '{self.asset}' first")
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not a readable ingest report ({exc.msg} at line {exc.lineno})") from None


def union_report(parts: Sequence[Part], root: Path) -> dict:
    """The report of every part together, in the layout of one ingest report plus ``parts`` and ``duplicates``.

    Args:
        parts: the parts, in any order (the union is sorted by part name, so the order does not matter).
        root: the prepared folder; every part's folder must lie under it.

    Returns:
        ``inputs``, ``episodes_in``, ``kept`` and ``quarantined`` (each entry with its ``part``), ``notes``,
        ``frames``, ``datasets`` (``"<part>:<robot>"`` -> the part's dataset info with ``robot``, ``part`` and
        ``rel``, the dataset folder relative to ``root``), ``fingerprint``, ``parts`` (name -> counts and
        fingerprint), ``duplicates`` (episode uids kept by more than one part: the same recording ingested
        twice, which the conservation check reports) and the counts ``to_dict`` of one report has.

    Raises:
        PartMissingError: a part has no report; ValueError: two parts share a name, or a part lies outside ``root``.
    """
    names = [p.name for p in parts]
    if len(set(names)) != len(names):
        dup = sorted(n for n, c in Counter(names).items() if c > 1)
        raise ValueError(f"parts named twice: {', '.join(dup)}")
    root = Path(root)
    out: dict = {"inputs": [], "episodes_in": 0, "kept": [], "quarantined": [], "notes": [], "frames": 0}
    out |= {"datasets": {}, "parts": {}}
    for part in sorted(parts, key=lambda p: p.name):
        try:
            base = part.folder.resolve().relative_to(root.resolve())
        except ValueError:
            raise ValueError(f"part '{part.name}': {part.folder} is not under the prepared folder {root}") from None
        rep = part.report()
        out["inputs"] += rep["inputs"]
        out["episodes_in"] += int(rep["episodes_in"])
        out["kept"] += [{**k, "part": part.name} for k in rep["kept"]]
        out["quarantined"] += [{**q, "part": part.name} for q in rep["quarantined"]]
        out["notes"] += [{**n, "part": part.name} for n in rep.get("notes", [])]
        out["frames"] += int(rep["frames"])
        for robot, info in sorted(rep["datasets"].items()):
            rel = (base / "lerobot" / robot).as_posix()
            out["datasets"][f"{part.name}:{robot}"] = {**info, "robot": robot, "part": part.name, "rel": rel}
        out["parts"][part.name] = {
            "fingerprint": rep["fingerprint"],
            "episodes_in": int(rep["episodes_in"]),
            "kept": len(rep["kept"]),
            "quarantined": len(rep["quarantined"]),
            "folder": base.as_posix(),
        }
    uids = Counter(f"{k['robot']}/{k['episode']}" for k in out["kept"])
    out["duplicates"] = sorted(u for u, c in uids.items() if c > 1)
    pairs = [[name, p["fingerprint"]] for name, p in out["parts"].items()]
    out["fingerprint"] = hashlib.sha256(json.dumps(pairs).encode()).hexdigest()[:16]
    out["quarantine_reasons"] = dict(Counter(q["reason"] for q in out["quarantined"]))
    out["flag_counts"] = dict(
        Counter(kind for k in out["kept"] for kind in sorted({flag_kind(f) for f in k.get("flags", [])}))
    )
    out["unregistered_robots"] = dict(
        Counter(k["robot"] for k in out["kept"] if any(flag_kind(f) == UNREGISTERED for f in k.get("flags", [])))
    )
    out["episodes_kept"] = len(out["kept"])
    out["episodes_quarantined"] = len(out["quarantined"])
    return out


def check_current(part: Part, current: Sequence[str | Path]) -> None:
    """Raise ``PartStaleError`` when ``part`` was ingested from other files than ``current`` (the files its
    source folder holds now, e.g. ``expand_sources([folder])``), compared by file name: a recording added to or
    removed from a robot's folder after its ingestion. (A file rewritten under its name is Dagster's to see: the
    part's upstream asset was materialized after it.)"""
    had = {Path(i).name for i in part.report()["inputs"]}
    now = {Path(c).name for c in current}
    if had != now:
        added, gone = sorted(now - had), sorted(had - now)
        what = "; ".join(
            f"{len(names)} {label}, e.g. {names[0]}" for names, label in ((added, "new"), (gone, "gone")) if names
        )
        raise PartStaleError(
            f"part '{part.name}' ({part.folder}) was ingested from other files than its source holds now ({what}): "
            f"materialize '{part.asset}' for it again"
        )


def conservation_problems(report: dict) -> list[str]:
    """What breaks conservation in a (union or part) report: counts that do not add up, input files no
    episode came from, and episodes kept twice. Empty: every input episode is kept or quarantined, once."""
    kept, quar, n_in = len(report["kept"]), len(report["quarantined"]), int(report["episodes_in"])
    problems = []
    if kept + quar != n_in:
        problems.append(f"kept {kept} + quarantined {quar} != {n_in} input episodes")
    sources = {k["source"] for k in report["kept"]} | {q["source"] for q in report["quarantined"]}
    missing = sorted(set(report["inputs"]) - sources)
    if missing:
        problems.append(f"{len(missing)} input file(s) with no kept or quarantined episode, e.g. {missing[0]}")
    for uid in report.get("duplicates", []):
        problems.append(f"episode {uid} kept by more than one part (the same recording ingested twice)")
    return problems
