"""Raw logs -> synced, quality-gated LeRobot v3.0 datasets (one per robot), with a JSON report.

Every input episode ends in exactly one place: kept (written to a dataset) or quarantined
(with a reason and a message naming the file). Conservation counts episodes: a multi-episode
file (an RLDS shard) whose episodes a reader problem keeps out counts each of them as an input
and as quarantined, one entry per episode with the file and the reason (``problem_entries``);
a file that cannot be read at all, or whose episodes cannot be counted, counts as one
quarantined input (the entry says so). Re-running on unchanged inputs with the same settings
is a no-op.

A forward gap in an episode's state timestamps of at most ``IngestConfig.max_clock_gap_ticks``
control ticks is a ``clock_gap`` flag on the kept episode; a longer one, or a step backwards,
quarantines it (``clock_jump``; ``sync.quality_issues``).

Robots are treated alike whatever the reader: an episode of a robot outside the embodiment
registry is kept and flagged ``unregistered_robot`` (the report counts flags by kind); the ROS 2
mapping must name its robot, and a bad mapping raises ``MappingError`` before any source is read.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import shutil
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from assets.core.files import atomic_write_bytes, sha256_file
from assets.core.types import RawEpisode, ReadResult, SourceProblem
from assets.episodes.frames import FrameDecodeError
from assets.episodes.lerobot_writer import WRITERS, EpisodeWriter, make_writer
from assets.episodes.publish import remove_stale_builds
from assets.episodes.sidecars import EPISODES_FILE
from assets.episodes.sync import (
    MAX_CLOCK_GAP_TICKS,
    Quarantine,
    SyncedEpisode,
    clock_gap_flags,
    post_sync_issues,
    quality_issues,
    sync_episode,
)
from assets.readers.lerobot_local import FOLDER_NOTE_KINDS
from assets.readers.rlds import ShardProblem
from sim_eval.robots.registry import robot_names

# Part of the fingerprint: bump when the written datasets change (4: unregistered robots kept;
# 5: short clock gaps kept and flagged, a quarantined shard counted by episode).
INGEST_VERSION = "5"
REPORT_FILE = "ingest_report.json"
LOCK_FILE = ".ingest.lock"


@dataclass
class IngestConfig:
    tolerance_s: float | None = None  # None: half a period of each stream
    use_videos: bool = True
    mapping: str | None = None  # ROS 2 topic mapping (YAML); its content is part of the fingerprint
    writer: str = "stream"  # "stream" (fast, videos) or "lerobot" (LeRobotDataset.save_episode, the reference)
    control_rate_hz: float | None = None  # control rate of RLDS shards that record none (None: they must record one)
    # The longest forward step of the state timestamps, in control ticks, kept as a ``clock_gap``
    # flag; longer (or any step <= 0) is a ``clock_jump`` quarantine.
    max_clock_gap_ticks: float = MAX_CLOCK_GAP_TICKS

    def __post_init__(self) -> None:
        if self.writer not in WRITERS:
            raise ValueError(f"unknown dataset writer '{self.writer}' (choose from {', '.join(WRITERS)})")
        rate = self.control_rate_hz
        if rate is not None and not _positive_number(rate):
            raise ValueError(f"control_rate_hz must be a positive number, got {rate!r}")
        if not _positive_number(self.max_clock_gap_ticks):
            raise ValueError(f"max_clock_gap_ticks must be a positive number, got {self.max_clock_gap_ticks!r}")

    def key(self) -> dict:
        key = asdict(self)
        if self.mapping is not None and Path(self.mapping).is_file():
            key["mapping_sha256"] = sha256_file(Path(self.mapping))  # an edited mapping is a new ingest
        return key


def _positive_number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float)) and v > 0 and v != float("inf")


@dataclass
class IngestReport:
    inputs: list[str]
    episodes_in: int = 0
    kept: list[dict] = field(default_factory=list)  # source, episode, robot, frames
    # source, episode, reason, detail (+ problem_episodes: a shard problem's episode count, None: uncounted)
    quarantined: list[dict] = field(default_factory=list)
    notes: list[dict] = field(default_factory=list)  # source, note: the readers' dataset-level lines
    frames: int = 0
    datasets: dict[str, dict] = field(default_factory=dict)
    fingerprint: str = ""
    seconds: float = 0.0
    skipped: bool = False

    def to_dict(self) -> dict:
        d = asdict(self)
        d["quarantine_reasons"] = dict(Counter(q["reason"] for q in self.quarantined))
        d["flag_counts"] = self.flag_counts()
        d["unregistered_robots"] = dict(
            Counter(k["robot"] for k in self.kept if any(flag_kind(f) == UNREGISTERED for f in k.get("flags", [])))
        )
        d["episodes_kept"] = len(self.kept)
        d["episodes_quarantined"] = len(self.quarantined)
        return d

    def flag_counts(self) -> dict[str, int]:
        """Kept episodes per flag kind (``flag_kind``); an episode with two flags of a kind counts once."""
        return dict(Counter(kind for k in self.kept for kind in sorted({flag_kind(f) for f in k.get("flags", [])})))

    @property
    def conserved(self) -> bool:
        return len(self.kept) + len(self.quarantined) == self.episodes_in


UNREGISTERED = "unregistered_robot"
# Reader notes that say the source disagrees with its own metadata: the episode is kept, flagged.
READER_FLAG_KINDS = FOLDER_NOTE_KINDS


def flag_kind(flag: str) -> str:
    """A flag's kind: the text before its first ':' (``joint_limit``, ``unregistered_robot``, ...)."""
    return flag.split(":", 1)[0].strip()


