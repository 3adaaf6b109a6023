"""Reader for local LeRobot dataset folders (codebase v2.0, v2.1 and v3.0), with pyarrow only.

Layouts read (``meta/info.json`` says which):

- v2.0 / v2.1: ``meta/episodes.jsonl`` (``episode_index``, ``tasks``, ``length``),
  ``meta/tasks.jsonl`` (``task_index``, ``task``), one parquet file per episode at
  ``info["data_path"]`` and one mp4 per (episode, video key) at ``info["video_path"]``
  (templates over ``episode_chunk``, ``episode_index``, ``video_key``).
- v3.0: ``meta/episodes/chunk-*/file-*.parquet`` (per episode: ``data/chunk_index``,
  ``data/file_index``, ``dataset_from_index``, ``dataset_to_index``, and per video key
  ``videos/<key>/chunk_index``, ``file_index``, ``from_timestamp``, ``to_timestamp``),
  ``meta/tasks.parquet``, data files holding many episodes and mp4 files holding many
  episodes back to back.

Videos are not decoded. Each camera becomes ``TimedImages(encoding="video:<mp4 path>")`` whose
``frames[i]`` is the time (seconds, float) of row ``i`` inside that mp4 (v3: the episode's
``from_timestamp`` plus the row's ``timestamp``, as LeRobot queries it) and whose
``frame_indices[i]`` is the frame number inside the mp4 (``round(time * fps)``). The mp4 is
probed (container metadata and packet timestamps, no decoding) so that a missing file, a frame
count that differs from the rows, or an offset between row and video timestamps is reported.

What ``info.json`` declares but the folder does not hold never costs an episode: each quirk is
one dataset-level line, repeated in every episode's ``problems`` and prefixed by a stable kind
so that it can be counted:

- ``declared_video_missing:`` a declared video key without files (or, for one episode, its
  missing file; ``lerobot_video.DECLARED_VIDEO_MISSING``);
- ``declared_totals_mismatch:`` a total (``total_episodes``, ``total_frames``, ``total_tasks``,
  and for v2 ``total_chunks``, ``total_videos``) that disagrees with the episode index, the
  tasks table or the files.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from assets.core.feature_keys import ACTION, OBS_STATE
from assets.core.files import sha256_file
from assets.core.types import RawEpisode, ReadResult, SourceProblem, TimedArray, TimedImages
from assets.readers.lerobot_video import (
    DECLARED_VIDEO_MISSING,
    embedded_images,
    format_path_template,
    video_images,
    video_key_missing_note,
)

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
# Bookkeeping columns: not signals.
INDEX_COLUMNS = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
# Kind of the notes on an info.json total that disagrees with the folder (see the module docstring).
DECLARED_TOTALS_MISMATCH = "declared_totals_mismatch"
FOLDER_NOTE_KINDS = (DECLARED_VIDEO_MISSING, DECLARED_TOTALS_MISMATCH)


class LeRobotFolderError(ValueError):
    """A LeRobot folder cannot be read at all; names the folder and the problem."""

    def __init__(self, root: Path | str, problem: str, reason: str = "bad_metadata"):
        self.root, self.problem, self.reason = Path(root), problem, reason
        super().__init__(f"{root}: {problem}")


def is_lerobot_folder(path: Path | str) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()


# ---------------------------------------------------------------------------------------------
# metadata


def _read_jsonl(path: Path) -> list[dict]:
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise LeRobotFolderError(path.parents[1], f"{path.name} line {n} is not JSON ({exc})") from exc
    return rows


def _info(root: Path) -> dict:
    p = root / "meta" / "info.json"
    if not p.is_file():
        raise LeRobotFolderError(root, "no meta/info.json (not a LeRobot dataset folder)", "unknown_format")
    try:
        info = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise LeRobotFolderError(root, f"meta/info.json is not JSON ({exc})") from exc
    for key in ("codebase_version", "fps", "features"):
        if key not in info:
            raise LeRobotFolderError(root, f"meta/info.json has no '{key}'")
    if info["codebase_version"] not in SUPPORTED_VERSIONS:
        raise LeRobotFolderError(
            root,
            f"unsupported codebase_version '{info['codebase_version']}' (supported: {', '.join(SUPPORTED_VERSIONS)})",
            "unsupported_version",
        )
    return info


def _tasks(root: Path, version: str) -> dict[int, str]:
    if version == "v3.0":
        p = root / "meta" / "tasks.parquet"
        if not p.is_file():
            raise LeRobotFolderError(root, "no meta/tasks.parquet")
        t = pq.read_table(p)
        cols = t.column_names
        # LeRobot writes the task text as the pandas index: a column named "task" (or
        # "__index_level_0__" when the index was unnamed).
        text_col = next((c for c in ("task", "__index_level_0__") if c in cols), None)
        if text_col is None or "task_index" not in cols:
            raise LeRobotFolderError(root, f"meta/tasks.parquet has columns {cols}, expected 'task' and 'task_index'")
        return {int(i): str(s) for i, s in zip(t["task_index"].to_pylist(), t[text_col].to_pylist())}
    p = root / "meta" / "tasks.jsonl"
    if not p.is_file():
        raise LeRobotFolderError(root, "no meta/tasks.jsonl")
    return {int(r["task_index"]): str(r["task"]) for r in _read_jsonl(p)}


def _episodes_v2(root: Path) -> list[dict]:
    p = root / "meta" / "episodes.jsonl"
    if not p.is_file():
        raise LeRobotFolderError(root, "no meta/episodes.jsonl")
    return _read_jsonl(p)


def _episodes_v3(root: Path) -> list[dict]:
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise LeRobotFolderError(root, "no meta/episodes/chunk-*/file-*.parquet")
    rows = []
    for f in files:
        t = pq.read_table(f)
        t = t.select([c for c in t.column_names if not c.startswith("stats/")])
        rows.extend(t.to_pylist())
    return sorted(rows, key=lambda r: int(r["episode_index"]))


# ---------------------------------------------------------------------------------------------
# hashing


def _episode_digest(root: Path, files: list[Path]) -> str:
    """sha256 over the dataset's meta files and the files holding this episode (path + content hash)."""
    meta = sorted(p for p in (root / "meta").rglob("*") if p.is_file())
    h = hashlib.sha256()
    for p in meta + sorted(set(files)):
        if p.is_file():
            h.update(f"{p.relative_to(root)}:{sha256_file(p)}\n".encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# video probing (no decoding)


# ---------------------------------------------------------------------------------------------
# reading


def _column_array(table: pa.Table, name: str) -> np.ndarray:
    col = table[name].combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        lengths = (
            set(col.value_lengths().to_pylist()) if not pa.types.is_fixed_size_list(col.type) else {col.type.list_size}
        )
        if len(lengths) > 1:
            width = max(v for v in lengths if v is not None)
            rows = [np.asarray(r, dtype=float) if r is not None else np.zeros(0) for r in col.to_pylist()]
            out = np.full((len(rows), width), np.nan)
            for i, r in enumerate(rows):
                out[i, : r.size] = r
            return out
        flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
        return flat.reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False).astype(np.float64).reshape(len(col), -1)


