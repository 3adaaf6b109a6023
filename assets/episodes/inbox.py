"""The inbox: a folder watched for new recordings, each ingested on its own and quarantined when bad.

A *candidate* is an entry directly in the inbox folder: an MCAP file (``*.mcap``), an RLDS shard
(a name containing ``.tfrecord``), a LeRobot dataset folder (``meta/info.json``) or a rosbag2
folder (``metadata.yaml``, or at least two ``<folder>_<n>.mcap`` split files). Names starting
with ``.`` (rsync's and most copy tools' temporary files), ending in ``.tmp`` / ``.part`` /
``.partial`` / ``.crdownload``, and the ``quarantine`` folder are never candidates.

A candidate is *settled* (no longer being written) once its signature -- (bytes, newest
mtime_ns, files), for a folder over every file inside it -- has not changed since an
observation made at least ``settle_s`` seconds earlier. Only a settled candidate is hashed;
its partition key is ``<sanitized name>-<first 16 hex digits of its content sha256>``, so the
same name with other content is another partition and the same content is the same key.

The sensor's state is an ``InboxCursor`` (JSON): every entry it observes, every key it ever
requested (never requested again), the inbox materializations already counted, and the kept
episodes counted since the last retraining. ``plan_tick``, ``count_outcomes`` and
``retrain_batch`` are the pure steps of one sensor tick; ``ingest_recording`` is what one
partition's materialization does (the recording moves to ``quarantine/<key>/`` with its report
when nothing was kept); ``accepted_recordings`` lists the accepted ones, which ``synced_episodes`` joins as they are.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

from assets.core.files import atomic_write_bytes, sha256_file
from assets.episodes.ingest import REPORT_FILE, IngestConfig, ingest

QUARANTINE_DIR = "quarantine"
ENTRY_FILE = "inbox_entry.json"  # <out_root>/<key>/inbox_entry.json: what the materialization decided
QUARANTINE_REPORT = "report.json"  # <inbox>/quarantine/<key>/report.json
CURSOR_VERSION = 1
DIGEST_CHARS = 16  # hex digits of the content sha256 in a partition key (64 bits)
STEM_CHARS = 64
TEMPORARY_SUFFIXES = (".tmp", ".part", ".partial", ".crdownload")
# Formats whose reading depends on the ingest settings: their entries record the setting used.
NEEDS_MAPPING = ("ros2_mcap", "rosbag2")
NEEDS_RATE = ("rlds",)

Signature = tuple[int, int, int]  # (bytes, newest mtime_ns, files)


@dataclass(frozen=True)
class InboxSpec:
    """How the inbox is watched.

    Args:
        folder: the inbox folder.
        settle_s: seconds a candidate's signature must stay unchanged before it is ingested.
        retrain_threshold: kept episodes (of completed inbox materializations) that trigger a
            retraining of the main job; 0 turns the trigger off.
        max_new_per_tick: settled candidates hashed and requested per tick at most (the rest wait
            for the next tick), so a large drop cannot run a tick past its timeout.
    """

    folder: Path
    settle_s: float = 10.0
    retrain_threshold: int = 20
    max_new_per_tick: int = 20

    def __post_init__(self) -> None:
        if self.settle_s < 0:
            raise ValueError(f"settle_s must be >= 0 seconds, got {self.settle_s}")
        if self.retrain_threshold < 0:
            raise ValueError(
                f"retrain_threshold must be >= 0 episodes (0: never retrain), got {self.retrain_threshold}"
            )
        if self.max_new_per_tick < 1:
            raise ValueError(f"max_new_per_tick must be >= 1, got {self.max_new_per_tick}")


# ---------------------------------------------------------------------------------------------
# scanning


@dataclass(frozen=True)
class Candidate:
    name: str
    path: Path
    kind: str  # "mcap" | "rlds" | "lerobot" | "rosbag2"
    signature: Signature


def candidate_kind(path: Path) -> str | None:
    """What an inbox entry is as a recording, or None when it is none (yet)."""
    from assets.readers.lerobot_local import is_lerobot_folder
    from assets.readers.rosbag2 import is_rosbag2_folder

    name = path.name
    if name.startswith(".") or name.endswith(TEMPORARY_SUFFIXES) or name == QUARANTINE_DIR:
        return None
    if path.is_dir():
        if is_lerobot_folder(path):
            return "lerobot"
        return "rosbag2" if is_rosbag2_folder(path) else None
    if not path.is_file():
        return None
    if ".tfrecord" in name:
        return "rlds"
    return "mcap" if path.suffix == ".mcap" else None


def signature(path: Path) -> Signature:
    """(bytes, newest mtime_ns, files) of a file, or over every file inside a folder."""
    if path.is_file():
        st = path.stat()
        return (st.st_size, st.st_mtime_ns, 1)
    size = newest = n = 0
    for p in path.rglob("*"):
        if p.is_file():
            st = p.stat()
            size, newest, n = size + st.st_size, max(newest, st.st_mtime_ns), n + 1
    return (size, newest, n)


def scan_inbox(folder: Path) -> list[Candidate]:
    """The candidates directly in ``folder``, in name order (none when it does not exist)."""
    if not folder.is_dir():
        return []
    out = []
    for p in sorted(folder.iterdir()):
        try:
            kind = candidate_kind(p)
            if kind is not None:
                out.append(Candidate(p.name, p, kind, signature(p)))
        except FileNotFoundError:  # removed while we looked: gone from this tick
            continue
    return out


def content_digest(path: Path) -> str:
    """sha256 of a file's bytes, or of a folder's relative paths and file hashes (hex)."""
    if path.is_file():
        return sha256_file(path)
    h = hashlib.sha256()
    for q in sorted(x for x in path.rglob("*") if x.is_file()):
        h.update(str(q.relative_to(path)).encode())
        h.update(sha256_file(q).encode())
    return h.hexdigest()


def key_stem(name: str) -> str:
    """The name part of a partition key: ``.mcap`` dropped, characters outside ``[A-Za-z0-9._-]``
    replaced by ``_``, runs of dots collapsed (Dagster reserves ``...``), at most 64 characters."""
    stem = name[: -len(".mcap")] if name.endswith(".mcap") else name
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", stem)
    stem = re.sub(r"\.{2,}", ".", stem)[:STEM_CHARS].strip(".-_")
    return stem or "recording"


def partition_key(name: str, digest: str) -> str:
    """``<key_stem(name)>-<first 16 hex digits of digest>``: stable, Dagster-valid, and another
    key for the same name with other content."""
    if len(digest) < DIGEST_CHARS or not re.fullmatch(r"[0-9a-f]+", digest):
        raise ValueError(f"digest must be at least {DIGEST_CHARS} lowercase hex digits, got {digest!r}")
    return f"{key_stem(name)}-{digest[:DIGEST_CHARS]}"


def key_digest(key: str) -> str:
    """The content digest part of a partition key."""
    return key.rsplit("-", 1)[-1]


def find_recording(folder: Path, key: str) -> Candidate | None:
    """The candidate in ``folder`` (or in ``folder/quarantine/<key>/``) whose content has ``key``."""
    stem, digest = key.rsplit("-", 1) if "-" in key else (key, "")
    places = [folder, folder / QUARANTINE_DIR / key]
    for place in places:
        for c in scan_inbox(place):
            if key_stem(c.name) == stem and content_digest(c.path).startswith(digest):
                return c
    return None


# ---------------------------------------------------------------------------------------------
# the sensor's cursor and one tick


@dataclass(frozen=True)
class Observation:
    signature: Signature
    since: float  # when this signature was first observed [s since the epoch]
    key: str | None = None  # its partition key, once settled and hashed


@dataclass(frozen=True)
class InboxCursor:
    """The inbox sensor's state, stored by Dagster as the sensor cursor (``to_json``)."""

    seen: dict[str, Observation] = field(default_factory=dict)  # inbox entry name -> last observation
    requested: frozenset[str] = frozenset()  # every key ever requested: never requested again
    counted: frozenset[str] = frozenset()  # keys whose materialization was counted
    after_storage_id: int = 0  # inbox materializations up to this event id are counted
    pending_episodes: int = 0  # kept episodes counted since the last retraining
    pending_keys: tuple[str, ...] = ()  # the keys that kept them
    retrains: int = 0  # retrainings requested so far

    def to_json(self) -> str:
        return json.dumps(
            {
                "version": CURSOR_VERSION,
                "seen": {
                    n: {"sig": list(o.signature), "since": o.since, "key": o.key} for n, o in sorted(self.seen.items())
                },
                "requested": sorted(self.requested),
                "counted": sorted(self.counted),
                "after_storage_id": self.after_storage_id,
                "pending": {"episodes": self.pending_episodes, "keys": list(self.pending_keys)},
                "retrains": self.retrains,
            },
            sort_keys=True,
            separators=(",", ":"),
        )

    @classmethod
    def from_json(cls, text: str | None) -> InboxCursor:
        """The cursor ``to_json`` wrote; None or "" (a new or reset sensor) is the empty cursor."""
        if not text:
            return cls()
        d = json.loads(text)
        if d.get("version") != CURSOR_VERSION:
            raise ValueError(f"inbox cursor version {d.get('version')!r} is not {CURSOR_VERSION}; reset the sensor")
        return cls(
            seen={n: Observation(tuple(o["sig"]), float(o["since"]), o.get("key")) for n, o in d["seen"].items()},
            requested=frozenset(d["requested"]),
            counted=frozenset(d["counted"]),
            after_storage_id=int(d["after_storage_id"]),
            pending_episodes=int(d["pending"]["episodes"]),
            pending_keys=tuple(d["pending"]["keys"]),
            retrains=int(d["retrains"]),
        )


