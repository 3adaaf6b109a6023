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

import re
from dataclasses import dataclass

import numpy as np

from assets.curation.backend import JudgeRequest

# Hue ranges (degrees) and minimum saturation / value of the colour words the instructions use.
COLOR_HUES: dict[str, tuple[tuple[float, float], ...]] = {
    "red": ((0.0, 15.0), (345.0, 360.0)),
    "yellow": ((40.0, 70.0),),
    "green": ((90.0, 160.0),),
    "blue": ((200.0, 250.0),),
}
MIN_SATURATION = 0.55
MIN_VALUE = 0.25
# Unit directions in the robot base frame (x forward, y left) of the direction words.
DIRECTION_WORDS: dict[str, tuple[float, float]] = {
    "left": (0.0, 1.0),
    "right": (0.0, -1.0),
    "forward": (1.0, 0.0),
    "front": (1.0, 0.0),
    "backward": (-1.0, 0.0),
    "back": (-1.0, 0.0),
}
TOWARD_BASE = re.compile(r"\b(toward the robot|toward the base|closer)\b")
OBJECT_HEIGHT_M = 0.02  # the cube's centre above the table
PLATE_HEIGHT_M = 0.002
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


@dataclass(frozen=True)
class Grounding:
    """The instruction's object colour, plate colour and direction (base frame), where named."""

    object_color: str | None
    plate_color: str | None
    direction: np.ndarray | None  # unit (2,), None where the instruction names none
    toward_base: bool


TASK_KINDS = ("tool", "place", "pull", "push", "move")


def task_kind(text: str) -> str:
    """What kind of motion an instruction asks for, from its verbs: tool (a stick), place (onto a
    plate), pull, push, or move (pick up and put down elsewhere)."""
    t = text.lower()
    if re.search(r"\b(stick|tool)\b", t):
        return "tool"
    if re.search(r"\b(plate|disk|disc|bowl)\b", t):
        return "place"
    if re.search(r"\b(pull|drag|closer)\b", t):
        return "pull"
    if re.search(r"\b(push|slide|nudge|shove|sweep)\b", t):
        return "push"
    return "move"


def ground_instruction(text: str) -> Grounding:
    t = text.lower()
    colors = "|".join(COLOR_HUES)
    obj = re.search(rf"\b({colors})\s+(?:cube|block|object|box)\b", t)
    plate = re.search(rf"\b({colors})\s+(?:plate|disk|disc|target|bowl)\b", t)
    direction = None
    if not TOWARD_BASE.search(t):
        for word, vec in DIRECTION_WORDS.items():
            if re.search(rf"\b{word}\b", t):
                direction = np.asarray(vec, float)
                break
    return Grounding(
        obj.group(1) if obj else None, plate.group(1) if plate else None, direction, bool(TOWARD_BASE.search(t))
    )


def color_mask(image: np.ndarray, color: str) -> np.ndarray:
    """Pixels of a saturated colour (bool HxW)."""
    rgb = np.asarray(image, np.float32) / 255.0
    mx, mn = rgb.max(-1), rgb.min(-1)
    delta = mx - mn
    sat = np.where(mx > 0, delta / np.maximum(mx, 1e-6), 0.0)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    d = np.maximum(delta, 1e-6)
    hue = np.where(mx == r, ((g - b) / d) % 6.0, np.where(mx == g, (b - r) / d + 2.0, (r - g) / d + 4.0)) * 60.0
    ok = (sat >= MIN_SATURATION) & (mx >= MIN_VALUE)
    in_hue = np.zeros_like(ok)
    for lo, hi in COLOR_HUES[color]:
        in_hue |= (hue >= lo) & (hue < hi)
    return ok & in_hue


def blob_center(
    image: np.ndarray, color: str | None, exclude: np.ndarray | None = None
) -> tuple[np.ndarray | None, int]:
    """(u, v) centroid of the colour's pixels outside ``exclude`` (e.g. the robot) and their count;
    (None, 0) when absent."""
    if color is None:
        return None, 0
    m = color_mask(image, color)
    if exclude is not None:
        m &= ~exclude
    n = int(m.sum())
    if n == 0:
        return None, 0
    v, u = np.nonzero(m)
    return np.array([u.mean() + 0.5, v.mean() + 0.5]), n


def table_point(uv: np.ndarray, calibration: dict, height: float) -> np.ndarray | None:
    """The base-frame (x, y) where the pixel's ray meets the plane z = height; None if it never does."""
    K = np.asarray(calibration["K"], float)
    X = np.asarray(calibration["X_BC"], float)
    p, q = X[:3], X[3:7]
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    ray = R @ np.linalg.solve(K, np.array([uv[0], uv[1], 1.0]))
    if abs(ray[2]) < 1e-9:
        return None
    s = (height - p[2]) / ray[2]
    if s <= 0:
        return None
    return (p + s * ray)[:2]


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


ROBOT_MARGIN_PX = 2  # the rendered robot is grown by this much before its pixels are left out


def robot_mask(request: JudgeRequest, i: int) -> np.ndarray | None:
    """Where the robot is in frame ``i``: Drake renders it at the recorded joint state from the
    recorded camera pose (grown by ``ROBOT_MARGIN_PX``); None without joints or calibration in the
    context. A robot painted the instructed object's colour is then not taken for the object."""
    ctx = request.context
    calib, joints, robot = ctx.get("calibration"), ctx.get("joints"), ctx.get("robot")
    if not calib or not joints or not robot:
        return None
    from scipy import ndimage

    from sim_eval.render import robot_silhouette

    grip = (ctx.get("gripper") or [0.0] * len(joints))[i]
    m = robot_silhouette(
        robot, np.asarray(joints[i]), float(grip), calib["X_BC"], calib["width"], calib["height"], calib["K"]
    )
    return ndimage.binary_dilation(m, iterations=ROBOT_MARGIN_PX)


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
    c0, a0 = blob_center(first, g.object_color, robot_mask(request, 0))
    c1, a1 = blob_center(last, g.object_color, robot_mask(request, len(frames) - 1))
    moved = along = sideways = plate = MISSING
    p0 = table_point(c0, calib, OBJECT_HEIGHT_M) if c0 is not None and calib else None
    p1 = table_point(c1, calib, OBJECT_HEIGHT_M) if c1 is not None and calib else None
    if p0 is not None and p1 is not None:
        d = p1 - p0
        moved = float(np.linalg.norm(d))
        want = g.direction
        plate_uv, _ = blob_center(first, g.plate_color)
        plate_xy = table_point(plate_uv, calib, PLATE_HEIGHT_M) if plate_uv is not None else None
        if plate_xy is not None:
            want = plate_xy - p0
            end_plate_uv, _ = blob_center(last, g.plate_color)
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
