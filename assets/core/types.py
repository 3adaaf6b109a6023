"""Format-neutral episodes: what every reader produces and the sync / quality stages consume."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class TimedArray:
    """A numeric stream: one row per sample, timestamps in nanoseconds (sorted)."""

    t_ns: np.ndarray  # (N,) int64
    values: np.ndarray  # (N, D) float64; NaN where a value is missing
    names: list[str] | None = None  # per-column names where the source has them


@dataclass
class TimedImages:
    """A camera stream: timestamps plus encoded frames (JPEG/PNG bytes) or decoded arrays."""

    t_ns: np.ndarray  # (N,) int64
    frames: list  # bytes (encoded) or np.ndarray (H, W, 3) uint8
    encoding: str  # "jpeg" | "png" | "rgb8" (arrays) | "video:<path>" (frames decoded on demand)
    height: int | None = None
    width: int | None = None
    frame_indices: np.ndarray | None = None  # index of each frame in the camera's own sequence


@dataclass
class RawEpisode:
    """One episode as read from a source file, before sync and quality checks."""

    source: Path  # the file (or dataset folder) it came from
    source_sha256: str
    episode_key: str  # unique within the source, e.g. "episode_000003"
    robot: str | None  # registry name or the source's robot type
    control_rate_hz: float | None
    instruction: str
    state: TimedArray | None  # joint positions (or the source's state vector)
    action: TimedArray | None
    images: dict[str, TimedImages] = field(default_factory=dict)  # camera name -> frames
    extras: dict[str, TimedArray] = field(default_factory=dict)  # ee_pose, gripper, reward, ...
    declared: dict = field(default_factory=dict)  # counts the metadata promises (n_ticks, n_frames, ...)
    embodiment: dict | None = None  # descriptor JSON where the source carries one
    labels: dict | None = None  # ground truth where the source has it; never a model input
    action_convention: str | None = None  # "joint_position" | "ee_delta" | None (unknown)
    problems: list[str] = field(default_factory=list)  # non-fatal reader notes (reported, not invented)


@dataclass
class SourceProblem:
    """A file or episode a reader could not turn into a RawEpisode, and why."""

    source: Path
    episode_key: str | None
    reason: str  # short machine-readable kind, e.g. "truncated_mcap", "bad_crc"
    detail: str  # human-readable message naming the file and the problem


@dataclass
class ReadResult:
    episodes: list[RawEpisode] = field(default_factory=list)
    problems: list[SourceProblem] = field(default_factory=list)

    def extend(self, other: ReadResult) -> None:
        self.episodes.extend(other.episodes)
        self.problems.extend(other.problems)
