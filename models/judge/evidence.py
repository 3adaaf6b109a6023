"""What the embedded judge sees in a request: object-centric evidence grounded by the instruction.

A frozen global image feature cannot tell a finished task from a missed grasp (a 4 px cube moves
or does not; the rest of the picture is the same). This module reads the request the way a
person would:

* the instruction names the object by colour ("the red cube"), the placement disk ("the yellow
  plate") and a direction ("to the left", "backward", "toward the robot");
* the named object is found by colour in the first and the last frame, and its image position
  is cast onto the table plane through the calibration the recording claims (in the request's
  context), so its motion is in metres in the robot's base frame;
* the motion is compared with what the instruction asks: along the named direction (or toward
  the plate), sideways, and the distance left to the plate;
* the last frames are compared with each other: a robot that stopped mid-task leaves them equal.

``evidence(request)`` returns a fixed-length vector with names (``EVIDENCE_NAMES``); the judge's
learned heads decide from it. Nothing here reads labels.
"""

from __future__ import annotations

import numpy as np

from assets.curation.backend import JudgeRequest
from models.encoders.scene import (
    OBJECT_HEIGHT_M,
    PLATE_HEIGHT_M,
    ROBOT_MARGIN_PX,
    color_mask,
    ground_instruction,
    largest_region,
    table_point,
)

MISSING = -1.0  # value of a distance feature that cannot be measured

EVIDENCE_NAMES = (
    "object_seen_first",
    "object_seen_last",
    "object_moved_m",
    "moved_along_m",
    "moved_sideways_m",
    "plate_distance_m",
    "has_plate",
    "tail_change",
    "half_to_end_change",
    "object_area_ratio",
)


def blob_center(
    image: np.ndarray, color: str | None, exclude: np.ndarray | None = None
) -> tuple[np.ndarray | None, int]:
    """(u, v) centroid of the largest connected region of the colour's pixels outside ``exclude``
    (e.g. the robot) and its pixel count; (None, 0) when absent. Only the largest region counts: a few
    stray pixels of the same hue elsewhere (shading on the robot, compression) would pull a centroid
    of all of them off the object."""
    if color is None:
        return None, 0
    m = color_mask(image, color)
    if exclude is not None:
        m &= ~exclude
    if not m.any():
        return None, 0
    m = largest_region(m)
    v, u = np.nonzero(m)
    return np.array([u.mean() + 0.5, v.mean() + 0.5]), int(m.sum())


