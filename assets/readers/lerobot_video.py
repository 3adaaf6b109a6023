"""LeRobot camera streams (the LeRobot reader's media half).

Where an episode's frames live (a video file and time span, or images embedded in the parquet
rows), probing a video, and the notes on what disagrees with ``info.json``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from assets.core.types import TimedImages

if TYPE_CHECKING:  # the reader's per-dataset state, used here as a type only
    from assets.readers.lerobot_local import LeRobotFolder

# The kind that starts every note about a declared video an episode does not have (stable, so
# the flags can be counted): the whole key without files, or this episode's file missing.
DECLARED_VIDEO_MISSING = "declared_video_missing"


def video_key_missing_note(vk: str) -> str:
    """The dataset-level note for a declared video key with no files at all."""
    return f"{DECLARED_VIDEO_MISSING}: declared video key {vk} has no files"


def _episode_video_missing(vk: str, what: str, notes: list[str]) -> None:
    """Note that this episode lacks its video for ``vk``, unless the whole key has no files (noted already)."""
    if video_key_missing_note(vk) not in notes:
        notes.append(f"{DECLARED_VIDEO_MISSING}: {what}")


def probe_video(path: Path) -> dict:
    """Frame count, first/last packet time (s), fps, size of an mp4 — from its packets, not decoded."""
    import av

    with av.open(str(path)) as c:
        if not c.streams.video:
            raise ValueError("no video stream")
        s = c.streams.video[0]
        pts = sorted(p.pts for p in c.demux(s) if p.pts is not None)
        tb = float(s.time_base)
        return {
            "n_frames": len(pts),
            "first_s": pts[0] * tb if pts else None,
            "last_s": pts[-1] * tb if pts else None,
            "fps": float(s.average_rate) if s.average_rate else None,
            "width": s.codec_context.width,
            "height": s.codec_context.height,
            "codec": s.codec_context.name,
        }


def format_path_template(template: str, **kw) -> str:
    """An ``info.json`` path template filled in; a field it names but ``kw`` lacks stays ``{field}``."""

    class _Keep(dict):
        def __missing__(self, key):  # leave unknown fields visible in the error
            return "{" + key + "}"

    return template.format_map(_Keep(**kw))


def _video_file_v2(root: Path, info: dict, idx: int, vk: str, notes: list[str]) -> Path | None:
    chunks_size = int(info.get("chunks_size") or 1000)
    template = info.get("video_path") or "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    p = root / format_path_template(template, episode_chunk=idx // chunks_size, episode_index=idx, video_key=vk)
    if p.is_file():
        return p
    fixed = re.sub(
        r"chunk-\{episode_index(:[^}]*)?\}", lambda m: "chunk-{episode_chunk" + (m.group(1) or "") + "}", template
    )
    alt = root / format_path_template(fixed, episode_chunk=idx // chunks_size, episode_index=idx, video_key=vk)
    if alt.is_file():
        notes.append(
            f"info.json video_path '{template}' does not resolve for episode {idx}; read {alt.relative_to(root)}"
        )
        return alt
    found = sorted((root / "videos").glob(f"**/{vk}/episode_{idx:06d}.mp4")) if (root / "videos").is_dir() else []
    if found:
        notes.append(
            f"info.json video_path does not resolve for {vk} episode {idx}; found {found[0].relative_to(root)}"
        )
        return found[0]
    return None


def _video_location(
    ds: LeRobotFolder, ep: dict, idx: int, vk: str, notes: list[str]
) -> tuple[Path, float, float | None] | None:
    """(mp4, the episode's first and end times in it) for one video key, or None (noted) when absent."""
    root = ds.root
    if ds.version != "v3.0":
        vpath = _video_file_v2(root, ds.info, idx, vk, notes)
        if vpath is None:
            _episode_video_missing(vk, f"video file for {vk} episode {idx} not found", notes)
            return None
        return vpath, 0.0, None
    ck = f"videos/{vk}/chunk_index"
    if ep.get(ck) is None:
        _episode_video_missing(vk, f"declared video key {vk} has no entry in the episode index", notes)
        return None
    template = ds.info.get("video_path") or "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    vpath = root / format_path_template(
        template, video_key=vk, chunk_index=int(ep[ck]), file_index=int(ep[f"videos/{vk}/file_index"])
    )
    if not vpath.is_file():
        _episode_video_missing(vk, f"video file {vpath.relative_to(root)} for {vk} not found", notes)
        return None
    return vpath, float(ep.get(f"videos/{vk}/from_timestamp") or 0.0), ep.get(f"videos/{vk}/to_timestamp")


def _probe(ds: LeRobotFolder, vpath: Path) -> dict | Exception:
    if vpath not in ds.probe_cache:
        try:
            ds.probe_cache[vpath] = probe_video(vpath)
        except Exception as exc:  # av raises its own error tree for corrupt files
            ds.probe_cache[vpath] = exc
    return ds.probe_cache[vpath]


