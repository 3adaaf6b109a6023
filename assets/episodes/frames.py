"""Decode an episode's camera frames (JPEG/PNG bytes, raw RGB, or spans of an mp4) and map them to
control ticks.

A bad frame raises ``FrameDecodeError`` naming the source and the frame, before anything of its
episode is written, so ingest quarantines just that episode.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from assets.core.image_codec import decode_rgb
from assets.core.types import TimedImages
from assets.episodes.sync import SyncedEpisode


class FrameDecodeError(ValueError):
    """A camera frame could not be decoded; names the source and frame."""


SPARSE_SPAN = 4  # span / frames wanted above which each frame is reached by its own seek


def decode_video_frames(path: Path, frame_indices, sparse: bool | None = None) -> list[np.ndarray]:
    """Frames ``frame_indices`` (numbered from the video's first frame; all if None) of an mp4.

    Dense requests decode only the span they cover (seek to the keyframe before the first, stop
    after the last). Sparse ones (the span is over ``SPARSE_SPAN`` times the frames wanted, or
    ``sparse=True``), such as a judge's few frames of a long episode, seek to each frame's own
    keyframe: the cost follows the frames wanted, not the episode's length. An episode inside a
    LeRobot v3 file that holds many costs its own frames, not the file."""
    import av

    got: dict[int, np.ndarray] = {}
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if frame_indices is None:
                return [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
            idx = np.asarray(frame_indices, dtype=int)
            if idx.size == 0:
                return []
            wanted = sorted(set(idx.tolist()))
            fps = float(stream.average_rate or stream.guessed_rate or 0)
            t0 = float(stream.start_time * stream.time_base) if stream.start_time is not None else 0.0
            if sparse is None:
                sparse = wanted[-1] - wanted[0] + 1 > SPARSE_SPAN * len(wanted)
            runs = [[k] for k in wanted] if sparse and fps > 0 else [wanted]
            for run in runs:
                _decode_run(container, stream, fps, t0, run, got)
    except (av.error.FFmpegError, OSError, IndexError) as exc:
        raise FrameDecodeError(f"{path}: cannot decode video ({exc})") from exc
    missing = sorted(set(idx.tolist()) - set(got))
    if missing:
        raise FrameDecodeError(
            f"{path}: needs frame {missing[0]}, the video has none such ({len(missing)} of {len(set(idx.tolist()))} frames missing)"
        )
    return [got[int(i)] for i in idx]


def _decode_run(container, stream, fps: float, t0: float, run: list[int], got: dict[int, np.ndarray]) -> None:
    """Decode the span of ``run`` (sorted frame numbers) into ``got``: seek to the keyframe before
    its first frame, stop after its last."""
    lo, hi, wanted = run[0], run[-1], set(run)
    seek = fps > 0 and lo > 0
    if seek:
        container.seek(int((t0 + lo / fps) / stream.time_base), stream=stream, backward=True)
    elif fps > 0:
        container.seek(0, stream=stream)
    for n, f in enumerate(container.decode(stream)):
        k = int(round((f.time - t0) * fps)) if fps > 0 and f.time is not None else n
        if k > hi:
            break
        if k in wanted:
            got[k] = f.to_ndarray(format="rgb24")


def decode_frames(images: TimedImages, source: str) -> list[np.ndarray]:
    """One camera's frames as HWC uint8 RGB arrays."""
    from PIL import UnidentifiedImageError

    if images.encoding in ("jpeg", "png"):
        out = []
        for i, data in enumerate(images.frames):
            try:
                out.append(decode_rgb(data))
            except (UnidentifiedImageError, OSError) as exc:
                raise FrameDecodeError(
                    f"{source}: camera frame {i} is not a decodable {images.encoding} ({exc})"
                ) from exc
        return out
    if images.encoding == "rgb8":
        return [np.asarray(f, dtype=np.uint8) for f in images.frames]
    if images.encoding.startswith("video:"):
        return decode_video_frames(Path(images.encoding[len("video:") :]), images.frame_indices)
    raise FrameDecodeError(f"{source}: unknown image encoding '{images.encoding}'")


def decode_episode_frames(ep: SyncedEpisode) -> dict[str, list[np.ndarray]]:
    """Every camera's frames of an episode as HWC uint8 RGB arrays; FrameDecodeError names a bad one."""
    return {cam: decode_frames(ep.raw.images[cam], str(ep.raw.source)) for cam in ep.image_index}


def tick_frames(index: np.ndarray) -> np.ndarray | None:
    """Which decoded frame each control tick shows: the latest valid one, and before the first
    valid frame the first one (those ticks are masked invalid). None if the camera has none."""
    index = np.asarray(index, dtype=int)
    valid = index >= 0
    if not valid.any():
        return None
    pos = np.where(valid, np.arange(index.size), -1)
    pos = np.maximum.accumulate(pos)
    pos[pos < 0] = int(np.argmax(valid))
    return index[pos]
