"""The calibration residual on frames made by rendering the robot itself: ~0 from the true camera,
clearly higher from a camera a few degrees / centimetres off."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from assets.curation.calibration import calibration_residual, frame_edges, frame_fit, outline
from assets.curation.overlay import Calibration

ROBOT = "ur5"


@functools.cache
def _true_calibration() -> Calibration:
    from sim_eval.robots.descriptor import intrinsic_matrix, look_at
    from sim_eval.robots.registry import get_spec

    cam = get_spec(ROBOT).camera
    return Calibration(cam.width, cam.height, intrinsic_matrix(cam), look_at(cam.eye, cam.target))


@functools.cache
def _episode() -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Three frames: the robot rendered white on grey from the true camera at three joint states."""
    from sim_eval.render import robot_renderer

    r = robot_renderer(ROBOT)
    calib = _true_calibration()
    q = np.stack([r.robot.home, r.robot.home + [0.3, 0.2, -0.2, 0.0, 0.0, 0.0], r.robot.home - 0.15])
    g = np.array([1.0, 0.5, 0.0])
    frames = []
    for qi, gi in zip(q, g):
        mask = r.silhouette(qi, gi, calib.X_BC, calib.width, calib.height, calib.K)
        frames.append(np.where(mask[..., None], 255, 110).astype(np.uint8).repeat(3, axis=2))
    return frames, q, g


def _offset(rpy_deg, xyz_m) -> Calibration:
    return _true_calibration().moved(RigidTransform(RollPitchYaw(np.radians(rpy_deg)), xyz_m).GetAsMatrix4())


def test_true_calibration_scores_about_zero():
    frames, q, g = _episode()
    res = calibration_residual(ROBOT, frames, q, g, _true_calibration())
    assert res.score <= 0.01 and len(res.per_frame) == 3 and all(v <= 0.02 for v in res.per_frame)
    assert res.mean_distance_px < 1.2 and res.best_shift_px == (0.0, 0.0)
    assert "median of 3 frames" in res.detail


def test_compressed_frames_still_score_about_zero():
    import cv2

    frames, q, g = _episode()
    jpeg = [cv2.imdecode(cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 70])[1], cv2.IMREAD_COLOR) for f in frames]
    assert calibration_residual(ROBOT, jpeg, q, g, _true_calibration()).score <= 0.02


@pytest.mark.parametrize(
    "rpy_deg, xyz_m",
    [
        ((3.0, 3.0, 3.0), (0.03, 0.03, 0.03)),  # the task's example
        ((3.0, 0.0, 0.0), (0.0, 0.0, 0.0)),  # 3 degrees alone
        ((0.0, 0.0, 0.0), (0.03, 0.0, 0.0)),  # 3 cm alone
        ((2.0, -2.0, 2.0), (-0.02, 0.02, 0.02)),  # the generator's smallest offset (2 degrees, 2 cm per axis)
    ],
)
def test_a_shifted_camera_scores_clearly_higher(rpy_deg, xyz_m):
    frames, q, g = _episode()
    right = calibration_residual(ROBOT, frames, q, g, _true_calibration())
    wrong = calibration_residual(ROBOT, frames, q, g, _offset(rpy_deg, xyz_m))
    assert wrong.score >= 0.08 and wrong.score > right.score + 0.06, (wrong.score, wrong.detail)
    assert wrong.mean_distance_px > right.mean_distance_px + 0.5


def test_boundary_case_a_sub_pixel_offset_is_not_flagged():
    """1 mm and 0.05 degrees move the outline well under a pixel: the score stays at the right camera's."""
    frames, q, g = _episode()
    res = calibration_residual(ROBOT, frames, q, g, _offset((0.05, 0.0, 0.0), (0.001, 0.0, 0.0)))
    assert res.score <= 0.02


def test_the_best_shift_points_back_to_the_robot():
    # The recorded camera sits 3 cm to the right of the true one: drawn from it, the robot lands
    # left of where the frames show it, so the outline fits best moved right (+u).
    frames, q, g = _episode()
    res = calibration_residual(ROBOT, frames, q, g, _offset((0, 0, 0), (0.03, 0.0, 0.0)))
    assert res.best_shift_px[0] >= 1.0 and abs(res.best_shift_px[1]) <= 1.0
    assert "fits best shifted by (+" in res.detail


def test_skipped_frames_resized_frames_and_bad_input():
    import cv2

    frames, q, g = _episode()
    calib = _true_calibration()
    q_nan = q.copy()
    q_nan[1] = np.nan
    res = calibration_residual(ROBOT, frames, q_nan, g, calib)
    assert np.isnan(res.per_frame[1]) and np.isfinite(res.per_frame[0]) and "1 skipped (no joint state)" in res.detail
    # A camera looking away (turned 180 degrees about its y axis): no frame shows the robot.
    away = calibration_residual(ROBOT, frames, q, g, _offset((0.0, 180.0, 0.0), (0.0, 0.0, 0.0)))
    assert np.isnan(away.score) and "3 skipped (robot not in view)" in away.detail
    # Frames at half the calibration's size are judged with its intrinsics scaled.
    small = [cv2.resize(f, (calib.width // 2, calib.height // 2), interpolation=cv2.INTER_AREA) for f in frames]
    assert calibration_residual(ROBOT, small, q, g, calib).score <= 0.05
    with pytest.raises(ValueError, match="3 frames, 2 joint states"):
        calibration_residual(ROBOT, frames, q[:2], g, calib)
    empty = calibration_residual(ROBOT, [], np.zeros((0, 6)), np.zeros(0), calib)
    assert np.isnan(empty.score) and "no frames" in empty.detail


def test_frame_fit_parts():
    mask = np.zeros((20, 30), bool)
    mask[5:15, 8:20] = True
    rim = outline(mask)
    assert rim.sum() == 2 * 10 + 2 * 10 and not rim[10, 12]
    cut = np.zeros((20, 30), bool)
    cut[0:10, 0:10] = True  # cut by the image border: that side is no outline
    assert outline(cut)[0].sum() == 0 and outline(cut)[9, 1:9].all()
    frame = np.where(mask[..., None], 255, 100).astype(np.uint8).repeat(3, axis=2)
    assert frame_edges(frame).sum() > 0
    fit = frame_fit(mask, frame)
    assert fit.off_edge == 0.0 and fit.best_shift == (0, 0)
    shifted = frame_fit(np.roll(mask, 4, axis=1), frame)
    assert shifted.off_edge > 0.3 and shifted.best_shift == (-4, 0)
    assert np.isnan(frame_fit(np.zeros((20, 30), bool), frame).off_edge)
    with pytest.raises(ValueError, match="differ in size"):
        frame_fit(mask[:10], frame)