def video_images(
    ds: LeRobotFolder, ep: dict, idx: int, vk: str, ts: np.ndarray, t_ns: np.ndarray, notes: list[str]
) -> tuple[TimedImages, Path] | None:
    """One video key of the episode: frame times and numbers in its mp4 (probed, not decoded)."""
    ft = ds.features[vk]
    shape = ft.get("shape") or [None, None, None]
    vfps = float((ft.get("video_info") or ft.get("info") or {}).get("video.fps", ds.fps))
    found = _video_location(ds, ep, idx, vk, notes)
    if found is None:
        return None
    vpath, from_ts, to_ts = found
    rel = vpath.relative_to(ds.root)
    # LeRobot's convention: row i shows the frame at time from_timestamp + timestamp[i].
    video_ts = from_ts + ts
    frame_idx = np.round(video_ts * vfps).astype(np.int64)
    height, width = shape[0], shape[1]
    if ds.probe_videos:
        pr = _probe(ds, vpath)
        if isinstance(pr, Exception):
            notes.append(f"video {rel} cannot be opened ({type(pr).__name__}: {pr}); {vk} not kept")
            return None
        height, width = pr["height"] or height, pr["width"] or width
        video_ts, frame_idx = _video_notes(vk, rel, pr, video_ts, frame_idx, vfps, from_ts, to_ts, ds.version, notes)
        if (shape[0], shape[1]) != (None, None) and (pr["height"], pr["width"]) != (shape[0], shape[1]):
            notes.append(f"{vk}: info.json declares {shape[0]}x{shape[1]}, the video is {pr['height']}x{pr['width']}")
    images = TimedImages(
        t_ns=t_ns.copy(),
        frames=[float(v) for v in video_ts],
        encoding=f"video:{vpath}",
        height=height,
        width=width,
        frame_indices=frame_idx,
    )
    return images, vpath


def embedded_images(ds: LeRobotFolder, table: pa.Table, t_ns: np.ndarray, notes: list[str]) -> dict[str, TimedImages]:
    """Image keys stored in the parquet rows (PNG / JPEG bytes)."""
    images: dict[str, TimedImages] = {}
    for ik in ds.image_keys:
        if ik not in table.column_names:
            notes.append(f"declared image key {ik} has no column in the data")
            continue
        frames = [c.get("bytes") if isinstance(c, dict) else c for c in table[ik].to_pylist()]
        if not all(isinstance(f, (bytes, bytearray)) for f in frames):
            notes.append(f"image column {ik} holds no embedded bytes (paths to image files); not kept")
            continue
        enc = "png" if frames and bytes(frames[0][:4]) == b"\x89PNG" else "jpeg"
        shape = ds.features[ik].get("shape") or [None, None]
        images[ik] = TimedImages(
            t_ns.copy(), [bytes(f) for f in frames], enc, shape[0], shape[1], np.arange(table.num_rows, dtype=np.int64)
        )
    return images


def _video_notes(vk, rel, pr, video_ts, frame_idx, vfps, from_ts, to_ts, version, notes):
    """Compare rows with the probed mp4; returns the (video times, frame numbers) to keep.

    When a v2 episode's mp4 has exactly one frame per row but the row timestamps are offset
    from the frames' times (the GR1 sample: rows at 0.05 s .. 20.80 s, frames at 0.00 s ..
    20.75 s), rows are paired with frames by index, and the offset is reported.
    """
    n = len(video_ts)
    if version == "v3.0":
        first = int(round(from_ts * vfps))
        last = int(round(to_ts * vfps)) if to_ts is not None else first + n
        if last > pr["n_frames"]:
            notes.append(f"{vk}: {rel} has {pr['n_frames']} frames, the episode needs frames {first}..{last - 1}")
        if to_ts is not None and last - first != n:
            notes.append(f"{vk}: episode spans {last - first} frames in {rel} for {n} rows")
        return video_ts, frame_idx
    if pr["n_frames"] != n:
        notes.append(f"{vk}: {rel} has {pr['n_frames']} frames for {n} rows")
    if pr["first_s"] is not None and n:
        offset = float(video_ts[0]) - pr["first_s"]
        if abs(offset) > 0.5 / vfps:
            past = video_ts[-1] > pr["last_s"] + 0.5 / vfps
            msg = (
                f"{vk}: row timestamps start at {video_ts[0]:.4f}s but the video's first frame is at "
                f"{pr['first_s']:.4f}s (offset {offset:+.4f}s = {offset * vfps:+.2f} frames); the last row "
                f"({video_ts[-1]:.4f}s) {'lies past' if past else 'is within'} the last frame ({pr['last_s']:.4f}s)"
            )
            if pr["n_frames"] == n:
                notes.append(msg + "; the video has one frame per row, so rows are paired with frames by index")
                frame_idx = np.arange(n, dtype=np.int64)
                video_ts = pr["first_s"] + frame_idx / vfps
            else:
                notes.append(msg)
    if frame_idx.size and frame_idx.max() >= pr["n_frames"]:
        notes.append(f"{vk}: {int((frame_idx >= pr['n_frames']).sum())} rows map past the video's last frame")
    return video_ts, frame_idx