@dataclass(frozen=True)
class TickPlan:
    cursor: InboxCursor
    new: list[tuple[str, str]] = field(default_factory=list)  # (key, name): register and ingest
    waiting: list[str] = field(default_factory=list)  # names not settled yet (or deferred to the next tick)
    known: list[str] = field(default_factory=list)  # settled names whose key was requested before
    duplicates: list[tuple[str, str]] = field(default_factory=list)  # (name, key): same content as a requested key


def plan_tick(
    cursor: InboxCursor,
    candidates: Iterable[Candidate],
    now: float,
    settle_s: float,
    max_new: int = 20,
    digest: Callable[[Path], str] = content_digest,
) -> TickPlan:
    """One tick's decisions: which candidates are new settled recordings to request.

    A candidate whose signature differs from the cursor's observation (or that the cursor has
    not seen) is observed anew at ``now``; one unchanged since an observation at least
    ``settle_s`` before ``now`` is settled, hashed (at most ``max_new`` per tick) and requested
    unless its key, or another key with the same content, was requested before. Entries gone
    from the inbox are forgotten; requested keys never are.
    """
    seen: dict[str, Observation] = {}
    requested = set(cursor.requested)
    digests = {key_digest(k) for k in requested}
    plan = TickPlan(cursor)
    for c in candidates:
        prev = cursor.seen.get(c.name)
        if prev is None or prev.signature != c.signature:
            seen[c.name] = Observation(c.signature, now)
            plan.waiting.append(c.name)
            continue
        if prev.key is not None:
            seen[c.name] = prev
            plan.known.append(c.name)
            continue
        if now - prev.since < settle_s or len(plan.new) >= max_new:
            seen[c.name] = prev
            plan.waiting.append(c.name)
            continue
        try:
            key = partition_key(c.name, digest(c.path))
            after = signature(c.path)
        except FileNotFoundError:  # removed while we hashed it: gone from this tick
            continue
        if after != c.signature:  # written to while we hashed it: not settled after all
            seen[c.name] = Observation(after, now)
            plan.waiting.append(c.name)
            continue
        seen[c.name] = replace(prev, key=key)
        if key in requested:
            plan.known.append(c.name)
        elif key_digest(key) in digests:
            plan.duplicates.append((c.name, next(k for k in sorted(requested) if key_digest(k) == key_digest(key))))
        else:
            plan.new.append((key, c.name))
            requested.add(key)
            digests.add(key_digest(key))
    return replace(plan, cursor=replace(cursor, seen=seen, requested=frozenset(requested)))