def split_tiles(request: JudgeRequest) -> list[np.ndarray]:
    """The frames of a request in time order: the stream images, or the tiles cut from the grid."""
    if request.layout != "tile":
        return list(request.images)
    rows, cols = request.context["grid"]
    h, w = request.context["frame_size"]
    grid = request.images[0]
    n = int(request.context["n_frames"])
    return [grid[(i // cols) * h : (i // cols + 1) * h, (i % cols) * w : (i % cols + 1) * w] for i in range(n)]


def _change(a: np.ndarray, b: np.ndarray) -> float:
    """Share of pixels that differ clearly between two frames (robust to video compression)."""
    d = np.abs(a.astype(np.int16) - b.astype(np.int16)).max(-1)
    return float((d > 24).mean())


# A robot counts as painted a colour when, in the median sampled frame, at least this share of its
# rendered silhouette has that colour in the recording. Measured on `small` (per episode, median over
# 6 frames): so101 is 14-84 % yellow, ur5 1.4-5 % blue; no other robot and colour exceeds 0.6 %.
PAINTED_SHARE = 0.01


def robot_pixels(request: JudgeRequest, i: int) -> np.ndarray | None:
    """Where the robot is in frame ``i``: Drake renders it at the recorded joint state from the
    recorded camera pose; None without joints or calibration in the context."""
    ctx = request.context
    calib, joints, robot = ctx.get("calibration"), ctx.get("joints"), ctx.get("robot")
    if not calib or not joints or not robot:
        return None
    from sim_eval.render import robot_silhouette

    grip = (ctx.get("gripper") or [0.0] * len(joints))[i]
    return robot_silhouette(
        robot, np.asarray(joints[i]), float(grip), calib["X_BC"], calib["width"], calib["height"], calib["K"]
    )


def robot_mask(request: JudgeRequest, i: int) -> np.ndarray | None:
    """``robot_pixels`` grown by ``ROBOT_MARGIN_PX`` (video compression smears the robot's edge)."""
    m = robot_pixels(request, i)
    if m is None:
        return None
    from scipy import ndimage

    return ndimage.binary_dilation(m, iterations=ROBOT_MARGIN_PX)


def painted(frames: list[np.ndarray], robots: list[np.ndarray | None], color: str | None) -> bool:
    """Whether the robot itself shows ``color``: the median over the frames with a rendered robot of
    the share of its pixels that have the colour is at least ``PAINTED_SHARE``. Only then are the
    robot's pixels left out of the colour search; otherwise a gripper just above the cube would hide it."""
    if color is None:
        return False
    shares = [
        float((color_mask(f, color) & m).sum()) / max(int(m.sum()), 1) for f, m in zip(frames, robots) if m is not None
    ]
    return bool(shares) and float(np.median(shares)) >= PAINTED_SHARE


def _before_end(request: JudgeRequest, n: int, fraction: float) -> int:
    """The earlier frame closest to ``fraction`` of the episode (by the sampled ticks in the
    context), so the motion cues compare the same stretch of time whatever the frame count."""
    if n < 2:
        return 0
    ticks = np.asarray(request.context.get("ticks") or range(n), float)[:n]
    rel = (ticks - ticks[0]) / max(ticks[-1] - ticks[0], 1.0)
    return int(np.argmin(np.abs(rel[:-1] - fraction)))


def evidence(request: JudgeRequest) -> np.ndarray:
    """The evidence vector (``EVIDENCE_NAMES``) of one request."""
    frames = split_tiles(request)
    g = ground_instruction(request.instruction)
    calib = request.context.get("calibration")
    first, last = frames[0], frames[-1]
    from scipy import ndimage

    robots = [robot_pixels(request, i) for i in range(len(frames))]

    def exclude(color: str | None, i: int) -> np.ndarray | None:
        m = robots[i]
        if m is None or not painted(frames, robots, color):
            return None
        return ndimage.binary_dilation(m, iterations=ROBOT_MARGIN_PX)

    c0, a0 = blob_center(first, g.object_color, exclude(g.object_color, 0))
    c1, a1 = blob_center(last, g.object_color, exclude(g.object_color, -1))
    moved = along = sideways = plate = MISSING
    p0 = table_point(c0, calib, OBJECT_HEIGHT_M) if c0 is not None and calib else None
    p1 = table_point(c1, calib, OBJECT_HEIGHT_M) if c1 is not None and calib else None
    if p0 is not None and p1 is not None:
        d = p1 - p0
        moved = float(np.linalg.norm(d))
        want = g.direction
        plate_uv, _ = blob_center(first, g.plate_color, exclude(g.plate_color, 0))
        plate_xy = table_point(plate_uv, calib, PLATE_HEIGHT_M) if plate_uv is not None else None
        if plate_xy is not None:
            want = plate_xy - p0
            end_plate_uv, _ = blob_center(last, g.plate_color, exclude(g.plate_color, -1))
            end_plate = table_point(end_plate_uv, calib, PLATE_HEIGHT_M) if end_plate_uv is not None else plate_xy
            plate = float(np.linalg.norm(p1 - (end_plate if end_plate is not None else plate_xy)))
        elif g.toward_base:
            want = -p0
        if want is not None and np.linalg.norm(want) > 1e-9:
            u = want / np.linalg.norm(want)
            along = float(d @ u)
            sideways = float(abs(d[0] * u[1] - d[1] * u[0]))
    late, mid = (frames[_before_end(request, len(frames), f)] for f in (0.8, 0.5))
    return np.array(
        [
            float(c0 is not None),
            float(c1 is not None),
            moved,
            along,
            sideways,
            plate,
            float(g.plate_color is not None),
            _change(late, last) if len(frames) > 1 else 0.0,
            _change(mid, last),
            (a1 / a0) if a0 else 0.0,
        ]
    )
