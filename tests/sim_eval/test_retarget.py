"""Retargeting through end-effector space: metres preserved, round trips, workspace fit, RCS."""

from __future__ import annotations

import numpy as np
import pytest

from sim_eval.retarget import fit_scale, is_compatible, retarget, retarget_chunk, task_family
from sim_eval.robots.registry import UnknownRobotError
from sim_eval.validation import kinematics_for, matrix_to_rotvec, validate_chunk

T = 16


def xarm_chunk(amplitude: float = 1.0) -> np.ndarray:
    """A smooth xarm7 joint motion from home, gripper closing half way (joint_position)."""
    kin = kinematics_for("xarm7")
    s = np.linspace(1.0 / T, 1.0, T)[:, None]
    q = kin.home + amplitude * s * np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, 0.4])
    return np.column_stack([q, np.where(s[:, 0] > 0.5, 0.0, 1.0)])


def tool_poses(name: str, q_path: np.ndarray):
    kin = kinematics_for(name)
    poses = [kin.pose(q) for q in q_path]
    return np.array([p for p, _ in poses]), np.array([R for _, R in poses])


def test_joint_to_ee_keeps_metres_rotations_and_gripper():
    home_x = kinematics_for("xarm7").home
    a = xarm_chunk()
    res = retarget(a, "xarm7", "ur5", home_x)
    assert res.ok and res.ik_failures == [] and res.validation.executable, res.validation.violations
    assert res.scale == 1.0 and res.orientation
    assert res.actions.shape == (T, 7)
    np.testing.assert_array_equal(res.actions[:, 6], a[:, 7])

    P_a, R_a = tool_poses("xarm7", a[:, :7])
    P_b, R_b = tool_poses("ur5", res.validation.q_path)
    # Same displacement in metres from each robot's start tool point.
    np.testing.assert_allclose(P_b - res.anchor_b, P_a - res.anchor_a, atol=1e-3)
    assert np.linalg.norm(P_a[-1] - res.anchor_a) > 0.05  # a real motion, not a no-op
    # Same world-frame rotation from the start.
    _, Ra0 = kinematics_for("xarm7").pose(home_x)
    _, Rb0 = kinematics_for("ur5").pose(kinematics_for("ur5").home)
    for k in (0, T // 2, T - 1):
        err = matrix_to_rotvec((R_b[k] @ Rb0.T) @ (R_a[k] @ Ra0.T).T)
        assert np.linalg.norm(err) < 1e-2


def test_round_trip_a_b_a_returns_the_tool_path():
    home_x, home_u = kinematics_for("xarm7").home, kinematics_for("ur5").home
    a = xarm_chunk()
    to_ur5 = retarget_chunk(a, "xarm7", "ur5", home_x, home_u)
    back = retarget(to_ur5, "ur5", "xarm7", home_u, home_x)
    assert back.ok
    P_orig, R_orig = tool_poses("xarm7", a[:, :7])
    P_back, R_back = tool_poses("xarm7", back.actions[:, :7])
    assert np.abs(P_back - P_orig).max() < 2e-3
    assert max(np.linalg.norm(matrix_to_rotvec(Rb @ Ro.T)) for Rb, Ro in zip(R_back, R_orig)) < 2e-2
    np.testing.assert_array_equal(back.actions[:, 7], a[:, 7])


def test_round_trip_of_an_ee_delta_chunk_returns_its_actions():
    a = np.zeros((T, 7))
    a[:, 0], a[:, 2], a[:, 5], a[:, 6] = 0.01, -0.004, 0.02, 1.0
    assert validate_chunk("ur5", a).executable
    via_panda = retarget_chunk(a, "ur5", "panda")
    back = retarget_chunk(via_panda, "panda", "ur5", kinematics_for("panda").home, kinematics_for("ur5").home)
    np.testing.assert_allclose(back, a, atol=2e-3)


def test_five_dof_target_tracks_positions_only():
    # Pepper's arm is almost stretched at home, so the motion pulls the hand in and up.
    a = np.zeros((T, 7))
    a[:, 0], a[:, 2], a[:, 5], a[:, 6] = -0.005, 0.004, 0.03, 1.0
    res = retarget(a, "ur5", "pepper_arm")
    assert not res.orientation and res.scale == 1.0
    assert res.ok, (res.ik_failures, res.validation.violations)
    P_b, _ = tool_poses("pepper_arm", res.validation.q_path)
    np.testing.assert_allclose(P_b, res.targets_b, atol=1e-3)
    np.testing.assert_allclose(res.targets_b[-1] - res.anchor_b, [-0.08, 0.0, 0.064], atol=1e-3)
    back = retarget(res.actions, "pepper_arm", "ur5", res.q_start_b, orientation=False)
    np.testing.assert_allclose(back.targets_b, res.source.tool_path, atol=2e-3)


def test_workspace_fit_scales_about_the_anchor():
    kin_p = kinematics_for("pepper_arm")
    lo, hi = kin_p.workspace
    # xarm7 tool moving 0.4 m to the left: pepper's box ends ~0.23 m left of its home tool point.
    a = np.zeros((T, 7))
    a[:, 1], a[:, 6] = 0.4 / T, 1.0
    ur5_like = retarget(a, "ur5", "ur5")
    assert ur5_like.scale == 1.0
    res = retarget(a, "ur5", "pepper_arm", fit_margin=0.02)
    travel = (res.source.tool_path - res.anchor_a)[:, 1].max()  # ~0.4 m, as UR5 executes it
    assert travel == pytest.approx(0.4, abs=1e-3)
    expected = (hi[1] - 0.02 - res.anchor_b[1]) / travel
    assert res.scale == pytest.approx(expected, rel=1e-6) and 0.3 < res.scale < 0.8
    assert res.targets_b[:, 1].max() == pytest.approx(hi[1] - 0.02, abs=1e-9)
    unfitted = retarget(a, "ur5", "pepper_arm", fit_workspace=False)
    assert unfitted.scale == 1.0 and not unfitted.ok and unfitted.ik_failures


def test_fit_scale_pure():
    deltas = np.array([[0.0, 0.0, 0.0], [0.5, -0.2, 0.0]])
    s = fit_scale(np.zeros(3), deltas, -np.ones(3) * 0.1, np.ones(3) * 0.2, 1.0)
    assert s == pytest.approx(0.4)  # x: 0.2 / 0.5 ; y: -0.1 / -0.2 = 0.5
    assert fit_scale(np.zeros(3), deltas, -np.ones(3), np.ones(3), 1.0) == 1.0


def test_is_compatible_needs_same_family_and_a_valid_retarget():
    a = xarm_chunk()
    home_x = kinematics_for("xarm7").home
    assert is_compatible(a, "xarm7", "pick_place", "ur5", " Pick_Place ", home_x)
    assert not is_compatible(a, "xarm7", "pick_place", "ur5", "push", home_x)
    big = np.zeros((T, 7))
    big[:, 0], big[:, 6] = 0.06, 1.0  # 0.96 m forward: beyond pepper's arm
    assert not is_compatible(big, "ur5", "push", "pepper_arm", "push", fit_workspace=False)
    with pytest.raises(ValueError, match="non-empty"):
        task_family("")


def test_bad_input():
    with pytest.raises(UnknownRobotError):
        retarget_chunk(xarm_chunk(), "xarm7", "atlas")
    with pytest.raises(ValueError, match="scale"):
        retarget(xarm_chunk(), "xarm7", "ur5", scale=-1.0)
    bad = xarm_chunk()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="step 2, column 0"):
        retarget(bad, "xarm7", "ur5")