@dataclass(frozen=True)
class Outcome:
    """One materialization of an inbox partition, as the sensor reads it back."""

    storage_id: int
    key: str
    kept: int


def count_outcomes(cursor: InboxCursor, outcomes: Iterable[Outcome]) -> InboxCursor:
    """Add the kept episodes of materializations not counted before (a key counts once, even
    when its partition is materialized again) to the episodes pending retraining."""
    counted, keys = set(cursor.counted), list(cursor.pending_keys)
    episodes, after = cursor.pending_episodes, cursor.after_storage_id
    for o in sorted(outcomes, key=lambda o: o.storage_id):
        after = max(after, o.storage_id)
        if o.key in counted:
            continue
        counted.add(o.key)
        if o.kept > 0:
            episodes += o.kept
            keys.append(o.key)
    return replace(
        cursor, counted=frozenset(counted), pending_episodes=episodes, pending_keys=tuple(keys), after_storage_id=after
    )


@dataclass(frozen=True)
class RetrainBatch:
    number: int
    episodes: int
    keys: tuple[str, ...]

    @property
    def run_key(self) -> str:
        """Unique per batch, even after a cursor reset restarts the numbering."""
        h = hashlib.sha256("\n".join(self.keys).encode()).hexdigest()[:12]
        return f"inbox-retrain-{self.number}-{h}"


