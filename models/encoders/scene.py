"""Colour keypoints: where each task colour lies in a frame, as a cached frame encoder.

The built-in tasks name their objects by colour ("the red cube", "the blue plate"), and both the
curation judge (``models.judge.evidence``) and the policy find them by hue (``color_mask``). This encoder turns a frame into,
for every colour of ``COLOR_HUES``, the centroid of its pixels in normalized image coordinates
and their share of the image (``(n_colours * 3,)``; a colour absent from the frame has a zero
share and its centroid at the image centre). Nothing is learned, and the output is the same
quantity on every camera; ``table_xy`` then casts a keypoint onto the table plane with the
episode's recorded calibration, which is where the policy reads object positions in the robot's
base frame.

It implements the ``Encoder`` protocol of ``models.encoders.frozen``, so frames are decoded once
and cached by content hash exactly as the image features are.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

import numpy as np

from sim_eval.rotations import quat_to_matrix

# Hue ranges (degrees) and minimum saturation / value of the colour words the instructions use.
COLOR_HUES: dict[str, tuple[tuple[float, float], ...]] = {
    "red": ((0.0, 15.0), (345.0, 360.0)),
    "yellow": ((40.0, 70.0),),
    "green": ((90.0, 160.0),),
    "blue": ((200.0, 270.0),),  # AV1 and the scene light shift the cubes' blue to 250-270
}
MIN_SATURATION = 0.55
MIN_VALUE = 0.25
# A robot is painted a task colour when its own model, rendered alone at its home configuration from its
# registry camera, shows that hue at half the saturation a task colour needs over at least this share of
# its silhouette: the model's colours are paler than the scene's lit and compressed frames (ur5's steel
# blue has saturation 0.44 in its model; 1.4-5 % of its recorded pixels cross 0.55). Measured at home:
# so101 yellow 0.95, ur5 blue 0.91, every other built-in robot and colour 0.000 (kinova blue 0.076 only
# at 0.35 of the saturation).
PAINTED_SATURATION = MIN_SATURATION / 2
PAINTED_MODEL_SHARE = 0.1
ROBOT_MARGIN_PX = 2  # the rendered robot is grown by this much (video compression smears its edge)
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


def color_mask(image: np.ndarray, color: str, min_saturation: float = MIN_SATURATION) -> np.ndarray:
    """Pixels of a saturated colour (bool HxW)."""
    rgb = np.asarray(image, np.float32) / 255.0
    mx, mn = rgb.max(-1), rgb.min(-1)
    delta = mx - mn
    sat = np.where(mx > 0, delta / np.maximum(mx, 1e-6), 0.0)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    d = np.maximum(delta, 1e-6)
    hue = np.where(mx == r, ((g - b) / d) % 6.0, np.where(mx == g, (b - r) / d + 2.0, (r - g) / d + 4.0)) * 60.0
    ok = (sat >= min_saturation) & (mx >= MIN_VALUE)
    in_hue = np.zeros_like(ok)
    for lo, hi in COLOR_HUES[color]:
        in_hue |= (hue >= lo) & (hue < hi)
    return ok & in_hue


def table_point(uv: np.ndarray, calibration: dict, height: float) -> np.ndarray | None:
    """The base-frame (x, y) where the pixel's ray meets the plane z = height; None if it never does."""
    K = np.asarray(calibration["K"], float)
    X = np.asarray(calibration["X_BC"], float)
    p, R = X[:3], quat_to_matrix(X[3:7])
    ray = R @ np.linalg.solve(K, np.array([uv[0], uv[1], 1.0]))
    if abs(ray[2]) < 1e-9:
        return None
    s = (height - p[2]) / ray[2]
    if s <= 0:
        return None
    return (p + s * ray)[:2]


COLOURS = tuple(COLOR_HUES)
KEYPOINT_DIM = 3  # u / width, v / height, pixel share
MIN_SHARE = 2e-4  # fewer pixels than this share of the frame: the colour is absent (noise, a glint)


class ColourKeypoints:
    """``(N, len(COLOURS) * 3)`` float32 colour keypoints of HxWx3 uint8 RGB frames."""

    batch_size = 256

    def __init__(self, colours: tuple[str, ...] = COLOURS):
        self.colours = tuple(colours)

    @property
    def name(self) -> str:
        return "colour-keypoints-v3"  # v3: the largest region of a hue, the robot's own paint left out

    @property
    def dim(self) -> int:
        return len(self.colours) * KEYPOINT_DIM

    def encode(self, frames: list[np.ndarray]) -> np.ndarray:
        out = np.zeros((len(frames), self.dim), np.float32)
        for i, f in enumerate(frames):
            f = np.asarray(f)
            if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
                raise ValueError(f"{self.name}: frame {i} must be HxWx3 uint8 RGB, got shape {f.shape} dtype {f.dtype}")
            h, w = f.shape[:2]
            for j, c in enumerate(self.colours):
                m = largest_region(color_mask(f, c))
                share = float(m.mean())
                if share < MIN_SHARE:
                    out[i, 3 * j : 3 * j + 2] = 0.5
                    continue
                v, u = np.nonzero(m)
                out[i, 3 * j : 3 * j + 3] = ((u.mean() + 0.5) / w, (v.mean() + 0.5) / h, share)
        return out


