"""The calibration residual: does the robot drawn from the recorded calibration sit on the robot in the frames?

For each sampled frame, the robot alone is rendered (``sim_eval.render``) at the recorded joint
state from the RECORDED camera (``Calibration``: K and X_BC); the outline of that silhouette is
compared with the frame's edges. With a right calibration the outline lies on edges of the
frame (the robot against its background), within a pixel; a camera pose a few degrees or
centimetres off moves the outline off them by several pixels.

Per frame: Canny edges of each RGB channel (after a 3x3 Gaussian blur, which also evens out
video compression) and their distance transform, read at the silhouette's outline pixels. The
frame's value is the share of outline pixels farther than ``OFF_EDGE_PX`` from any edge (0: the
whole outline lies on edges; 1: none of it does). Outline pixels on the image border (where
the image cuts the robot) are left out; frames where the robot covers fewer than
``MIN_SILHOUETTE_PX`` pixels are skipped. The score is the median over the frames: higher =
more likely miscalibrated. The mean outline-to-edge distance (each capped at ``CAP_PX``) and the
image shift that would fit the outline best go into the detail.

Why the share and not the mean distance: on the ``small`` profile (benchmarks/calibration_residual.py,
6 AV1 frames per episode) both separate the classes, but a right calibration leaves a floor of
~0.6 px mean distance (an outline pixel sits next to, not on, its edge pixel) that a small
miscalibration barely clears (correct <= 0.77 px, miscalibrated >= 0.94 px), while the share
off the edges is ~0 for a right calibration (<= 0.024) and >= 0.085 for a wrong one.

It needs only what a real recording has: frames, joint states (and gripper), the recorded
calibration and the robot model; no object poses, no table model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from assets.curation.overlay import Calibration

CANNY_LOW, CANNY_HIGH = 50, 100
OFF_EDGE_PX = 2.5  # an outline pixel farther than this from every edge is off (distances are sqrt(integers))
CAP_PX = 10.0
MIN_SILHOUETTE_PX = 30
MIN_OUTLINE_PX = 12
SHIFT_SEARCH_PX = 6  # for the detail: the image shift that would fit the outline best


@dataclass
class Residual:
    """``score``: median over frames of the share of the outline off the frame's edges, in [0, 1]
    (NaN when no frame shows the robot); ``per_frame``: that share per input frame (NaN where
    skipped); ``detail``: what a reviewer reads."""

    score: float
    per_frame: list[float] = field(default_factory=list)
    detail: str = ""
    mean_distance_px: float = float("nan")  # median over frames of the mean capped outline-to-edge distance
    best_shift_px: tuple[float, float] | None = None  # median (du, dv) that would fit the outline best


@dataclass
class FrameFit:
    """How one frame's edges fit the silhouette outline (``off_edge`` NaN: too little robot to judge)."""

    off_edge: float  # share of outline pixels farther than OFF_EDGE_PX from every edge
    mean_distance_px: float  # mean outline-to-edge distance, each capped at CAP_PX
    best_shift: tuple[int, int] | None  # (du, dv) within ±SHIFT_SEARCH_PX minimising the mean distance


def frame_edges(frame: np.ndarray) -> np.ndarray:
    """(H, W) bool: Canny edges of any RGB channel of a 3x3-blurred uint8 frame."""
    import cv2

    img = np.ascontiguousarray(np.asarray(frame, dtype=np.uint8))
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    blur = cv2.GaussianBlur(img[:, :, :3], (3, 3), 0)
    edges = np.zeros(img.shape[:2], dtype=bool)
    for c in range(3):
        edges |= cv2.Canny(np.ascontiguousarray(blur[:, :, c]), CANNY_LOW, CANNY_HIGH) > 0
    return edges


