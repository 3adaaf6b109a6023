"""rosbag2 folders: one ROS 2 recording split across several MCAP files, read as ONE episode.

The folder's ``metadata.yaml`` (``rosbag2_bagfile_information``) lists the bag's files
(``relative_file_paths``, or ``files``; paths relative to the bag's parent folder for metadata
version < 4) and its per-topic message counts. The episode is keyed by the folder's name; the
messages of every listed file are merged per topic in log-time order (the files in metadata
order, so ties keep it), and ``declared`` holds the metadata's counts (mismatches with the files
noted), else the sum of the files' statistics records. Only MCAP storage without rosbag2
compression is read (``unknown_format`` otherwise); ``.mcap`` files the metadata does not list
are noted and not read.

A listed file that is missing or unreadable makes the bag incomplete: one ``SourceProblem``
naming every such file and no episode (part of a recording is not an episode, as a truncated
single file is not). A folder without ``metadata.yaml`` whose MCAP files are all
``<folder>_<n>.mcap`` (n = 0, 1, ..., at least two, ROS 2 profile), as a recorder that died
before writing the metadata leaves it, is read the same way in index order, with a note.

Scanning, decoding and the topic mapping are ``ros2_mcap``'s, as for a single file.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from assets.core.files import sha256_file
from assets.core.types import ReadResult
from assets.readers.ros2_mapping import MappingError, Ros2Mapping, as_mapping
from assets.readers.ros2_mcap import (
    McapFileError,
    McapScan,
    build_episode,
    channel_schema_name,
    decode_topics,
    mcap_profile,
    scan_files,
    scan_notes,
    with_problem,
)
from assets.readers.ros2_messages import RawTopic

METADATA_FILE = "metadata.yaml"
_BAG_KEY = "rosbag2_bagfile_information"


def is_rosbag2_folder(path: str | Path) -> bool:
    """A folder holding a rosbag2 ``metadata.yaml``, or one without it whose files are all
    ``<folder>_<n>.mcap`` (n = 0, 1, ...) with the ROS 2 profile (a bag whose recorder died)."""
    path = Path(path)
    meta = path / METADATA_FILE
    if meta.is_file():
        try:
            return _BAG_KEY in meta.read_text(errors="replace")
        except OSError:
            return False
    return _indexed_files(path) is not None


def _indexed_files(path: Path) -> list[Path] | None:
    """``<folder>_0.mcap``, ``<folder>_1.mcap``, ... in index order when they are all the folder's MCAP
    files (none in sub-folders), at least two, every one with the ROS 2 profile; else None."""
    if not path.is_dir():
        return None
    pat = re.compile(rf"^{re.escape(path.name)}_(\d+)\.mcap$")
    idx = {}
    for p in path.rglob("*.mcap"):  # stops at the first file of another name
        m = pat.match(p.name)
        if m is None or p.parent != path:
            return None
        idx[int(m.group(1))] = p
    if len(idx) < 2 or sorted(idx) != list(range(len(idx))):
        return None
    files = [idx[i] for i in range(len(idx))]
    return files if all(mcap_profile(f) == "ros2" for f in files) else None


@dataclass
class _Bag:
    name: str
    files: list[Path]
    declared: dict[str, int] | None  # per-topic counts of metadata.yaml
    notes: list[str]


def _bag_layout(folder: Path) -> _Bag:
    """The bag's files and declared counts from ``metadata.yaml``; ``McapFileError`` when unusable."""
    import yaml

    name = folder.name
    meta_path = folder / METADATA_FILE
    if not meta_path.is_file():
        files = _indexed_files(folder)
        if files is None:
            raise McapFileError("missing_metadata", f"{folder}: no rosbag2 {METADATA_FILE}")
        return _Bag(
            name,
            files,
            None,
            [
                f"rosbag2 bag without {METADATA_FILE}: its {len(files)} files {name}_0..{len(files) - 1}.mcap "
                f"are read as one recording in index order (as `ros2 bag reindex` would list them)"
            ],
        )
    where = f"{meta_path}"
    try:
        doc = yaml.safe_load(meta_path.read_text())
    except (yaml.YAMLError, OSError, UnicodeDecodeError) as exc:
        raise McapFileError("bad_metadata", f"{where}: not a readable rosbag2 metadata file ({exc})") from exc
    info = doc.get(_BAG_KEY) if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise McapFileError("bad_metadata", f"{where}: no '{_BAG_KEY}' mapping")
    storage = info.get("storage_identifier")
    if storage not in (None, "mcap"):
        raise McapFileError(
            "unknown_format",
            f"{where}: storage '{storage}' is not supported (MCAP only; `ros2 bag convert` writes MCAP)",
        )
    if info.get("compression_format") and str(info.get("compression_mode") or "").upper() not in ("", "NONE"):
        raise McapFileError(
            "unknown_format",
            f"{where}: rosbag2 compression ({info.get('compression_format')}, mode "
            f"{info.get('compression_mode')}) is not supported; decompress the bag first (`ros2 bag convert`)",
        )
    rel = info.get("relative_file_paths")
    if rel is None and isinstance(info.get("files"), list):
        rel = [f.get("path") for f in info["files"] if isinstance(f, dict)]
    if not isinstance(rel, list) or not rel or not all(isinstance(r, str) and r for r in rel):
        raise McapFileError("bad_metadata", f"{where}: 'relative_file_paths' must list the bag's files, got {rel!r}")
    version = info.get("version")
    files = []
    for r in rel:
        p = folder / r
        # Bags of metadata version < 4 list paths relative to the bag's parent folder.
        if not p.exists() and isinstance(version, int) and version < 4 and (folder.parent / r).exists():
            p = folder.parent / r
        files.append(p)
    declared = None
    topics = info.get("topics_with_message_count")
    if isinstance(topics, list):
        declared = {}
        for t in topics:
            try:
                declared[str(t["topic_metadata"]["name"])] = int(t["message_count"])
            except (KeyError, TypeError, ValueError):
                declared = None
                break
    notes = []
    listed = {p.resolve() for p in files}
    extra = sorted(p.name for p in folder.glob("*.mcap") if p.resolve() not in listed)
    if extra:
        notes.append(f"{METADATA_FILE} does not list {extra}; not read")
    return _Bag(name, files, declared, notes)


