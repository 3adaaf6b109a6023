"""Drake kinematic validation of action chunks: each limit kind, repair, IK and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_eval.robots.plant import load_robot
from sim_eval.robots.registry import UnknownRobotError, get_spec, robot_names
from sim_eval.validation import (
    KINDS,
    ActionWidthError,
    InvalidActionError,
    check_collisions,
    check_joint_positions,
    check_joint_velocities,
    check_workspace,
    integrate_ee_deltas,
    kinematics_for,
    matrix_to_rotvec,
    rate_limit,
    rotvec_to_matrix,
    validate_chunk,
)

T = 16


def hold(q: np.ndarray, n: int = T, gripper: float = 1.0) -> np.ndarray:
    return np.column_stack([np.tile(q, (n, 1)), np.full(n, gripper)])


def ee_chunk(d=(0.0, 0.0, 0.0), r=(0.0, 0.0, 0.0), n: int = T, gripper: float = 1.0) -> np.ndarray:
    a = np.zeros((n, 7))
    a[:, :3] = d
    a[:, 3:6] = r
    a[:, 6] = gripper
    return a


# --- the home configuration and the collision filter -----------------------------------------
@pytest.mark.parametrize("name", robot_names())
def test_home_is_collision_free_and_holding_it_validates(name):
    kin = kinematics_for(name)
    for gripper in (0.0, 1.0):
        hit = kin.closest_pair(kin.home, gripper, max_distance=0.005)
        assert hit is None, f"{name} home (gripper {gripper}) has {hit}"
    spec = get_spec(name)
    actions = hold(kin.home) if spec.action_convention == "joint_position" else ee_chunk()
    res = validate_chunk(name, actions, kin.home)
    assert res.executable, res.violations
    assert res.counts == {k: 0 for k in KINDS}
    assert res.repair_size < 1e-6
    np.testing.assert_allclose(res.q_path, np.tile(kin.home, (T, 1)), atol=1e-6)


def test_adjacency_filter_skips_geometry_free_links_but_keeps_distant_pairs():
    kin = kinematics_for("pepper_arm")
    names = {
        frozenset((kin.plant.get_body(_bi(a)).name(), kin.plant.get_body(_bi(b)).name())) for a, b in kin.filtered_pairs
    }
    # link1, link2 and link4 of the D–H chain have no collision geometry: base_link touches
    # link3 at the shoulder, link3 touches link5 at the elbow.
    assert frozenset(("base_link", "link3")) in names
    assert frozenset(("link3", "link5")) in names
    assert frozenset(("link5", "tool")) in names  # welded: one rigid body
    assert frozenset(("base_link", "link5")) not in names
    assert frozenset(("base_link", "tool")) not in names


def _bi(i):
    from pydrake.multibody.tree import BodyIndex

    return BodyIndex(i)


# --- joint position and velocity limits ------------------------------------------------------
def test_joint_position_violation_flagged_at_the_right_steps_and_repaired():
    kin = kinematics_for("pepper_arm")
    upper = kin.upper[1]  # RShoulderRoll, 0.0087 rad
    q = np.tile(kin.home, (T, 1))
    q[:, 1] = kin.home[1] + 0.05 * np.arange(1, T + 1)  # -0.25, -0.20, ... crosses the limit at step 6
    actions = np.column_stack([q, np.ones(T)])
    res = validate_chunk("pepper_arm", actions, kin.home)
    assert res.steps("joint_position") == list(range(6, T))
    first = res.of_kind("joint_position")[0]
    assert (first.step, first.joint, first.detail) == (6, 1, "RShoulderRoll")
    assert first.value == pytest.approx(0.05, abs=1e-9)
    assert first.limit == pytest.approx(upper)
    assert res.counts["joint_position"] == T - 6 and res.counts["joint_velocity"] == 0
    assert not res.executable

    expected = np.sqrt(np.sum((q[6:, 1] - upper) ** 2) / actions.size)
    assert res.repair_size == pytest.approx(expected, rel=1e-9)
    np.testing.assert_allclose(res.repaired[6:, 1], upper)
    again = validate_chunk("pepper_arm", res.repaired, kin.home)
    assert again.executable, again.violations
    assert again.repair_size == 0.0


def test_joint_velocity_violation_flagged_and_rate_limited():
    kin = kinematics_for("xarm7")
    rate = get_spec("xarm7").control_rate_hz
    q = np.tile(kin.home, (T, 1))
    q[4:, 1] += 0.3  # a 0.3 rad jump in one 50 ms tick: 6 rad/s against 3.14
    res = validate_chunk("xarm7", np.column_stack([q, np.ones(T)]), kin.home)
    assert [(v.kind, v.step, v.joint) for v in res.violations] == [("joint_velocity", 4, 1)]
    v = res.violations[0]
    assert v.value == pytest.approx(0.3 * rate)
    assert v.limit == pytest.approx(kin.velocity[1])
    # The repaired path ramps at 95 % of the limit and arrives two ticks later.
    step = 0.95 * kin.velocity[1] / rate
    np.testing.assert_allclose(np.diff(res.q_path[3:7, 1]), [step, step, 0.3 - 2 * step], atol=1e-12)
    np.testing.assert_allclose(res.q_path[6:, 1], kin.home[1] + 0.3)
    assert validate_chunk("xarm7", res.repaired, kin.home).executable


def test_first_step_velocity_is_checked_against_q_start_only_when_given():
    kin = kinematics_for("xarm7")
    q = kin.home.copy()
    q[0] += 0.5
    actions = hold(q)
    with_start = validate_chunk("xarm7", actions, kin.home)
    assert [(v.kind, v.step, v.joint) for v in with_start.violations] == [("joint_velocity", 0, 0)]
    assert with_start.violations[0].value == pytest.approx(0.5 * 20.0)
    assert validate_chunk("xarm7", actions).executable  # no predecessor for row 0


def test_pure_check_functions():
    lower, upper = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    q = np.array([[0.0, 0.0], [1.5, 0.0], [0.0, -2.5]])
    v = check_joint_positions(q, lower, upper, ("a", "b"))
    assert [(x.step, x.joint, x.value, x.limit, x.detail) for x in v] == [
        (1, 0, 1.5, 1.0, "a"),
        (2, 1, -2.5, -2.0, "b"),
    ]
    speeds = check_joint_velocities(q, np.zeros(2), np.array([10.0, 30.0]), 10.0)
    # |Δq| * 10: row 1 joint 0 = 15 > 10; row 2 joint 0 = 15 > 10, joint 1 = 25 < 30
    assert [(x.step, x.joint, x.value) for x in speeds] == [(1, 0, 15.0), (2, 0, 15.0)]
    assert check_joint_velocities(q, None, np.array([10.0, 30.0]), 10.0)[0].step == 1
    ws = check_workspace(np.array([[0.0, 0.0, 0.0], [0.0, 1.3, 0.0]]), -np.ones(3), np.ones(3), 0.1)
    assert [(x.step, x.detail, x.value, x.limit) for x in ws] == [(1, "y", 1.3, 1.1)]
    limited = rate_limit(np.array([[1.0, 0.5]]), np.zeros(2), np.array([1.0, 1.0]), 2.0, safety=1.0)
    np.testing.assert_allclose(limited, [[0.5, 0.25]])  # scaled uniformly, direction kept


# --- collisions, clearance, workspace -------------------------------------------------------
Q_PEPPER_FOLDED = np.array([1.44, -0.28, -0.11, 1.15, -0.04])  # hand pressed ~4 cm into the torso


def test_self_collision_flagged_at_the_right_step():
    kin = kinematics_for("pepper_arm")
    home = kin.home
    q_free = home + 0.75 * (Q_PEPPER_FOLDED - home)  # ~3.7 cm clear of the torso
    q_hit = home + 0.9 * (Q_PEPPER_FOLDED - home)  # ~2 cm into it, one feasible tick further
    ramp = home + np.linspace(0.0, 1.0, 9)[1:, None] * (q_free - home)
    q = np.vstack([ramp, np.tile(q_hit, (8, 1))])
    res = validate_chunk("pepper_arm", np.column_stack([q, np.ones(T)]), home)
    assert res.steps("self_collision") == list(range(8, T))
    assert res.counts["self_collision"] == 8 and sum(res.counts.values()) == 8
    hit = res.of_kind("self_collision")[0]
    assert set(hit.detail.split("/")) == {"base_link", "tool"}
    assert -0.03 < hit.value < -0.01
    assert res.min_clearance == pytest.approx(hit.value)
    # Clipping cannot remove a collision: the repaired chunk still collides.
    assert validate_chunk("pepper_arm", res.repaired, home).counts["self_collision"] == 8

    direct, _ = check_collisions(kin, np.vstack([np.tile(home, (3, 1)), Q_PEPPER_FOLDED]), np.ones(4), 0.0)
    assert [(v.kind, v.step) for v in direct] == [("self_collision", 3)]
    assert direct[0].value < -0.035


def test_min_distance_uses_the_clearance():
    kin = kinematics_for("ur5")
    home_gap = kin.closest_pair(kin.home, 1.0, max_distance=0.05)[0]
    assert 0.005 < home_gap < 0.02  # upper arm ~1.4 cm above the base at home
    res = validate_chunk("ur5", ee_chunk(), kin.home, clearance=0.02)
    assert res.steps("min_distance") == list(range(T)) and res.counts["self_collision"] == 0
    v = res.of_kind("min_distance")[0]
    assert v.value == pytest.approx(home_gap, abs=1e-6) and v.limit == 0.02
    assert set(v.detail.split("/")) == {"base_link", "upper_arm_link"}
    assert validate_chunk("ur5", ee_chunk(), kin.home).counts["min_distance"] == 0  # default 5 mm


def test_workspace_violation_uses_fk_of_the_joint_targets():
    robot = load_robot("xarm7")
    kin = kinematics_for("xarm7")
    q = np.tile(kin.home, (T, 1))
    q[:, 1] -= 0.02 * np.arange(1, T + 1)  # shoulder back: the tool rises
    z = np.array([robot.fk_position(qk)[2] for qk in q])
    z_home = robot.fk_position(kin.home)[2]
    box = {"lower": [-1.0, -1.0, -1.0], "upper": [1.0, 1.0, z_home + 0.05]}
    res = validate_chunk("xarm7", np.column_stack([q, np.ones(T)]), kin.home, workspace=box, workspace_margin=0.0)
    expected = [k for k in range(T) if z[k] > z_home + 0.05]
    assert 0 < len(expected) < T
    assert res.steps("workspace") == expected
    assert all(v.detail == "z" and v.value == pytest.approx(z[v.step]) for v in res.of_kind("workspace"))
    assert validate_chunk("xarm7", np.column_stack([q, np.ones(T)]), kin.home).counts["workspace"] == 0


# --- ee_delta: IK reachability ---------------------------------------------------------------
def test_reachable_ee_chunk_tracks_the_integrated_targets():
    kin = kinematics_for("ur5")
    actions = ee_chunk(d=(0.01, 0.0, -0.005), r=(0.0, 0.0, 0.02))
    res = validate_chunk("ur5", actions)  # q_start: home
    assert res.executable, res.violations
    assert res.reachable.all()
    p0, R0 = kin.pose(kin.home)
    np.testing.assert_allclose(res.targets[-1], p0 + T * np.array([0.01, 0.0, -0.005]), atol=1e-12)
    assert np.abs(res.tool_path - res.targets).max() < 1e-3
    _, R_end = kin.pose(res.q_path[-1])
    assert np.linalg.norm(matrix_to_rotvec(R_end @ (rotvec_to_matrix([0, 0, T * 0.02]) @ R0).T)) < 1e-2
    assert res.repair_size < 1e-3  # repaired deltas are the FK differences of the path
    assert validate_chunk("ur5", res.repaired).executable


def test_unreachable_ee_target_flagged_from_the_step_it_leaves_the_reach():
    kin = kinematics_for("ur5")
    actions = ee_chunk()
    actions[5, 0] = 2.0  # 2 m forward in one tick: the UR5 reaches ~1 m
    res = validate_chunk("ur5", actions)
    assert res.steps("unreachable") == list(range(5, T))
    assert res.steps("workspace") == list(range(5, T))
    np.testing.assert_array_equal(res.reachable, np.arange(T) < 5)
    assert res.of_kind("unreachable")[0].value > 0.9  # metres still missing
    assert res.of_kind("workspace")[0].detail == "x"
    assert not res.executable
    # Repair projects the target through IK (the arm stretches toward it) and rate-limits.
    assert res.tool_path[-1, 0] > kin.pose(kin.home)[0][0] + 0.3
    again = validate_chunk("ur5", res.repaired)
    assert again.executable, again.violations


def test_ik_reaches_fk_poses_and_rejects_far_targets():
    kin = kinematics_for("ur5")
    q_goal = kin.home + np.array([0.3, 0.2, -0.3, 0.2, 0.1, 0.3])
    p, R = kin.pose(q_goal)
    r = kin.ik(p, R, kin.home)
    assert r.success and r.position_error < 1e-3 and r.rotation_error < 1e-2
    p_got, R_got = kin.pose(r.q)
    assert np.linalg.norm(p_got - p) < 1e-3
    far = kin.ik(np.array([3.0, 0.0, 0.5]), None, kin.home)
    assert not far.success and far.position_error > 1.5
    assert kin.lower.min() <= far.q.min() and far.q.max() <= kin.upper.max()


def test_rotation_vector_helpers_round_trip():
    rng = np.random.default_rng(3)
    for r in [*rng.normal(size=(20, 3)), np.array([math.pi - 1e-9, 0, 0]), np.array([0, 0, 1e-13])]:
        if np.linalg.norm(r) > math.pi:
            r = r / np.linalg.norm(r) * (math.pi - 0.1)
        np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(r)), r, atol=1e-8)
    P, Rs = integrate_ee_deltas(np.zeros(3), np.eye(3), np.array([[0.1, 0, 0, 0, 0, math.pi / 2]] * 2))
    np.testing.assert_allclose(P[-1], [0.2, 0, 0])
    np.testing.assert_allclose(Rs[-1], rotvec_to_matrix([0, 0, math.pi]), atol=1e-12)


# --- bad input -------------------------------------------------------------------------------
def test_nan_and_inf_name_step_and_column():
    actions = hold(kinematics_for("xarm7").home)
    actions[3, 2] = np.nan
    with pytest.raises(InvalidActionError, match=r"step 3, column 2 \(joint3\)"):
        validate_chunk("xarm7", actions)
    ee = ee_chunk()
    ee[7, 4] = -np.inf
    with pytest.raises(InvalidActionError, match=r"-inf at step 7, column 4 \(ry\)"):
        validate_chunk("ur5", ee)


def test_wrong_width_names_robot_expected_and_given():
    with pytest.raises(ActionWidthError, match=r"'xarm7' \(joint_position\) expects action width 8, got 7"):
        validate_chunk("xarm7", np.zeros((4, 7)))
    with pytest.raises(ActionWidthError, match=r"'ur5' \(ee_delta\) expects action width 7, got 8"):
        validate_chunk("ur5", np.zeros((4, 8)))
    with pytest.raises(InvalidActionError, match="2-D"):
        validate_chunk("ur5", np.zeros(7))
    with pytest.raises(InvalidActionError, match="empty"):
        validate_chunk("ur5", np.zeros((0, 7)))


def test_unknown_robot_and_bad_q_start():
    with pytest.raises(UnknownRobotError, match="unknown robot 'atlas'"):
        validate_chunk("atlas", np.zeros((2, 7)))
    with pytest.raises(ValueError, match="q_start needs 6 joint values, got 5"):
        validate_chunk("ur5", ee_chunk(), np.zeros(5))
    with pytest.raises(ValueError, match=r"joint 1 \(RShoulderRoll\) = 1.0000 is outside"):
        validate_chunk("pepper_arm", hold(kinematics_for("pepper_arm").home), np.array([0.0, 1.0, 0.0, 0.5, 0.0]))
    with pytest.raises(ValueError, match="unknown violation kind"):
        validate_chunk("ur5", ee_chunk()).steps("collision")
