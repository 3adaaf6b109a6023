"""Pinhole projection of the recorded calibration, Drake FK tool points and the drawn overlay."""

from __future__ import annotations

import numpy as np
import pytest

from assets.curation.overlay import (
    OVERLAY_COLOR,
    Calibration,
    CalibrationError,
    draw_overlay,
    in_image,
    project,
    tool_points,
)

K = np.array([[80.0, 0.0, 63.5], [0.0, 80.0, 47.5], [0.0, 0.0, 1.0]])


def _record(robot: str = "ur5") -> dict:
    from sim_eval.robots.descriptor import intrinsic_matrix, look_at, pose_to_list
    from sim_eval.robots.registry import get_spec

    cam = get_spec(robot).camera
    X = look_at(cam.eye, cam.target)
    return {"width": cam.width, "height": cam.height, "K": intrinsic_matrix(cam).tolist(), "X_BC": pose_to_list(X)}


def test_projection_of_known_points_and_points_behind():
    calib = Calibration(128, 96, K, np.eye(4))  # camera at the base origin, looking along +z
    uv, front = project(calib, np.array([[0.1, 0.05, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(uv[0], [63.5 + 8.0, 47.5 + 4.0])
    np.testing.assert_allclose(uv[1], [63.5, 47.5])  # on the optical axis: the principal point
    assert front.tolist() == [True, True, False, False]  # behind the camera, and on its plane
    assert np.isnan(uv[2:]).all()
    nan_uv, nan_front = project(calib, [[np.nan, 0.0, 1.0]])
    assert not nan_front[0] and np.isnan(nan_uv).all()
    assert in_image(
        calib, np.array([[0.0, 0.0], [127.4, 95.4], [127.6, 10.0], [-0.6, 3.0], [np.nan, 1.0]])
    ).tolist() == [
        True,
        True,
        False,
        False,
        False,
    ]


def test_camera_pose_in_the_base_frame_drake_convention():
    rec = _record()
    calib = Calibration.from_record(rec)
    from sim_eval.robots.registry import get_spec

    cam = get_spec("ur5").camera
    # The look-at target projects to the principal point; a point above it (+z base) appears higher (smaller v).
    uv, front = project(calib, np.array([cam.target, np.add(cam.target, [0.0, 0.0, 0.1])]))
    assert front.all()
    np.testing.assert_allclose(uv[0], [calib.K[0, 2], calib.K[1, 2]], atol=1e-6)
    assert uv[1, 1] < uv[0, 1] - 3
    # The record round-trips; a moved camera is X_BC @ X_CC2.
    back = Calibration.from_record(calib.to_record())
    np.testing.assert_allclose(back.X_BC, calib.X_BC, atol=1e-9)
    moved = calib.moved(np.array([[1, 0, 0, 0.05], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]))
    np.testing.assert_allclose(moved.X_BC[:3, 3], calib.X_BC[:3, 3] + 0.05 * calib.X_BC[:3, 0])
    uv2, _ = project(moved, np.array([cam.target]))
    assert uv2[0, 0] < uv[0, 0] - 2  # the camera moved right: the scene moves left
    # Resized to half: the same ray lands on the same relative spot.
    half = calib.resized(64, 48)
    uvh, _ = project(half, np.array([cam.target]))
    np.testing.assert_allclose((uvh[0] + 0.5) * 2 - 0.5, uv[0], atol=1e-9)


def test_bad_records_raise_calibration_error():
    rec = _record()
    with pytest.raises(CalibrationError, match=r"lacks \['X_BC'\]"):
        Calibration.from_record({**rec, "X_BC": None, "source": "camera_info"})
    with pytest.raises(CalibrationError, match="fx, fy > 0"):
        Calibration.from_record({**rec, "K": np.zeros((3, 3)).tolist()})
    with pytest.raises(CalibrationError, match="quaternion is zero"):
        Calibration.from_record({**rec, "X_BC": [0, 0, 0, 0, 0, 0, 0]})
    with pytest.raises(CalibrationError, match="JSON object"):
        Calibration.from_record([1, 2])


def test_tool_points_are_drake_fk_and_lie_on_the_rendered_robot():
    from scipy import ndimage

    from sim_eval.render import robot_renderer
    from sim_eval.robots.plant import load_robot

    robot = load_robot("ur5")
    q = np.stack([robot.home, robot.home + 0.1, np.full(robot.dof, np.nan)])
    p = tool_points("ur5", q)
    assert p.shape == (3, 3)
    np.testing.assert_allclose(p[0], robot.fk_position(robot.home))
    np.testing.assert_allclose(p[1], robot.fk_position(robot.home + 0.1))
    assert np.isnan(p[2]).all()
    with pytest.raises(ValueError, match="6 arm joints"):
        tool_points("ur5", np.zeros((2, 5)))
    # Projection and rendering agree: the flange (the ee body's origin; the tool point is
    # ``ee_offset`` beyond it, where these models draw no gripper) falls on the rendered robot.
    calib = Calibration.from_record(_record())
    for qi in q[:2]:
        flange = robot.fk(qi).multiply(-robot.ee_offset)
        uv, front = project(calib, flange[None])
        assert front.all() and in_image(calib, uv).all()
        mask = robot_renderer("ur5").silhouette(qi, 1.0, calib.X_BC, calib.width, calib.height, calib.K)
        dist = ndimage.distance_transform_edt(~mask)
        assert dist[int(round(uv[0, 1])), int(round(uv[0, 0]))] <= 1.0


def test_overlay_draws_magenta_circles_and_skips_points_outside():
    frame = np.full((48, 64, 3), 90, np.uint8)
    out = draw_overlay(frame, np.array([[20.0, 24.0], [np.nan, 3.0], [80.0, 10.0], [-5.0, 5.0]]), radius=3)
    assert out is not frame and (frame == 90).all()  # a new frame; the input untouched
    magenta = (out == OVERLAY_COLOR).all(axis=2)
    ys, xs = np.nonzero(magenta)
    assert magenta.sum() >= 12
    r = np.hypot(xs - 20, ys - 24)
    assert np.all((r > 2.0) & (r < 3.5))  # an outline of radius 3 around (20, 24)
    assert not magenta[24, 20]  # not filled
    assert ((out != frame).any(axis=2) == magenta).all()  # nothing else drawn
    assert (draw_overlay(frame, np.array([[200.0, 5.0]])) == frame).all()
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        draw_overlay(frame[:, :, 0], np.zeros((1, 2)))