def retrain_batch(cursor: InboxCursor, threshold: int) -> tuple[InboxCursor, RetrainBatch | None]:
    """A retraining batch when at least ``threshold`` (> 0) episodes are pending; the cursor then
    starts counting the next batch from zero."""
    if threshold <= 0 or cursor.pending_episodes < threshold:
        return cursor, None
    batch = RetrainBatch(cursor.retrains + 1, cursor.pending_episodes, cursor.pending_keys)
    return replace(cursor, pending_episodes=0, pending_keys=(), retrains=batch.number), batch


def rebuild_skip_reason(last_rebuild_at: float | None, newest_recording_at: float | None) -> str | None:
    """Why a scheduled rebuild has nothing to do (None: it has). ``last_rebuild_at``: creation
    time of the latest main run that succeeded or is still queued or running; ``newest_recording_at``:
    the latest recording materialization (built-in or accepted inbox recording)."""
    if newest_recording_at is None:
        return "no recordings have been materialized yet"
    if last_rebuild_at is not None and newest_recording_at <= last_rebuild_at:
        return "no recording arrived since the last rebuild"
    return None


# ---------------------------------------------------------------------------------------------
# one partition's materialization


class RecordingNotFoundError(FileNotFoundError):
    """The recording behind a partition key is no longer in the inbox (changed or removed)."""


@dataclass(frozen=True)
class InboxResult:
    key: str
    status: str  # "accepted" | "quarantined"
    source: str  # where the recording is now (in the inbox, or under quarantine/<key>/)
    kind: str
    episodes_in: int
    kept: int
    quarantined: int
    frames: int
    reasons: dict[str, int]
    kept_by_robot: dict[str, int]
    out_dir: str
    fingerprint: str
    up_to_date: bool
    seconds: float

    @property
    def accepted(self) -> bool:
        return self.status == "accepted"


