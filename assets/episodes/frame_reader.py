"""Read selected camera frames of one episode of a LeRobot v3.0 dataset, at given control ticks.

In the v3.0 layout many episodes share one mp4 per camera: ``meta/episodes`` gives each
episode's ``videos/<key>/chunk_index``, ``file_index`` and ``from_timestamp`` in it, and
``meta/info.json`` the ``video_path`` template and ``fps``. The datasets written here hold one
video frame per control tick (``RobotDatasetWriter``), so tick ``k`` of an episode is frame
``round(from_timestamp * fps) + k`` of its file; only the span of the requested ticks is
decoded (``frames.decode_video_frames`` seeks to the keyframe before it). Image (not video)
features are read from the frame table's rows instead. ``frame_ids`` names the same frames
without decoding them (file hash and position), for caches keyed on them.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from assets.core.files import sha256_file
from assets.core.image_codec import decode_rgb
from assets.episodes.frames import decode_video_frames

CAMERA_DTYPES = ("video", "image")


class FrameReadError(ValueError):
    """The requested frames cannot be read; names the dataset, episode and camera key."""


def dataset_info(dataset_dir: Path) -> dict:
    """The dataset's ``meta/info.json``; ``FileNotFoundError`` without one, ``FrameReadError`` when not JSON."""
    path = Path(dataset_dir) / "meta" / "info.json"
    if not path.is_file():
        raise FileNotFoundError(f"{dataset_dir}: no meta/info.json (not a LeRobot dataset)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FrameReadError(f"{path}: not JSON ({exc})") from exc


def feature_names(dataset_dir: Path) -> set[str]:
    """The dataset's feature keys (meta/info.json)."""
    return set(dataset_info(dataset_dir)["features"])


def camera_keys(dataset_dir: Path) -> list[str]:
    """The dataset's camera feature keys (dtype video or image in meta/info.json), sorted."""
    features = dataset_info(dataset_dir).get("features", {})
    return sorted(k for k, ft in features.items() if ft.get("dtype") in CAMERA_DTYPES)


def _signature(folder: Path) -> tuple:
    """Names, sizes and mtimes of a folder's parquet files: a rewritten table reads afresh."""
    return tuple((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*.parquet")))


@lru_cache(maxsize=64)
def _episode_rows(episodes_dir: str, _signature: tuple) -> dict[int, dict]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted(Path(episodes_dir).rglob("*.parquet"))
    table = pa.concat_tables([pq.read_table(f, columns=_location_columns(pq.read_schema(f).names)) for f in files])
    return {int(r["episode_index"]): r for r in table.to_pylist()}


def _location_columns(names: list[str]) -> list[str]:
    """Only the columns that locate an episode, not its (wide) statistics."""
    return [n for n in names if not n.startswith("stats/")]


def episode_row(dataset_dir: Path, episode_index: int) -> dict:
    """An episode's row of ``meta/episodes`` (length, data and video locations), without its stats."""
    folder = Path(dataset_dir) / "meta" / "episodes"
    if not folder.is_dir():
        raise FileNotFoundError(f"{dataset_dir}: no meta/episodes folder (not a LeRobot v3.0 dataset)")
    rows = _episode_rows(str(folder.resolve()), _signature(folder))
    if int(episode_index) not in rows:
        raise FrameReadError(
            f"{dataset_dir}: no episode {episode_index} in meta/episodes "
            f"(the dataset has episodes {min(rows, default=None)}..{max(rows, default=None)})"
        )
    return rows[int(episode_index)]


def _check_ticks(where: str, ticks, length: int) -> np.ndarray:
    t = np.asarray(ticks)
    if t.ndim != 1 or (t.size and not np.issubdtype(t.dtype, np.integer)):
        raise FrameReadError(f"{where}: ticks must be a 1-D integer array, got shape {t.shape} dtype {t.dtype}")
    t = t.astype(np.int64)
    bad = t[(t < 0) | (t >= length)]
    if bad.size:
        raise FrameReadError(f"{where}: tick {int(bad[0])} is out of range, the episode has ticks 0..{length - 1}")
    return t


def _resolve(dataset_dir: Path, episode_index: int, ticks, camera_key: str | None):
    """info, camera key, episode row, checked ticks, and where errors say they are."""
    info = dataset_info(dataset_dir)
    keys = camera_keys(dataset_dir)
    if not keys:
        raise FrameReadError(f"{dataset_dir}: meta/info.json has no camera (video or image) feature")
    key = keys[0] if camera_key is None else camera_key
    if key not in keys:
        raise FrameReadError(f"{dataset_dir}: no camera key '{key}' (the dataset has {', '.join(keys)})")
    row = episode_row(dataset_dir, episode_index)
    where = f"{dataset_dir}: episode {episode_index}, {key}"
    return info, key, row, _check_ticks(where, ticks, int(row["length"])), where


def read_tick_frames(
    dataset_dir: Path, episode_index: int, ticks: np.ndarray, camera_key: str | None = None
) -> list[np.ndarray]:
    """HxWx3 uint8 RGB frames of episode ``episode_index`` at control ticks ``ticks`` (its
    ``frame_index`` values, repeats allowed), in the order given. ``camera_key`` defaults to the
    first of ``camera_keys``. Only the span from the first to the last requested tick is decoded."""
    dataset_dir = Path(dataset_dir)
    info, key, row, t, where = _resolve(dataset_dir, episode_index, ticks, camera_key)
    if t.size == 0:
        return []
    if info["features"][key]["dtype"] == "video":
        path, offset = episode_video_file(dataset_dir, info, row, key, where)
        return decode_video_frames(path, offset + t)
    return _image_frames(dataset_dir, info, row, key, t, where)


def frame_ids(dataset_dir: Path, episode_index: int, ticks: np.ndarray, camera_key: str | None = None) -> list[str]:
    """A stable id per requested frame, without decoding anything: the sha256 of the file that
    holds it (mp4 or frame table; hashed once per process while unchanged), the camera key and
    its position in that file. Equal ids mean equal decoded frames; a rewritten file gives new
    ids. Ticks are checked as in ``read_tick_frames``."""
    dataset_dir = Path(dataset_dir)
    info, key, row, t, where = _resolve(dataset_dir, episode_index, ticks, camera_key)
    if info["features"][key]["dtype"] == "video":
        path, offset = episode_video_file(dataset_dir, info, row, key, where)
        digest = sha256_file(path)
        return [f"{digest}:{key}:{int(k)}" for k in offset + t]
    path = _data_file(dataset_dir, info, row, where)
    digest = sha256_file(path)
    return [f"{digest}:{key}:{int(row['episode_index'])}:{int(k)}" for k in t]


def episode_video_file(dataset_dir: Path, info: dict, row: dict, key: str, where: str) -> tuple[Path, int]:
    """The mp4 holding an episode's frames and the episode's first frame in it."""
    cols = [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")]
    missing = [c for c in cols if row.get(c) is None]
    if missing:
        raise FrameReadError(f"{where}: meta/episodes has no {missing[0]} for this episode")
    chunk, file, start = (row[c] for c in cols)
    rel = info["video_path"].format(video_key=key, chunk_index=int(chunk), file_index=int(file))
    path = dataset_dir / rel
    if not path.is_file():
        raise FileNotFoundError(f"{where}: video file {rel} is missing")
    return path, int(round(float(start) * float(info["fps"])))


def _data_file(dataset_dir: Path, info: dict, row: dict, where: str) -> Path:
    rel = info["data_path"].format(chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"]))
    path = dataset_dir / rel
    if not path.is_file():
        raise FileNotFoundError(f"{where}: data file {rel} is missing")
    return path


def _image_frames(dataset_dir: Path, info: dict, row: dict, key: str, t: np.ndarray, where: str) -> list[np.ndarray]:
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    path = _data_file(dataset_dir, info, row, where)
    rel = path.relative_to(dataset_dir)
    table = pq.read_table(path, columns=[key, "episode_index", "frame_index"])
    table = table.filter(pc.equal(table["episode_index"], int(row["episode_index"])))
    by_tick = dict(zip(table["frame_index"].to_pylist(), table[key].to_pylist()))
    out = []
    for k in t.tolist():
        cell = by_tick.get(k)
        if cell is None:
            raise FrameReadError(f"{where}: {rel} has no row for tick {k}")
        data = cell["bytes"] if isinstance(cell, dict) else cell
        if data is None:  # an image stored by path, relative to the dataset
            data = (dataset_dir / cell["path"]).read_bytes()
        out.append(decode_rgb(data))
    return out


def read_episode_columns(dataset_dir: Path, episode_index: int, columns: list[str]) -> dict[str, np.ndarray]:
    """Numeric columns of one episode (rows in tick order, float64, one row per tick) from its data file. A
    v3.0 data file holds many episodes: the file's columns are read and sorted once per process while the file
    is unchanged (``_file_columns``), so reading every episode of a file costs one read of it, not one each. A
    missing column raises FrameReadError."""
    dataset_dir = Path(dataset_dir)
    info = dataset_info(dataset_dir)
    row = episode_row(dataset_dir, episode_index)
    where = f"{dataset_dir}: episode {episode_index}"
    missing = [c for c in columns if c not in info["features"]]
    if missing:
        raise FrameReadError(f"{where}: no column {missing[0]} (meta/info.json)")
    path = _data_file(dataset_dir, info, row, where)
    st = path.stat()
    episodes, values = _file_columns(str(path), st.st_size, st.st_mtime_ns, tuple(columns))
    lo, hi = np.searchsorted(episodes, [int(episode_index), int(episode_index) + 1])
    return {c: v[lo:hi].copy() for c, v in zip(columns, values)}


@lru_cache(maxsize=16)
def _file_columns(path: str, _size: int, _mtime: int, columns: tuple[str, ...]) -> tuple[np.ndarray, list[np.ndarray]]:
    """(episode index of every row, each column as float64 (rows, width)) of one data file, rows sorted by
    (episode_index, frame_index). Keyed on the file's size and mtime: a rewritten file reads afresh."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=list(dict.fromkeys([*columns, "episode_index", "frame_index"])))
    episodes = table["episode_index"].to_numpy()
    order = np.lexsort((table["frame_index"].to_numpy(), episodes))
    values = []
    for c in columns:
        col = table[c].combine_chunks()
        if pa.types.is_fixed_size_list(col.type):
            width, col = col.type.list_size, col.flatten()
        elif pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
            widths = set(col.value_lengths().to_numpy(zero_copy_only=False).tolist())
            if len(widths) > 1:
                raise FrameReadError(f"{path}: column {c} holds lists of different lengths {sorted(widths)[:3]}")
            width, col = (widths.pop() if widths else 0), col.flatten()
        else:
            width = 1
        values.append(col.to_numpy(zero_copy_only=False).astype(float).reshape(len(order), width)[order])
    return episodes[order], values
