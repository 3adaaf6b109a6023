"""Format-neutral episodes: what every reader produces and the sync / quality stages consume."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CAMERA_CONVENTION = "drake camera: +z forward, +x right, +y down"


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
    """One episode as read from a source file, before sync and quality checks.

    ``calibration`` maps a camera name (the key of ``images``) to a JSON-able record::

        {"width": 128, "height": 96,
         "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],     # pinhole intrinsics, pixels
         "X_BC": [x, y, z, qw, qx, qy, qz] | None,        # camera pose in the robot base frame
         "convention": CAMERA_CONVENTION,                  # camera axes: +z forward, +x right, +y down
         "source": "recording" | "camera_info",           # where the intrinsics come from
         "X_BC_source": "recording" | "mapping" | "tf:<topic>" | None}

    ``X_BC`` takes a point from camera to base coordinates (p_B = X_BC p_C); it is the same
    list as ``sim_eval.robots.descriptor.pose_to_list`` writes and the own schema's
    ``/camera/calibration`` carries. It is what the source records, which may be wrong
    (miscalibration): never a ground truth.
    """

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
    calibration: dict[str, dict] = field(default_factory=dict)  # camera name -> recorded calibration (above)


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
    # Dataset-level lines worth reporting that belong to no one episode (e.g. a LeRobot info.json
    # declaring a video key without files); ingest copies them into its report with the source.
    notes: list[str] = field(default_factory=list)

    def extend(self, other: ReadResult) -> None:
        self.episodes.extend(other.episodes)
        self.problems.extend(other.problems)
        self.notes.extend(other.notes)


def calibration_record(
    width: int, height: int, K, X_BC, source: str, X_BC_source: str | None, convention: str = CAMERA_CONVENTION
) -> dict:
    """A ``RawEpisode.calibration`` entry; ValueError naming the bad part (size, K, X_BC)."""
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise ValueError(f"image size {width}x{height} is not positive")
    k = np.asarray(K, dtype=float)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"K must be a 3x3 matrix with positive fx, fy, got {np.asarray(K).tolist()!r}")
    pose = None
    if X_BC is not None:
        p = np.asarray(X_BC, dtype=float).ravel()
        if p.shape != (7,) or not np.all(np.isfinite(p)) or np.linalg.norm(p[3:]) < 1e-9:
            raise ValueError(f"X_BC must be [x, y, z, qw, qx, qy, qz] with a nonzero quaternion, got {X_BC!r}")
        pose = [round(float(v), 7) for v in p]
    return {
        "width": width,
        "height": height,
        "K": [[round(float(v), 6) for v in row] for row in k],
        "X_BC": pose,
        "convention": convention,
        "source": source,
        "X_BC_source": X_BC_source if pose is not None else None,
    }