def largest_region(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected region of a bool mask (a tie: the first in raster order); the mask
    itself when it holds one region or none. A few stray pixels of a hue elsewhere (shading,
    compression) would pull a centroid of every pixel off the object."""
    if not mask.any():
        return mask
    from scipy import ndimage

    regions, count = ndimage.label(mask, structure=np.ones((3, 3), bool))
    if count < 2:
        return mask
    return regions == int(np.argmax(np.bincount(regions.ravel())[1:])) + 1


@functools.cache
def painted_colours(robot: str) -> tuple[str, ...]:
    """The task colours a registry robot's own model shows (``PAINTED_MODEL_SHARE`` of its silhouette at
    ``PAINTED_SATURATION``, rendered alone by Drake at home from its registry camera); () for a robot the
    registry does not know. A property of the body, known without any of its recordings."""
    from sim_eval.render import on_render_thread, robot_renderer
    from sim_eval.robots.descriptor import intrinsic_matrix, look_at
    from sim_eval.robots.registry import UnknownRobotError, get_spec

    try:
        cam = get_spec(robot).camera
    except UnknownRobotError:
        return ()
    X, K = look_at(np.array(cam.eye), np.array(cam.target)), intrinsic_matrix(cam)

    def draw() -> tuple[np.ndarray, np.ndarray]:
        r = robot_renderer(robot)
        rgb = r.color(r.robot.home, 1.0, X, cam.width, cam.height, K)
        return rgb, r.silhouette(r.robot.home, 1.0, X, cam.width, cam.height, K)

    rgb, m = on_render_thread(draw)
    n = int(m.sum())
    return tuple(
        c for c in COLOURS if n and (color_mask(rgb, c, PAINTED_SATURATION) & m).sum() >= PAINTED_MODEL_SHARE * n
    )


def without_robot(
    frames: list[np.ndarray], robot: str, q: np.ndarray, gripper: np.ndarray | None, calibration: dict | None
) -> list[np.ndarray]:
    """The frames with the robot's own paint left out: where Drake renders the robot at joint state
    ``q[i]`` (and gripper opening ``gripper[i]``, 0..1; None: open) from the recorded camera, grown by
    ``ROBOT_MARGIN_PX``, the pixels of a colour the robot is painted (``painted_colours``) are blacked out
    (black has no hue). A yellow so101 or a blue ur5 is then not taken for a yellow or blue object, and an
    object of another colour under the gripper stays in sight (v2 blacked out every robot pixel, and with
    it the object a gripper was about to take). For a robot painted no task colour, without a calibration,
    for a robot the registry does not know, or for a frame whose state cannot be rendered (not the arm's
    joints, or not finite): the frames as given, and nothing is rendered. The policy's training features
    and the deployed model both pass ``gripper`` None: the served row's gripper command is not the
    recorded opening.

    Measured on `small` by ``benchmarks/scene_keypoints.py`` (the object's table position against where
    it was, in the last frame and in the frame where the gripper closes on it): see docs/benchmarks.md."""
    if not calibration or not frames:
        return list(frames)
    paint = painted_colours(robot)
    if not paint:
        return list(frames)
    from scipy import ndimage

    from sim_eval.render import RenderError, robot_silhouette

    out = []
    for i, f in enumerate(frames):
        g = 1.0 if gripper is None or not np.isfinite(gripper[i]) else float(gripper[i])
        h, w = np.asarray(f).shape[:2]
        if (int(calibration["width"]), int(calibration["height"])) != (w, h):
            out.append(f)  # a frame of another size than the calibration's: nothing to align the render with
            continue
        try:
            m = robot_silhouette(robot, np.asarray(q[i], float), g, calibration["X_BC"], w, h, calibration["K"])
        except RenderError:  # a state that is not the robot's arm joints (or not finite): nothing to render
            out.append(f)
            continue
        m = ndimage.binary_dilation(m, iterations=ROBOT_MARGIN_PX)
        f = np.array(f, copy=True)
        for c in paint:
            f[m & color_mask(f, c)] = 0
        out.append(f)
    return out


def keypoint_uv(keypoints: np.ndarray, colour: str | None, width: int, height: int) -> np.ndarray | None:
    """The (u, v) pixel of one colour's keypoint, or None when the colour is absent or unnamed."""
    if colour is None or colour not in COLOURS:
        return None
    j = COLOURS.index(colour)
    u, v, share = keypoints[3 * j : 3 * j + 3]
    if share < MIN_SHARE:
        return None
    return np.array([u * width, v * height])


def table_xy(keypoints: np.ndarray, colour: str | None, calibration: dict | None, height: float) -> np.ndarray | None:
    """Base-frame (x, y) of a colour's keypoint on the plane z = ``height``; None without it or a calibration."""
    if not calibration:
        return None
    uv = keypoint_uv(keypoints, colour, int(calibration["width"]), int(calibration["height"]))
    return None if uv is None else table_point(uv, calibration, height)