def expand_sources(sources: Iterable[str | Path]) -> list[Path]:
    """Files and dataset folders to read. A folder with meta/info.json is one LeRobot dataset and a
    rosbag2 folder (metadata.yaml and its split .mcap files) one bag; another folder contributes
    its *.mcap and *.tfrecord* files and its rosbag2 bag folders (recursively, ``folder_sources``)."""
    from assets.readers.rosbag2 import is_rosbag2_folder
    from assets.readers.sources import folder_sources

    out: list[Path] = []
    for s in sources:
        p = Path(s)
        if p.is_dir() and not (p / "meta" / "info.json").is_file() and not is_rosbag2_folder(p):
            out.extend(folder_sources(p))
        else:
            out.append(p)
    return out


def fingerprint_inputs(paths: list[Path], cfg: IngestConfig) -> str:
    h = hashlib.sha256(json.dumps({"v": INGEST_VERSION, "cfg": cfg.key()}, sort_keys=True).encode())
    for p in sorted(paths):
        h.update(str(p.name).encode())
        if p.is_file():
            h.update(sha256_file(p).encode())
        elif p.is_dir():
            for q in sorted(x for x in p.rglob("*") if x.is_file()):
                h.update(str(q.relative_to(p)).encode())
                h.update(sha256_file(q).encode())
        else:
            h.update(b"missing")
    return h.hexdigest()[:20]


def registry_flags(raw: RawEpisode, known: set[str] | None = None) -> list[str]:
    """``unregistered_robot`` when the episode's robot is not in the embodiment registry (every
    reader alike): the episode is kept, the Drake stages skip it."""
    known = set(robot_names()) if known is None else known
    if raw.robot in known:
        return []
    if not raw.robot:
        return [f"{UNREGISTERED}: the source names no robot (its episodes go to the 'unknown' dataset)"]
    return [
        f"{UNREGISTERED}: robot '{raw.robot}' is not in the embodiment registry "
        f"(register it in a robots YAML: docs/robots.md)"
    ]


def gate_and_sync(raws: list[RawEpisode], cfg: IngestConfig) -> tuple[list[SyncedEpisode], list[Quarantine]]:
    """The quality gate and sync of a source's episodes: (kept, quarantined). A robot outside the
    registry is no reason to quarantine: its episodes are kept with an ``unregistered_robot`` flag."""
    known = set(robot_names())
    kept, quarantined = [], []
    for raw in raws:
        issues = quality_issues(raw, max_gap_ticks=cfg.max_clock_gap_ticks)
        if issues:
            reason, detail = issues[0]
            quarantined.append(
                Quarantine(
                    str(raw.source),
                    raw.episode_key,
                    reason,
                    detail + (f" (+{len(issues) - 1} more)" if len(issues) > 1 else ""),
                )
            )
            continue
        ep = sync_episode(raw, cfg.tolerance_s)
        post = post_sync_issues(ep)
        if post:
            quarantined.append(Quarantine(str(raw.source), raw.episode_key, post[0][0], post[0][1]))
            continue
        ep.flags.extend(registry_flags(raw, known))
        ep.flags.extend(clock_gap_flags(raw, cfg.max_clock_gap_ticks))
        ep.flags.extend(p for p in raw.problems if flag_kind(p) in READER_FLAG_KINDS)
        ep.flags.extend(joint_limit_flags(ep))
        kept.append(ep)
    return kept, quarantined