def _names(feature: dict | None) -> list[str] | None:
    if not feature:
        return None
    names = feature.get("names")
    if isinstance(names, list) and names and all(isinstance(n, str) for n in names):
        return list(names)
    if isinstance(names, dict):  # e.g. {"motors": [...]}
        for v in names.values():
            if isinstance(v, list) and all(isinstance(n, str) for n in v):
                return list(v)
    return None


@dataclass
class LeRobotFolder:
    """One dataset folder's metadata and the caches its episodes share."""

    root: Path
    info: dict
    version: str
    fps: float
    tasks: dict[int, str]
    video_keys: list[str]
    image_keys: list[str]
    probe_videos: bool = True
    data_cache: dict[Path, pa.Table] = field(default_factory=dict)
    probe_cache: dict[Path, dict | Exception] = field(default_factory=dict)

    @property
    def features(self) -> dict:
        return self.info["features"]


def read_lerobot(root: str | Path, probe_videos: bool = True) -> ReadResult:
    """Read a local LeRobot dataset folder: one ``RawEpisode`` per episode.

    Args:
        root: the dataset folder (the one holding ``meta/info.json``).
        probe_videos: open each mp4 (packets only) to check its frame count and timing.

    Returns:
        ``ReadResult``; unreadable metadata gives one ``SourceProblem`` for the folder, an
        episode whose data cannot be read gives one for that episode. What ``info.json``
        declares but the folder lacks (video keys without files, totals that disagree) keeps
        the episodes: one line per quirk in ``ReadResult.notes`` (``dataset_notes``), and the
        same quirk, without the folder, in every episode's ``problems``.
    """
    root = Path(root)
    result = ReadResult()
    try:
        ds, episodes, folder_notes = _open_dataset(root, probe_videos)
    except LeRobotFolderError as exc:
        result.problems.append(SourceProblem(root, None, exc.reason, str(exc)))
        return result
    except (OSError, pa.ArrowException, KeyError, ValueError, TypeError, AttributeError) as exc:
        result.problems.append(
            SourceProblem(root, None, "bad_metadata", f"{root}: unreadable metadata ({type(exc).__name__}: {exc})")
        )
        return result
    for n, ep in enumerate(episodes):
        try:
            idx = int(ep["episode_index"])
        except (KeyError, TypeError, ValueError):
            result.problems.append(
                SourceProblem(
                    root, None, "bad_metadata", f"{root}: episode record #{n} has no valid episode_index ({ep!r:.80})"
                )
            )
            continue
        key = f"episode_{idx:06d}"
        try:
            raw = _read_episode(ds, ep, list(folder_notes))
        except _EpisodeError as exc:
            result.problems.append(SourceProblem(root, key, exc.reason, f"{root} [{key}]: {exc}"))
            continue
        except (OSError, pa.ArrowException, KeyError, ValueError, TypeError, IndexError) as exc:
            result.problems.append(
                SourceProblem(root, key, "bad_episode", f"{root} [{key}]: unreadable ({type(exc).__name__}: {exc})")
            )
            continue
        result.episodes.append(raw)
    result.notes.extend(dataset_notes(root, folder_notes))
    return result


