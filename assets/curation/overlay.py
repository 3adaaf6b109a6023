"""Where the recorded calibration says the robot is: pinhole projection and a drawn tool track.

A ``Calibration`` is the camera a recording claims (``meta/xembody_episodes.jsonl`` →
``calibration`` → one camera's record, see ``RawEpisode``): image size, intrinsics ``K`` and
``X_BC``, the camera pose in the robot base frame B (p_B = X_BC p_C) with Drake's camera axes
(+z forward, +x right, +y down). Pixel coordinates follow ``K``: (u, v) = (0, 0) is the centre
of the top-left pixel, u to the right, v down.

``tool_points`` gives the tool centre point per tick by Drake forward kinematics,
``project`` maps base-frame points to pixels, and ``draw_overlay`` marks them in magenta on a
copy of a frame: if the marks miss the gripper in the video, the calibration is off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OVERLAY_COLOR = (255, 0, 255)  # magenta, RGB
MIN_DEPTH_M = 1e-6


class CalibrationError(ValueError):
    """A calibration record cannot be used (no pose, bad K or size); names the problem."""


def _pose_matrix(X) -> np.ndarray:
    """4x4 from a RigidTransform, a 4x4 array or [x y z qw qx qy qz]."""
    if hasattr(X, "GetAsMatrix4"):
        return np.asarray(X.GetAsMatrix4(), dtype=float)
    a = np.asarray(X, dtype=float)
    if a.shape == (4, 4):
        return a.copy()
    if a.shape == (7,):
        from scipy.spatial.transform import Rotation

        if np.linalg.norm(a[3:]) < 1e-9:
            raise CalibrationError(f"X_BC quaternion is zero: {a.tolist()}")
        M = np.eye(4)
        M[:3, :3] = Rotation.from_quat([a[4], a[5], a[6], a[3]]).as_matrix()  # scipy: x y z w
        M[:3, 3] = a[:3]
        return M
    raise CalibrationError(f"X_BC must be a 4x4 matrix, a RigidTransform or [x y z qw qx qy qz], got shape {a.shape}")


@dataclass(eq=False)
class Calibration:
    """A pinhole camera: ``width`` x ``height`` pixels, intrinsics ``K`` (3x3), pose ``X_BC`` (4x4, base frame)."""

    width: int
    height: int
    K: np.ndarray
    X_BC: np.ndarray

    def __post_init__(self) -> None:
        self.width, self.height = int(self.width), int(self.height)
        self.K = np.asarray(self.K, dtype=float)
        self.X_BC = _pose_matrix(self.X_BC)
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(f"image size {self.width}x{self.height} is not positive")
        if self.K.shape != (3, 3) or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise CalibrationError(f"K must be 3x3 with fx, fy > 0, got {self.K.tolist()}")

    @classmethod
    def from_record(cls, d: dict) -> Calibration:
        """From a sidecar / ``RawEpisode.calibration`` record (``width``, ``height``, ``K``, ``X_BC`` list)."""
        if not isinstance(d, dict):
            raise CalibrationError(f"a calibration record must be a JSON object, got {type(d).__name__}")
        missing = [k for k in ("width", "height", "K", "X_BC") if d.get(k) is None]
        if missing:
            raise CalibrationError(f"calibration record lacks {missing} (source: {d.get('source', 'unknown')})")
        return cls(d["width"], d["height"], np.asarray(d["K"], dtype=float), d["X_BC"])

    def to_record(self) -> dict:
        """The JSON-able record ``from_record`` reads (X_BC as x y z qw qx qy qz)."""
        from scipy.spatial.transform import Rotation

        x, y, z, w = Rotation.from_matrix(self.X_BC[:3, :3]).as_quat()
        return {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "X_BC": [*map(float, self.X_BC[:3, 3]), float(w), float(x), float(y), float(z)],
        }

    def resized(self, width: int, height: int) -> Calibration:
        """The same camera for frames scaled to ``width`` x ``height`` (K scaled about pixel centres)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0], K[1, 1] = K[0, 0] * sx, K[1, 1] * sy
        K[0, 2], K[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
        return Calibration(width, height, K, self.X_BC)

    def moved(self, X_CC2) -> Calibration:
        """The camera moved by ``X_CC2`` expressed in its own frame (X_BC2 = X_BC X_CC2)."""
        return Calibration(self.width, self.height, self.K, self.X_BC @ _pose_matrix(X_CC2))


def project(calib: Calibration, points_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of base-frame points: ``uv`` (N, 2) float pixels and ``in_front`` (N,) bool.

    A point at or behind the camera plane (z_C <= 0) or with a NaN coordinate is not in front;
    its ``uv`` is NaN. Points in front may still fall outside the image."""
    p = np.atleast_2d(np.asarray(points_B, dtype=float))
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points_B must be (N, 3), got shape {np.shape(points_B)}")
    X_CB = np.linalg.inv(calib.X_BC)
    p_C = p @ X_CB[:3, :3].T + X_CB[:3, 3]
    z = p_C[:, 2]
    in_front = np.isfinite(p_C).all(axis=1) & (z > MIN_DEPTH_M)
    uv = np.full((p.shape[0], 2), np.nan)
    zf = z[in_front]
    K = calib.K
    uv[in_front, 0] = K[0, 0] * p_C[in_front, 0] / zf + K[0, 1] * p_C[in_front, 1] / zf + K[0, 2]
    uv[in_front, 1] = K[1, 1] * p_C[in_front, 1] / zf + K[1, 2]
    return uv, in_front


def in_image(calib_or_shape, uv: np.ndarray) -> np.ndarray:
    """(N,) bool: the pixel (rounded) lies inside the image (a ``Calibration`` or an (H, W, ...) shape)."""
    if isinstance(calib_or_shape, Calibration):
        h, w = calib_or_shape.height, calib_or_shape.width
    else:
        h, w = calib_or_shape[:2]
    uv = np.asarray(uv, dtype=float)
    ok = np.isfinite(uv).all(axis=1)
    r = np.where(ok[:, None], np.round(uv), -1)
    return ok & (r[:, 0] >= 0) & (r[:, 0] < w) & (r[:, 1] >= 0) & (r[:, 1] < h)


def tool_points(robot_name: str, q: np.ndarray) -> np.ndarray:
    """(T, 3) tool centre point in the robot base frame for each arm configuration of ``q`` (T, dof),
    by Drake forward kinematics; NaN rows where ``q`` has a NaN."""
    from sim_eval.robots.plant import load_robot

    robot = load_robot(robot_name)
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if q.shape[1] != robot.dof:
        raise ValueError(f"robot '{robot_name}' has {robot.dof} arm joints, q has {q.shape[1]} columns")
    out = np.full((q.shape[0], 3), np.nan)
    for i, row in enumerate(q):
        if np.all(np.isfinite(row)):
            out[i] = robot.fk_position(row)
    return out


def draw_overlay(
    frame: np.ndarray, uv: np.ndarray, radius: int = 3, color: tuple[int, int, int] = OVERLAY_COLOR
) -> np.ndarray:
    """A copy of ``frame`` (H, W, 3 uint8, RGB) with a circle outline at each pixel of ``uv`` (N, 2);
    NaN points and points outside the image are skipped."""
    import cv2

    out = np.ascontiguousarray(np.array(frame, dtype=np.uint8, copy=True))
    if out.ndim != 3 or out.shape[2] != 3:
        raise ValueError(f"frame must be (H, W, 3) uint8, got shape {np.shape(frame)}")
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    for u, v in np.round(uv[in_image(out.shape, uv)]).astype(int):
        cv2.circle(out, (int(u), int(v)), int(radius), tuple(int(c) for c in color), thickness=1, lineType=cv2.LINE_8)
    return out