def ingest_recording(
    folder: Path, key: str, out_root: Path, cfg: IngestConfig, progress: Callable[[str], None] | None = None
) -> InboxResult:
    """Ingest the inbox recording behind ``key`` into ``out_root/<key>``.

    Accepted (at least one episode kept): it stays where it is and ``out_root/<key>/inbox_entry.json``
    lists it for ``synced_episodes``. Quarantined (nothing kept): it moves to
    ``folder/quarantine/<key>/`` next to a copy of its ingest report.

    Raises:
        RecordingNotFoundError: no entry of the inbox (or of its quarantine folder for ``key``)
            has this key's content.
    """
    from assets.readers.sources import detect_format

    cand = find_recording(folder, key)
    if cand is None:
        raise RecordingNotFoundError(
            f"{folder}: no recording has partition key '{key}' (changed or removed after the sensor saw it; "
            "a changed recording is a new partition)"
        )
    out = out_root / key
    rep = ingest([cand.path], out, cfg, progress=progress)
    fmt = detect_format(cand.path) or cand.kind
    source = cand.path
    status = "accepted" if rep.kept else "quarantined"
    if status == "quarantined":
        qdir = folder / QUARANTINE_DIR / key
        if cand.path.parent != qdir:
            qdir.mkdir(parents=True, exist_ok=True)
            source = qdir / cand.name
            _remove(source)  # the same content quarantined before (its key is its content)
            shutil.move(str(cand.path), str(source))
        atomic_write_bytes(qdir / QUARANTINE_REPORT, (out / REPORT_FILE).read_bytes())
    entry = {
        "key": key,
        "status": status,
        "source": str(source),
        "name": cand.name,
        "format": fmt,
        "mapping": cfg.mapping if fmt in NEEDS_MAPPING else None,
        "control_rate_hz": cfg.control_rate_hz if fmt in NEEDS_RATE else None,
        "kept": len(rep.kept),
        "quarantined": len(rep.quarantined),
        "fingerprint": rep.fingerprint,
        "written_at": time.time(),  # the latest entry of a source path is its current content
    }
    atomic_write_bytes(out / ENTRY_FILE, json.dumps(entry, indent=1, sort_keys=True).encode())
    return InboxResult(
        key=key,
        status=status,
        source=str(source),
        kind=cand.kind,
        episodes_in=rep.episodes_in,
        kept=len(rep.kept),
        quarantined=len(rep.quarantined),
        frames=rep.frames,
        reasons=dict(Counter(q["reason"] for q in rep.quarantined)),
        kept_by_robot={r: i["episodes"] for r, i in rep.datasets.items()},
        out_dir=str(out),
        fingerprint=rep.fingerprint,
        up_to_date=rep.skipped,
        seconds=round(rep.seconds, 3),
    )


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


# ---------------------------------------------------------------------------------------------
# what training reads


@dataclass(frozen=True)
class AcceptedRecording:
    key: str
    source: Path
    mapping: str | None = None
    control_rate_hz: float | None = None


def accepted_recordings(out_root: Path) -> list[AcceptedRecording]:
    """The accepted inbox recordings under ``out_root`` (one ``<key>/inbox_entry.json`` each), by key.

    A recording whose file is gone is left out (deleting it from the inbox takes it out of
    training); of several keys accepted from one path (a file replaced under its name), only
    the latest is there, since the path now holds its content.
    """
    if not out_root.is_dir():
        return []
    latest: dict[str, dict] = {}
    for f in sorted(out_root.glob(f"*/{ENTRY_FILE}")):
        e = json.loads(f.read_text())
        if e["status"] != "accepted" or not Path(e["source"]).exists():
            continue
        prev = latest.get(e["source"])
        if prev is None or e.get("written_at", 0.0) >= prev.get("written_at", 0.0):
            latest[e["source"]] = e
    entries = sorted(latest.values(), key=lambda e: e["key"])
    return [AcceptedRecording(e["key"], Path(e["source"]), e.get("mapping"), e.get("control_rate_hz")) for e in entries]