def outline(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: mask pixels with a non-mask 8-neighbour, without the image border."""
    from scipy import ndimage

    mask = np.asarray(mask, dtype=bool)
    inner = ndimage.binary_erosion(mask, structure=np.ones((3, 3), bool), border_value=1)
    out = mask & ~inner
    out[0, :] = out[-1, :] = out[:, 0] = out[:, -1] = False
    return out


def frame_fit(silhouette: np.ndarray, frame: np.ndarray) -> FrameFit:
    """Compare a rendered silhouette (H, W bool) with a frame's edges (``FrameFit``)."""
    from scipy import ndimage

    if silhouette.shape != frame.shape[:2]:
        raise ValueError(f"silhouette {silhouette.shape} and frame {frame.shape[:2]} differ in size")
    rim = outline(silhouette)
    if silhouette.sum() < MIN_SILHOUETTE_PX or rim.sum() < MIN_OUTLINE_PX:
        return FrameFit(float("nan"), float("nan"), None)
    dt = ndimage.distance_transform_edt(~frame_edges(frame))
    ys, xs = np.nonzero(rim)
    at_rim = dt[ys, xs]
    capped = np.minimum(dt, CAP_PX)
    mean0 = float(np.minimum(at_rim, CAP_PX).mean())
    h, w = dt.shape
    best, best_shift = mean0, (0, 0)
    for dv in range(-SHIFT_SEARCH_PX, SHIFT_SEARCH_PX + 1):
        for du in range(-SHIFT_SEARCH_PX, SHIFT_SEARCH_PX + 1):
            yy, xx = ys + dv, xs + du
            ok = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
            if ok.sum() < 0.7 * ys.size:
                continue
            d = float(capped[yy[ok], xx[ok]].mean())
            if d < best - 1e-9:
                best, best_shift = d, (du, dv)
    return FrameFit(float((at_rim > OFF_EDGE_PX).mean()), mean0, best_shift)


def calibration_residual(
    robot: str, frames: list[np.ndarray], q: np.ndarray, gripper: np.ndarray, calib: Calibration
) -> Residual:
    """The calibration residual of one episode's sampled frames (module docstring).

    Args:
        robot: registry robot name (its Drake model renders the silhouette).
        frames: n RGB uint8 frames (H, W, 3); frames of another size than the calibration's use
            its intrinsics scaled to them.
        q: (n, dof) recorded arm joint positions at the frames; a row with NaN skips its frame.
        gripper: (n,) recorded gripper opening in [0, 1] (NaN: open).
        calib: the RECORDED calibration.
    """
    from sim_eval.render import robot_silhouette

    q = np.atleast_2d(np.asarray(q, dtype=float))
    gripper = np.asarray(gripper, dtype=float).reshape(-1)
    if not (len(frames) == q.shape[0] == gripper.size):
        raise ValueError(f"{len(frames)} frames, {q.shape[0]} joint states and {gripper.size} gripper values differ")
    fits: list[FrameFit] = []
    skipped = {"no joint state": 0, "robot not in view": 0}
    for frame, q_i, g_i in zip(frames, q, gripper):
        frame = np.asarray(frame)
        if not np.all(np.isfinite(q_i)):
            fits.append(FrameFit(float("nan"), float("nan"), None))
            skipped["no joint state"] += 1
            continue
        same_size = (frame.shape[1], frame.shape[0]) == (calib.width, calib.height)
        cam = calib if same_size else calib.resized(frame.shape[1], frame.shape[0])
        fit = frame_fit(robot_silhouette(robot, q_i, g_i, cam.X_BC, cam.width, cam.height, cam.K), frame)
        skipped["robot not in view"] += fit.best_shift is None
        fits.append(fit)
    per_frame = [f.off_edge for f in fits]
    used = [f for f in fits if f.best_shift is not None]
    skip_text = ", ".join(f"{n} skipped ({why})" for why, n in skipped.items() if n)
    if not used:
        return Residual(float("nan"), per_frame, f"no frame to judge ({skip_text or 'no frames'})")
    score = float(np.median([f.off_edge for f in used]))
    mean_px = float(np.median([f.mean_distance_px for f in used]))
    du, dv = (float(v) for v in np.median(np.array([f.best_shift for f in used], dtype=float), axis=0))
    detail = (
        f"{score:.0%} of the robot outline drawn from the recorded calibration lies off the frames' edges "
        f"(> {OFF_EDGE_PX:g} px; median of {len(used)} frames; mean distance {mean_px:.2f} px); "
        f"it fits best shifted by ({du:+.0f}, {dv:+.0f}) px" + (f"; {skip_text}" if skip_text else "")
    )
    return Residual(score, per_frame, detail, mean_px, (du, dv))