def dataset_notes(root: Path | str, folder_notes: list[str]) -> list[str]:
    """One line per dataset-level quirk for the ingest report: ``<kind>: <root>: <what>``."""
    out = []
    for note in folder_notes:
        kind, sep, what = note.partition(": ")
        out.append(f"{kind}: {root}: {what}" if sep and kind in FOLDER_NOTE_KINDS else f"{root}: {note}")
    return out


def _open_dataset(root: Path, probe_videos: bool) -> tuple[LeRobotFolder, list[dict], list[str]]:
    """The folder's metadata, its episode records and the dataset-level notes; raises on bad metadata."""
    info = _info(root)
    version = info["codebase_version"]
    tasks = _tasks(root, version)
    episodes = _episodes_v3(root) if version == "v3.0" else _episodes_v2(root)
    fps = float(info["fps"])
    features = info["features"]
    video_keys = [k for k, f in features.items() if f.get("dtype") == "video"]
    image_keys = [k for k, f in features.items() if f.get("dtype") == "image"]
    folder_notes = _folder_notes(root, info, version, episodes, video_keys, tasks)
    if not fps > 0:
        raise LeRobotFolderError(root, f"meta/info.json: fps must be positive, got {info['fps']!r}")
    return LeRobotFolder(root, info, version, fps, tasks, video_keys, image_keys, probe_videos), episodes, folder_notes


class _EpisodeError(ValueError):
    def __init__(self, reason: str, message: str):
        self.reason = reason
        super().__init__(message)


def _folder_notes(
    root: Path, info: dict, version: str, episodes: list[dict], video_keys: list[str], tasks: dict[int, str]
) -> list[str]:
    """Dataset-level quirks, repeated in every episode's ``problems`` (each starts with its kind)."""
    notes = []
    videos_dir = root / "videos"
    for vk in video_keys:
        pattern = f"{vk}/**/*.mp4" if version == "v3.0" else f"**/{vk}/*.mp4"
        if not (videos_dir.is_dir() and any(videos_dir.glob(pattern))):
            notes.append(video_key_missing_note(vk))
    notes.extend(f"{DECLARED_TOTALS_MISMATCH}: {n}" for n in _totals_notes(root, info, version, episodes, tasks))
    return notes