def joint_limit_flags(ep: SyncedEpisode) -> list[str]:
    """Flag (not quarantine) recorded joint positions outside the registry robot's limits."""
    if ep.raw.robot not in set(robot_names()) or ep.raw.embodiment is None:
        return []
    import numpy as np

    lo = np.asarray(ep.raw.embodiment["joint_lower"])
    hi = np.asarray(ep.raw.embodiment["joint_upper"])
    if ep.state.shape[1] != lo.size:
        return [f"state_width: state width {ep.state.shape[1]} differs from the robot's {lo.size} joints"]
    bad = (ep.state < lo - 1e-6) | (ep.state > hi + 1e-6)
    if bad.any():
        k, j = map(int, np.argwhere(bad)[0])
        return [f"joint_limit: {int(bad.sum())} samples outside limits (first: tick {k}, joint {j})"]
    return []


WriterFactory = Callable[[Path, str], EpisodeWriter]


def ingest(
    sources: Iterable[str | Path],
    out_dir: str | Path,
    cfg: IngestConfig | None = None,
    progress: Callable[[str], None] | None = None,
    force: bool = False,
    writer_factory: WriterFactory | None = None,
) -> IngestReport:
    """Ingest ``sources`` into ``out_dir`` (see the module docstring). ``writer_factory(datasets_root,
    robot)`` builds each robot's writer in place of ``cfg.writer``'s (benchmarks time other writer
    settings through the same path); the fingerprint does not know about it, so use a fresh folder."""
    cfg = cfg or IngestConfig()
    out_dir = Path(out_dir)
    mapping = _checked_mapping(cfg)  # before anything is read or written

    def configured_writer(root: Path, robot: str) -> EpisodeWriter:
        return make_writer(root, robot, cfg.use_videos, cfg.writer, progress)

    with _exclusive(out_dir):
        return _ingest(sources, out_dir, cfg, progress, force, writer_factory or configured_writer, mapping)


def _checked_mapping(cfg: IngestConfig):
    """The ROS 2 mapping, parsed and checked once before any source is read: a mapping that does
    not name its robot, or is otherwise malformed, raises ``MappingError`` naming the file and key."""
    if cfg.mapping is None:
        return None
    from assets.readers.ros2_mapping import load_mapping

    return load_mapping(cfg.mapping, require_robot=True)


class IngestBusyError(RuntimeError):
    """Another ingest is writing to the same output folder."""


@contextlib.contextmanager
def _exclusive(out_dir: Path):
    """Hold an exclusive lock on ``out_dir`` (one ingest per output folder at a time). The OS
    drops it when the process dies, so a killed run never blocks the next."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / LOCK_FILE, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise IngestBusyError(f"{out_dir}: another ingest is writing here (lock {LOCK_FILE} is held)") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _unchanged_report(report_path: Path, fp: str, progress) -> IngestReport | None:
    """The previous run's report if it had the same fingerprint and its datasets are all there."""
    if not report_path.is_file():
        return None
    old = json.loads(report_path.read_text())
    if old.get("fingerprint") != fp or not all(Path(d["path"]).is_dir() for d in old.get("datasets", {}).values()):
        return None
    if progress:
        progress(f"ingest: inputs unchanged ({fp}); {old['episodes_kept']} episodes already written")
    return IngestReport(
        inputs=old["inputs"],
        episodes_in=old["episodes_in"],
        kept=old["kept"],
        quarantined=old["quarantined"],
        notes=old.get("notes", []),
        frames=old["frames"],
        datasets=old["datasets"],
        fingerprint=fp,
        skipped=True,
    )


def _ingest_source(
    path: Path,
    cfg: IngestConfig,
    report: IngestReport,
    writers: dict[str, EpisodeWriter],
    new_writer: Callable[[str], EpisodeWriter],
    mapping=None,
) -> None:
    """Read, gate and sync one source and write its kept episodes; every episode lands in the report."""
    from assets.readers.sources import read_source

    result = read_source(
        path, mapping=mapping if mapping is not None else cfg.mapping, control_rate_hz=cfg.control_rate_hz
    )
    add_read_notes(report, path, result)
    kept, quarantined = gate_and_sync(result.episodes, cfg)
    # One entry per episode a problem keeps out (a shard's: each of them; else one input).
    for prob in result.problems:
        entries = problem_entries(prob)
        report.episodes_in += len(entries)
        report.quarantined.extend(entries)
    report.episodes_in += len(result.episodes)
    for q in quarantined:
        report.quarantined.append(
            {"source": q.source, "episode": q.episode_key, "reason": q.reason, "detail": q.detail}
        )
    for ep in kept:
        robot = ep.raw.robot or "unknown"
        w = writers.get(robot)
        if w is None:
            w = writers[robot] = new_writer(robot)
        try:
            n = w.add(ep)
        except (FrameDecodeError, ValueError) as exc:
            reason = "undecodable_image" if isinstance(exc, FrameDecodeError) else "layout_mismatch"
            report.quarantined.append(
                {"source": str(ep.raw.source), "episode": ep.raw.episode_key, "reason": reason, "detail": str(exc)}
            )
            continue
        report.kept.append(
            {
                "source": str(ep.raw.source),
                "episode": ep.raw.episode_key,
                "robot": robot,
                "episode_index": n,
                "frames": ep.n_ticks,
                "flags": ep.flags,
            }
        )
        report.frames += ep.n_ticks