def read_rosbag2(
    folder: str | Path,
    mapping: Ros2Mapping | dict | str | Path | None = None,
    verify_images: bool = False,
) -> ReadResult:
    """Read a rosbag2 folder as ONE episode (see the module docstring), keyed by the folder's name."""
    folder = Path(folder)
    try:
        mp = as_mapping(mapping)
        bag = _bag_layout(folder)
    except MappingError as exc:
        return with_problem(ReadResult(), folder, exc.reason, f"{folder}: {exc}")
    except McapFileError as exc:
        return with_problem(ReadResult(), folder, exc.reason, str(exc), folder.name)
    result = ReadResult()
    wanted = mp.wanted_topics()
    scans, bad = scan_files(bag.files, wanted)
    if bad:
        return with_problem(result, folder, bad[0].reason, _incomplete(folder, bag.name, bad), bag.name)
    notes = list(bag.notes)
    parts = []
    for f, scan in scans:  # one summary of the merged topics below; the rest prefixed with the file
        notes.extend(f"{f.name}: {n}" for n in scan_notes(scan) if not n.startswith("topics: "))
        parts.append((scan, decode_topics(f, scan, wanted, result, notes, bag.name)))
    notes = list(dict.fromkeys(notes))  # a bag's files repeat the same decoder notes
    counts, declared, decoded = _merge(parts, notes)
    notes.insert(len(bag.notes), f"topics: {_topic_summary(parts, counts)}")
    declared = _bag_declared(bag.declared, declared, counts, notes)
    sha = _bag_digest(folder, bag.files)
    return build_episode(result, folder, bag.name, sha, mp, counts, declared, decoded, verify_images, notes)


def _incomplete(folder: Path, key: str, errors: list[Exception]) -> str:
    """The problem of a bag with a missing or unreadable file: its one episode is not read."""
    return f"{folder}: rosbag2 bag '{key}' is incomplete, so its episode is not read: " + "; ".join(map(str, errors))


def _merge(
    parts: list[tuple[McapScan, dict[str, tuple[RawTopic, list]]]], notes: list[str]
) -> tuple[dict[str, int], dict[str, int] | None, dict[str, tuple[RawTopic, list]]]:
    """The files' messages per topic (by name: channel ids differ between files) in log-time order,
    their counts, and the sum of their statistics records (None when a file has none)."""
    counts: dict[str, int] = {}
    for scan, _ in parts:
        for t, n in scan.counts.items():
            counts[t] = counts.get(t, 0) + n
    declared: dict[str, int] | None = {}
    for scan, _ in parts:
        d = scan.declared_counts
        if d is None:
            declared = None
            break
        for t, n in d.items():
            declared[t] = declared.get(t, 0) + n
    decoded: dict[str, tuple[RawTopic, list]] = {}
    for topic in dict.fromkeys(t for _, dec in parts for t in dec):
        pieces = [dec[topic] for _, dec in parts if topic in dec]
        first = pieces[0][0]
        if len({tp.schema_name for tp, _ in pieces}) > 1:
            notes.append(
                f"topic {topic}: the files give it several schemas {sorted({tp.schema_name for tp, _ in pieces})}"
            )
        log_ns = np.concatenate([np.asarray(tp.log_ns, dtype=np.int64) for tp, _ in pieces])
        msgs = [m for _, ms in pieces for m in ms]
        order = np.argsort(log_ns, kind="stable")
        if not np.array_equal(order, np.arange(order.size)):
            notes.append(f"topic {topic}: the files' messages overlap in time; merged by log time")
        merged = RawTopic(
            topic,
            first.schema_name,
            first.schema_encoding,
            first.message_encoding,
            log_ns[order].tolist(),
            [],
            sum(tp.n for tp, _ in pieces),
        )
        decoded[topic] = (merged, [msgs[i] for i in order])
    return counts, declared, decoded


def _topic_summary(parts: list[tuple[McapScan, dict]], counts: dict[str, int]) -> str:
    schemas: dict[str, str] = {}
    for scan, _ in parts:
        for ch in scan.channels.values():
            schemas.setdefault(ch.topic, channel_schema_name(scan, ch))
    return ", ".join(f"{t} ({schemas[t]}): {n}" for t, n in counts.items()) or "none"


def _bag_declared(
    meta: dict[str, int] | None, files: dict[str, int] | None, counts: dict[str, int], notes: list[str]
) -> dict[str, int] | None:
    """The counts the bag declares: metadata.yaml's (mismatches with the files noted), else the files' statistics."""
    if meta is None:
        return files
    for t, n in meta.items():
        if counts.get(t, 0) != n:
            notes.append(f"{METADATA_FILE} declares {n} messages on {t}, the bag's files hold {counts.get(t, 0)}")
    return meta


def _bag_digest(folder: Path, files: list[Path]) -> str:
    """sha256 over the bag's metadata and its files (relative path + content hash), in metadata order."""
    h = hashlib.sha256()
    for p in ([folder / METADATA_FILE] if (folder / METADATA_FILE).is_file() else []) + files:
        try:
            rel = p.relative_to(folder)
        except ValueError:
            rel = p.name
        h.update(f"{rel}:{sha256_file(p)}\n".encode())
    return h.hexdigest()