def _totals_notes(root: Path, info: dict, version: str, episodes: list[dict], tasks: dict[int, str]) -> list[str]:
    """Each ``total_*`` of info.json that disagrees with the episode index, the tasks or the files."""
    found: dict[str, tuple[int, str]] = {
        "total_episodes": (len(episodes), f"the episode index lists {len(episodes)} episodes"),
        "total_tasks": (len(tasks), f"the tasks table lists {len(tasks)} tasks"),
    }
    lengths = [ep.get("length") for ep in episodes]
    if all(isinstance(n, int) and not isinstance(n, bool) for n in lengths):
        found["total_frames"] = (sum(lengths), f"the episodes' lengths add up to {sum(lengths)} frames")
    if version != "v3.0":
        chunks_size = _count(info.get("chunks_size")) or 1000
        chunks = -(-len(episodes) // chunks_size)
        found["total_chunks"] = (chunks, f"{len(episodes)} episodes of {chunks_size} a chunk need {chunks}")
        videos_dir = root / "videos"
        n_mp4 = sum(1 for _ in videos_dir.glob("**/*.mp4")) if videos_dir.is_dir() else 0
        found["total_videos"] = (n_mp4, f"the folder has {n_mp4} mp4 files")
    notes = []
    for key, (actual, what) in found.items():
        if key not in info:
            continue
        declared = _count(info[key])
        if declared is None:
            notes.append(f"info.json declares {key}={info[key]!r}, not a count; {what}")
        elif declared != actual:
            notes.append(f"info.json declares {key}={declared}; {what}")
    return notes


def _count(value) -> int | None:
    """A non-negative integer count (an int, or a float / string holding one), else None."""
    if isinstance(value, bool):
        return None
    try:
        n = float(value)
    except (TypeError, ValueError):
        return None
    return int(n) if n.is_integer() and n >= 0 else None


def _data_file_v2(root: Path, info: dict, idx: int, notes: list[str]) -> Path:
    chunks_size = int(info.get("chunks_size") or 1000)
    template = info.get("data_path", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")
    p = root / format_path_template(template, episode_chunk=idx // chunks_size, episode_index=idx)
    if p.is_file():
        return p
    # Some published datasets put {episode_index} where {episode_chunk} belongs (the GR1 sample:
    # "data/chunk-{episode_index:03d}/..."); the file then sits in chunk idx // chunks_size.
    fixed = re.sub(
        r"chunk-\{episode_index(:[^}]*)?\}", lambda m: "chunk-{episode_chunk" + (m.group(1) or "") + "}", template
    )
    alt = root / format_path_template(fixed, episode_chunk=idx // chunks_size, episode_index=idx)
    if alt.is_file():
        notes.append(
            f"info.json data_path '{template}' does not resolve for episode {idx}; read {alt.relative_to(root)}"
        )
        return alt
    found = sorted((root / "data").glob(f"**/episode_{idx:06d}.parquet"))
    if found:
        notes.append(
            f"info.json data_path '{template}' does not resolve for episode {idx}; found {found[0].relative_to(root)}"
        )
        return found[0]
    raise _EpisodeError("missing_file", f"data file {p.relative_to(root)} not found")


def _read_episode(ds: LeRobotFolder, ep: dict, notes: list[str]) -> RawEpisode:
    """One episode: its rows, time base, signals, instruction and cameras (``notes`` gets its quirks)."""
    idx = int(ep["episode_index"])
    data_path = _data_file(ds, ep, idx, notes)
    table = _episode_rows(ds, data_path, ep, idx, notes)
    ts, t_ns = _time_base(table, ds.fps, notes)
    state = _signal(table, OBS_STATE, t_ns, ds.features, notes)
    action = _signal(table, ACTION, t_ns, ds.features, notes)
    extras = _extras(ds, table, t_ns, notes)
    instruction = _instruction(table, ep, ds.tasks, notes)
    files = [data_path]
    images: dict[str, TimedImages] = {}
    for vk in ds.video_keys:
        found = video_images(ds, ep, idx, vk, ts, t_ns, notes)
        if found is not None:
            images[vk], vpath = found
            files.append(vpath)
    images.update(embedded_images(ds, table, t_ns, notes))
    declared = {"n_ticks": int(ep["length"])} if "length" in ep else {}
    if images and "length" in ep:
        declared["n_frames"] = int(ep["length"])
    return RawEpisode(
        source=ds.root,
        source_sha256=_episode_digest(ds.root, files),
        episode_key=f"episode_{idx:06d}",
        robot=ds.info.get("robot_type"),
        control_rate_hz=ds.fps,
        instruction=instruction,
        state=state,
        action=action,
        images=images,
        extras=extras,
        declared=declared,
        embodiment=None,
        labels=None,
        action_convention=None,
        problems=notes,
    )


def _data_file(ds: LeRobotFolder, ep: dict, idx: int, notes: list[str]) -> Path:
    if ds.version != "v3.0":
        return _data_file_v2(ds.root, ds.info, idx, notes)
    template = ds.info.get("data_path", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    data_path = ds.root / format_path_template(
        template, chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"])
    )
    if not data_path.is_file():
        raise _EpisodeError("missing_file", f"data file {data_path.relative_to(ds.root)} not found")
    return data_path


def _episode_rows(ds: LeRobotFolder, data_path: Path, ep: dict, idx: int, notes: list[str]) -> pa.Table:
    """The episode's rows of its data file (the last file read is cached)."""
    if data_path not in ds.data_cache:
        ds.data_cache.clear()  # one data file at a time: v3 episodes are sorted, so they come in file order
        ds.data_cache[data_path] = pq.read_table(data_path)
    table = ds.data_cache[data_path]
    rel = data_path.relative_to(ds.root)
    if "episode_index" in table.column_names:
        rows = np.where(table["episode_index"].to_numpy() == idx)[0]
        if ds.version == "v3.0" and "index" in table.column_names and "dataset_from_index" in ep:
            gidx = table["index"].to_numpy()
            want = (gidx >= int(ep["dataset_from_index"])) & (gidx < int(ep["dataset_to_index"]))
            if not np.array_equal(np.where(want)[0], rows):
                notes.append(
                    "rows selected by episode_index differ from dataset_from_index..dataset_to_index; "
                    "episode_index used"
                )
        if rows.size == 0:
            raise _EpisodeError("missing_rows", f"{rel} has no rows with episode_index {idx}")
        if rows.size != table.num_rows or rows[0] != 0:
            table = table.take(pa.array(rows))
    elif ds.version == "v3.0":
        raise _EpisodeError("bad_episode", f"{rel} has no episode_index column")
    if table.num_rows == 0:
        raise _EpisodeError("empty_episode", f"{rel} has no rows")
    return table


def _time_base(table: pa.Table, fps: float, notes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Row times in seconds and nanoseconds (synthesized from fps without a timestamp column), checked."""
    n = table.num_rows
    if "timestamp" in table.column_names:
        ts = table["timestamp"].to_numpy().astype(np.float64)
    else:
        ts = np.arange(n) / fps
        notes.append(f"no timestamp column: synthesized from the row index at {fps:g} fps")
    if n > 1:
        d = np.diff(ts)
        if np.any(d <= 0):
            notes.append(f"timestamps are not increasing at {int((d <= 0).sum())} rows")
        med = float(np.median(d)) if d.size else 0.0
        if med > 0 and abs(med * fps - 1.0) > 0.05:
            notes.append(f"median timestamp step {med:.4f}s does not match fps {fps:g}")
    if abs(ts[0]) > 0.5 / fps:
        notes.append(f"first timestamp is {ts[0]:.4f}s, not 0")
    if "frame_index" not in table.column_names:
        notes.append("no frame_index column")
    elif not np.array_equal(table["frame_index"].to_numpy(), np.arange(n)):
        notes.append("frame_index is not 0..n-1")
    return ts, np.round(ts * 1e9).astype(np.int64)


def _signal(table: pa.Table, col: str, t_ns: np.ndarray, features: dict, notes: list[str]) -> TimedArray | None:
    if col not in table.column_names:
        notes.append(f"no {col} column")
        return None
    return TimedArray(t_ns.copy(), _column_array(table, col), _names(features.get(col)))


def _extras(ds: LeRobotFolder, table: pa.Table, t_ns: np.ndarray, notes: list[str]) -> dict[str, TimedArray]:
    """Every other numeric column (bookkeeping and camera columns aside)."""
    extras: dict[str, TimedArray] = {}
    skip = {OBS_STATE, ACTION} | INDEX_COLUMNS | set(ds.image_keys) | set(ds.video_keys)
    for col in table.column_names:
        if col in skip:
            continue
        typ = table.schema.field(col).type
        if not (
            pa.types.is_integer(typ)
            or pa.types.is_floating(typ)
            or pa.types.is_boolean(typ)
            or pa.types.is_list(typ)
            or pa.types.is_fixed_size_list(typ)
        ):
            continue
        try:
            extras[col] = TimedArray(t_ns.copy(), _column_array(table, col), _names(ds.features.get(col)))
        except (pa.ArrowException, ValueError, TypeError) as exc:
            notes.append(f"column {col} skipped ({type(exc).__name__}: {exc})")
    return extras


def _instruction(table: pa.Table, ep: dict, tasks: dict[int, str], notes: list[str]) -> str:
    """The task of the rows (task_index), else the episode's first task."""
    instruction = ""
    ep_tasks = list(ep.get("tasks") or [])
    if "task_index" in table.column_names:
        tix = np.unique(table["task_index"].to_numpy())
        texts = [tasks.get(int(i)) for i in tix]
        if any(t is None for t in texts):
            notes.append(f"task_index {[int(i) for i, t in zip(tix, texts) if t is None]} not in the tasks table")
        texts = [t for t in texts if t is not None]
        if texts:
            instruction = texts[0]
        if len(texts) > 1:
            notes.append(f"{len(texts)} tasks within the episode; the first is used")
    elif ep_tasks:
        instruction = str(ep_tasks[0])
    if ep_tasks and instruction and instruction not in ep_tasks:
        notes.append(f"row task '{instruction}' is not among the episode's tasks {ep_tasks}")
    extra_tasks = [t for t in ep_tasks if t != instruction]
    if extra_tasks:
        notes.append(f"episode also lists tasks {extra_tasks} (not used as the instruction)")
    return instruction