UNCOUNTED_NOTE = "the number of episodes in the file could not be counted: counted as one input"


def problem_entries(prob: SourceProblem) -> list[dict]:
    """The report's quarantine entries of a reader problem, one per input episode it keeps out.

    A ``ShardProblem`` (a multi-episode file's problem) gives one entry per episode it names,
    each with the file, the episode key, the reason and the detail, and ``problem_episodes``
    (how many episodes the one problem quarantines); one whose episodes could not be counted
    gives one entry (``problem_episodes`` None) whose detail says so. Any other problem is one
    entry: one input (a file that cannot be read, or one episode of it)."""
    entry = {"source": str(prob.source), "episode": prob.episode_key, "reason": prob.reason, "detail": prob.detail}
    if not isinstance(prob, ShardProblem):
        return [entry]
    keys = prob.episode_keys
    if not keys:
        return [{**entry, "detail": f"{prob.detail} ({UNCOUNTED_NOTE})", "problem_episodes": None}]
    return [{**entry, "episode": key, "problem_episodes": len(keys)} for key in keys]


def add_read_notes(report: IngestReport, path: Path, result: ReadResult) -> None:
    """Copy a source's dataset-level reader notes (``ReadResult.notes``) into the report."""
    for note in getattr(result, "notes", None) or []:
        report.notes.append({"source": str(path), "note": str(note)})


def _remove_orphan_datasets(datasets_root: Path, current: dict) -> None:
    """Datasets of robots that no longer have kept episodes would be read as current: remove them."""
    if datasets_root.is_dir():
        for d in datasets_root.iterdir():
            if d.is_dir() and d.name not in current and (d / EPISODES_FILE).is_file():
                shutil.rmtree(d)


def _ingest(
    sources, out_dir: Path, cfg: IngestConfig, progress, force: bool, writer_factory: WriterFactory, mapping=None
) -> IngestReport:
    t0 = time.perf_counter()
    paths = expand_sources(sources)
    fp = fingerprint_inputs(paths, cfg)
    report_path = out_dir / REPORT_FILE
    previous = None if force else _unchanged_report(report_path, fp, progress)
    if previous is not None:
        previous.seconds = time.perf_counter() - t0
        return previous

    report = IngestReport(inputs=[str(p) for p in paths], fingerprint=fp)
    datasets_root = out_dir / "lerobot"
    stale = remove_stale_builds(datasets_root)
    if stale and progress:
        progress(f"ingest: removed {len(stale)} unfinished build folder(s) of an interrupted run: {', '.join(stale)}")
    writers: dict[str, EpisodeWriter] = {}
    # One source at a time, each episode's frames decoded only when it is written, so memory
    # does not grow with a source's episodes. (Reading the next source on a thread while this
    # one is written measured no faster on two cores: SVT-AV1 already keeps both busy.)
    try:
        for i, path in enumerate(paths):
            _ingest_source(path, cfg, report, writers, lambda robot: writer_factory(datasets_root, robot), mapping)
            if progress and (i % 10 == 0 or i == len(paths) - 1):
                progress(
                    f"ingest: read {i + 1}/{len(paths)} sources, {len(report.kept)} kept, "
                    f"{len(report.quarantined)} quarantined"
                )
        for robot, w in sorted(writers.items()):
            info = w.close()
            if info["episodes"]:
                report.datasets[robot] = info
    except BaseException:
        for w in writers.values():
            w.abort()
        raise
    _remove_orphan_datasets(datasets_root, report.datasets)
    report.seconds = round(time.perf_counter() - t0, 3)
    atomic_write_bytes(report_path, json.dumps(report.to_dict(), indent=1, sort_keys=True).encode())
    return report
