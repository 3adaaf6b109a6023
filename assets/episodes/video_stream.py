"""One camera's video in LeRobot v3.0 layout, encoded as one continuous stream per file.

LeRobot's own writer encodes each episode into its own mp4 and then remuxes it onto the end
of the current file; with episodes of 30-100 frames, starting an encoder per episode costs
as much as the encode itself. Here one encoder stays open per file and episodes follow each
other in it; each episode starts on a forced keyframe, so the file decodes exactly like a
concatenation of per-episode videos, and an episode spans ``[from_timestamp, to_timestamp)``
in it as LeRobot expects. A new file (next chunk/file index) starts at an episode boundary
once the current one has reached ``max_mb``.

Frames are handed to the encoder from the caller's thread: SVT-AV1 encodes on threads of its
own, and a separate feeding thread measured slower (GIL hand-offs) on two cores.

Codec settings are LeRobot's (``rgb_encoder_defaults()``: libsvtav1, yuv420p, g=2, crf=30).
"""

from __future__ import annotations

import contextlib
from fractions import Fraction
from pathlib import Path

import numpy as np


class VideoStreamWriter:
    def __init__(
        self,
        root: Path,
        path_template: str,
        video_key: str,
        fps: int,
        width: int,
        height: int,
        encoder=None,
        chunks_size: int = 1000,
        max_mb: float = 200.0,
        encoder_threads: int | None = None,
    ):
        from lerobot.configs.video import rgb_encoder_defaults

        self.root, self.template, self.key = Path(root), path_template, video_key
        self.fps, self.width, self.height = int(fps), int(width), int(height)
        self.encoder = encoder or rgb_encoder_defaults()
        self.options = self.encoder.get_codec_options(encoder_threads, as_strings=True)
        self.chunks_size, self.max_bytes = chunks_size, max_mb * 1024 * 1024
        self.chunk, self.file = 0, 0
        self._container = None
        self._stream = None
        self._frames = 0  # frames in the current file
        self._bytes = 0
        self._episode_start = True
        self.files: list[Path] = []

    def path(self) -> Path:
        return self.root / self.template.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)

    def _open(self) -> None:
        import av

        p = self.path()
        p.parent.mkdir(parents=True, exist_ok=True)
        self._container = av.open(str(p), "w")
        self._stream = self._container.add_stream(self.encoder.vcodec, self.fps, options=self.options)
        self._stream.pix_fmt = self.encoder.pix_fmt
        self._stream.width, self._stream.height = self.width, self.height
        self._stream.codec_context.time_base = Fraction(1, self.fps)
        self._frames, self._bytes = 0, 0
        self.files.append(p)

    def _mux(self, packets) -> None:
        for pkt in packets:
            self._bytes += pkt.size
            self._container.mux(pkt)

    def _close_file(self) -> None:
        if self._container is None:
            return
        self._mux(self._stream.encode())
        self._container.close()
        self._container = self._stream = None

    def start_episode(self) -> dict:
        """Open (or roll over to) the file the next episode goes in; returns its chunk/file index and
        the episode's start time in it."""
        from lerobot.datasets.utils import update_chunk_file_indices

        if self._container is not None and self._bytes >= self.max_bytes:
            self._close_file()
            self.chunk, self.file = update_chunk_file_indices(self.chunk, self.file, self.chunks_size)
        if self._container is None:
            self._open()
        self._episode_start = True
        return {
            f"videos/{self.key}/chunk_index": self.chunk,
            f"videos/{self.key}/file_index": self.file,
            f"videos/{self.key}/from_timestamp": self._frames / self.fps,
        }

    def write(self, frame: np.ndarray) -> None:
        """Encode one HWC uint8 RGB frame."""
        import av

        if frame.shape != (self.height, self.width, 3):
            raise ValueError(f"{self.key}: frame of shape {frame.shape}, expected ({self.height}, {self.width}, 3)")
        vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
        vf.pts, vf.time_base = self._frames, Fraction(1, self.fps)
        if self._episode_start:  # an episode starts on a keyframe, as a separate file would
            vf.pict_type = av.video.frame.PictureType.I
            self._episode_start = False
        self._mux(self._stream.encode(vf))
        self._frames += 1

    def end_episode(self) -> dict:
        return {f"videos/{self.key}/to_timestamp": self._frames / self.fps}

    def close(self) -> list[Path]:
        self._close_file()
        return self.files

    def abort(self) -> None:
        if self._container is not None:
            with contextlib.suppress(Exception):  # the folder is being thrown away
                self._stream.encode()  # end the stream, or SVT-AV1 complains on teardown
            with contextlib.suppress(Exception):
                self._container.close()
            self._container = self._stream = None
