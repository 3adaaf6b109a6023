"""Validation decisions on their boundaries: tolerances, strict vs inclusive limits, tick 0, report order.

The pure checks are exercised with hand-built arrays (and a stand-in for the kinematics where
only ``closest_pair`` or the joint limits are needed); ``validate_chunk`` on real robots pins
what the pieces decide together.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from sim_eval.robots.registry import get_spec
from sim_eval.validation import (
    DEFAULT_CLEARANCE_M,
    DEFAULT_WORKSPACE_MARGIN_M,
    EE_DELTA_COLUMNS,
    KINDS,
    LIMIT_TOLERANCE,
    Q_START_TOLERANCE,
    VELOCITY_SAFETY,
    ActionWidthError,
    InvalidActionError,
    ValidationResult,
    Violation,
    check_actions,
    check_collisions,
    check_joint_positions,
    check_joint_velocities,
    check_q_start,
    check_workspace,
    column_names,
    joint_speeds,
    kinematics_for,
    rate_limit,
    validate_chunk,
)

T = 8


def ee_rows(n: int = T, gripper: float = 1.0) -> np.ndarray:
    a = np.zeros((n, 7))
    a[:, 6] = gripper
    return a


# --- constants the decisions are built on ------------------------------------------------------
def test_documented_defaults():
    assert DEFAULT_CLEARANCE_M == 0.005
    assert DEFAULT_WORKSPACE_MARGIN_M == 0.05
    assert VELOCITY_SAFETY == 0.95
    assert LIMIT_TOLERANCE == 1e-6
    assert Q_START_TOLERANCE == 1e-3
    assert KINDS == ("joint_position", "joint_velocity", "unreachable", "self_collision", "min_distance", "workspace")


# --- joint position limits ---------------------------------------------------------------------
def test_joint_position_tolerance_boundary_both_sides():
    lower, upper = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    q = np.array(
        [
            [1.0 + 0.5e-6, -2.0 - 0.5e-6],  # inside the slack
            [1.0 + 2e-6, 0.0],  # past it, above
            [0.0, -2.0 - 2e-6],
        ]
    )  # past it, below
    v = check_joint_positions(q, lower, upper)
    assert [(x.kind, x.step, x.joint, x.limit, x.detail) for x in v] == [
        ("joint_position", 1, 0, 1.0, ""),
        ("joint_position", 2, 1, -2.0, ""),
    ]
    assert v[0].value == 1.0 + 2e-6 and v[1].value == -2.0 - 2e-6
    assert check_joint_positions(q, lower, upper, tol=0.0)[0].step == 0  # without slack row 0 is out too
    assert check_joint_positions(q, lower, upper, tol=1e-5) == []


# --- joint velocities -------------------------------------------------------------------------------
def test_joint_speeds_row_zero_and_rate():
    q = np.array([[0.1, 0.0], [0.3, -0.2]])
    s = joint_speeds(q, None, 10.0)
    assert np.isnan(s[0]).all()
    np.testing.assert_allclose(s[1], [2.0, 2.0])
    np.testing.assert_allclose(joint_speeds(q, np.array([0.0, 0.1]), 10.0), [[1.0, 1.0], [2.0, 2.0]])


def test_joint_velocity_limit_is_strict_with_slack():
    velocity = np.array([1.0, 1.0])
    q = np.array([[0.1 + 0.5e-7, 0.1 + 2e-7]])  # 1 + 5e-7 rad/s (within slack), 1 + 2e-6 (past it)
    v = check_joint_velocities(q, np.zeros(2), velocity, 10.0, names=("j0", "j1"))
    assert [(x.kind, x.step, x.joint, x.limit, x.detail) for x in v] == [("joint_velocity", 0, 1, 1.0, "j1")]
    assert v[0].value == pytest.approx(1.0 + 2e-6, abs=1e-12)
    assert check_joint_velocities(q, np.zeros(2), velocity, 10.0, tol=0.0)[0].joint == 0
    assert check_joint_velocities(q, None, velocity, 10.0) == []  # no start state: row 0 unchecked


# --- workspace box ------------------------------------------------------------------------------------
def test_workspace_boundary_is_inclusive_and_the_worst_axis_is_reported():
    lower, upper = np.zeros(3), np.ones(3)
    points = np.array(
        [
            [1.1, 0.5, 0.5],  # exactly on the widened box: inside
            [1.15, 0.5, 1.3],  # out on x by 0.05 and on z by 0.2: z reported
            [0.5, -0.35, 0.5],  # below on y
            [-0.1, 0.5, 0.5],  # exactly on the lower face
        ]
    )
    v = check_workspace(points, lower, upper, 0.1)
    assert [(x.kind, x.step, x.joint, x.detail) for x in v] == [
        ("workspace", 1, None, "z"),
        ("workspace", 2, None, "y"),
    ]
    assert (v[0].value, v[0].limit) == (1.3, 1.1)
    assert (v[1].value, v[1].limit) == (-0.35, -0.1)
    assert [x.step for x in check_workspace(points, lower, upper, 0.0)] == [0, 1, 2, 3]


# --- collisions and clearance, with a stand-in for the kinematics -------------------------------------
class ClosestPairs:
    def __init__(self, distances):
        self.distances = list(distances)
        self.calls = []

    def closest_pair(self, q, gripper, max_distance=0.0):
        self.calls.append((float(q[0]), float(gripper), max_distance))
        d = self.distances[len(self.calls) - 1]
        return None if d is None else (d, "link_a", "link_b")


def test_collision_and_clearance_thresholds():
    kin = ClosestPairs([None, 0.006, 0.005, 0.0049, 0.0, -1e-4])
    q = np.arange(6.0)[:, None]
    v, closest = check_collisions(kin, q, np.array([1.0, 0.0, 1.0, 0.5, 1.0, 1.0]), 0.005)
    assert [(x.kind, x.step, x.value, x.limit, x.detail) for x in v] == [
        ("min_distance", 3, 0.0049, 0.005, "link_a/link_b"),
        ("min_distance", 4, 0.0, 0.005, "link_a/link_b"),  # touching is not a collision
        ("self_collision", 5, -1e-4, 0.0, "link_a/link_b"),
    ]
    assert closest == -1e-4
    assert kin.calls[1] == (1.0, 0.0, 0.005) and kin.calls[3] == (3.0, 0.5, 0.005)
    v, closest = check_collisions(ClosestPairs([None, None]), q[:2], np.ones(2), 0.005)
    assert v == [] and closest == math.inf
    v, closest = check_collisions(ClosestPairs([0.02, 0.01]), q[:2], np.ones(2), 0.005)
    assert v == [] and closest == 0.01


# --- rate limiting -----------------------------------------------------------------------------------
def test_rate_limit_boundary_and_start():
    velocity = np.array([1.0, 2.0])
    # max step per tick at 10 Hz: 0.095 and 0.19 rad
    exact = rate_limit(np.array([[0.095, 0.0]]), np.zeros(2), velocity, 10.0)
    np.testing.assert_allclose(exact, [[0.095, 0.0]], atol=1e-15)  # exactly the bound: unchanged
    over = rate_limit(np.array([[0.19, 0.19]]), np.zeros(2), velocity, 10.0)
    np.testing.assert_allclose(over, [[0.095, 0.095]])  # joint 0 twice its bound: both halved
    # Without a start state the first row is taken as it is and the path starts there.
    path = rate_limit(np.array([[5.0, 5.0], [5.5, 5.0]]), None, velocity, 10.0, safety=1.0)
    np.testing.assert_allclose(path, [[5.0, 5.0], [5.1, 5.0]])
    # The bound accumulates: a far target is reached one bounded step at a time.
    ramp = rate_limit(np.tile([[0.3, 0.0]], (4, 1)), np.zeros(2), velocity, 10.0, safety=1.0)
    np.testing.assert_allclose(ramp[:, 0], [0.1, 0.2, 0.3, 0.3])


# --- input checks ---------------------------------------------------------------------------------------
def test_check_actions_boundaries_and_messages():
    spec = get_spec("ur5")
    a = check_actions(spec, [[0, 0, 0, 0, 0, 0, 1]])
    assert a.dtype == float and a.shape == (1, 7)
    with pytest.raises(InvalidActionError, match=r"robot 'ur5': actions are not a numeric array"):
        check_actions(spec, [["a"] * 7])
    with pytest.raises(InvalidActionError, match=r"must be a 2-D \(T, 7\) array, got shape \(1, 1, 7\)"):
        check_actions(spec, np.zeros((1, 1, 7)))
    with pytest.raises(ActionWidthError):
        check_actions(spec, np.zeros((2, 6)))
    with pytest.raises(InvalidActionError, match="robot 'ur5': empty action chunk"):
        check_actions(spec, np.zeros((0, 7)))
    bad = np.zeros((3, 7))
    bad[2, 6], bad[1, 3] = np.nan, np.inf
    with pytest.raises(InvalidActionError, match=r"inf at step 1, column 3 \(rx\); 2 non-finite value\(s\) in total"):
        check_actions(spec, bad)


def test_column_names_follow_the_convention():
    assert column_names(get_spec("ur5")) == EE_DELTA_COLUMNS
    xarm = get_spec("xarm7")
    assert column_names(xarm) == (*xarm.arm_joints, "gripper")


def _fake_kin(lower, upper):
    spec = SimpleNamespace(name="fake", arm_joints=("a", "b"))
    return SimpleNamespace(spec=spec, dof=2, lower=np.asarray(lower, float), upper=np.asarray(upper, float))


def test_q_start_tolerance_boundary_clips_inside_and_raises_outside():
    kin = _fake_kin([-1.0, -1.0], [1.0, 1.0])
    q = check_q_start(kin, [1.0 + 0.9e-3, -1.0 - 0.9e-3])  # within the tolerance: clipped to the limits
    assert q.tolist() == [1.0, -1.0]
    assert check_q_start(kin, [[0.5], [0.25]]).tolist() == [0.5, 0.25]  # any shape with dof values
    with pytest.raises(
        ValueError,
        match=r"robot 'fake': q_start joint 1 \(b\) = -1.0011 is outside its limits "
        r"\[-1.0000, 1.0000\]",
    ):
        check_q_start(kin, [0.0, -1.0011])
    with pytest.raises(ValueError, match=r"q_start joint 0 \(a\) = 1.0011"):
        check_q_start(kin, [1.0011, 0.0])
    with pytest.raises(ValueError, match="robot 'fake': q_start needs 2 joint values, got 3"):
        check_q_start(kin, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"robot 'fake': q_start has non-finite values: \[0.0, nan\]"):
        check_q_start(kin, [0.0, np.nan])


# --- the result object ---------------------------------------------------------------------------------
def _result(violations, executable=False) -> ValidationResult:
    counts = {k: sum(v.kind == k for v in violations) for k in KINDS}
    z = np.zeros((1, 3))
    return ValidationResult(
        "ur5", "ee_delta", executable, violations, counts, z, 0.0, z, z, z, np.ones(1, bool), math.inf
    )


def test_result_summary_steps_and_kinds():
    vs = [
        Violation("workspace", 3, None, 1.0, 0.9),
        Violation("joint_velocity", 1, 0, 4.0, 3.0),
        Violation("joint_velocity", 1, 2, 4.0, 3.0),
        Violation("joint_velocity", 0, 2, 4.0, 3.0),
    ]
    r = _result(vs)
    assert r.summary() == "ur5: not executable (joint_velocity=3, workspace=1)"
    assert _result([], executable=True).summary() == "ur5: executable"
    assert r.steps("joint_velocity") == [0, 1] and r.steps("workspace") == [3] and r.steps("unreachable") == []
    assert r.of_kind("workspace") == [vs[0]]
    with pytest.raises(ValueError, match="unknown violation kind 'speed'; known: joint_position, joint_velocity"):
        r.of_kind("speed")


# --- validate_chunk on real robots ---------------------------------------------------------------------
def test_ee_delta_first_tick_is_checked_against_the_start_state():
    # 15 cm in one 0.1 s tick needs 3.6 rad/s at the UR5 shoulder (limit 3.15); 10 cm does not.
    a = ee_rows(4)
    a[0, 0] = 0.15
    res = validate_chunk("ur5", a, check_collision=False)
    assert [(v.kind, v.step, v.joint) for v in res.violations] == [("joint_velocity", 0, 1)]
    assert not res.executable and res.counts["joint_velocity"] == 1
    assert res.violations[0].limit == pytest.approx(3.15) and res.violations[0].value > 3.15
    a[0, 0] = 0.10
    assert validate_chunk("ur5", a, check_collision=False).executable
    later = ee_rows(4)
    later[2, 0] = 0.15
    assert [(v.kind, v.step) for v in validate_chunk("ur5", later, check_collision=False).violations] == [
        ("joint_velocity", 2)
    ]


def test_ee_delta_workspace_margin_default_and_repair():
    kin = kinematics_for("ur5")
    p0, _ = kin.pose(kin.home)
    box = {"lower": (p0 - 1.0).tolist(), "upper": (p0 + np.array([0.105, 1.0, 1.0])).tolist()}
    a = ee_rows(T)
    a[:, 0] = 0.02  # x: +0.02 ... +0.16 from the start
    strict = validate_chunk("ur5", a, workspace=box, workspace_margin=0.0, check_collision=False)
    assert strict.steps("workspace") == [5, 6, 7]  # 0.12, 0.14, 0.16 > 0.105
    default = validate_chunk("ur5", a, workspace=box, check_collision=False)
    assert default.steps("workspace") == [7]  # only 0.16 > 0.105 + 0.05
    v = default.of_kind("workspace")[0]
    assert (v.detail, v.limit) == ("x", pytest.approx(p0[0] + 0.155))
    # Repair clamps the ee targets into the widened box: the executed tool stops at its face.
    assert default.tool_path[:, 0].max() == pytest.approx(p0[0] + 0.155, abs=2e-3)
    np.testing.assert_allclose(default.targets[:, 0], p0[0] + 0.02 * np.arange(1, T + 1), atol=1e-12)
    assert not default.executable and default.reachable.all()
    assert validate_chunk("ur5", a, workspace=box, workspace_margin=0.07, check_collision=False).executable


def test_joint_chunk_report_order_counts_and_q_start():
    kin = kinematics_for("xarm7")
    q = np.tile(kin.home, (3, 1))
    q[1, 3] = kin.upper[3] + 0.01  # step 1: joint 3 past its limit
    q[1, 0] = kin.home[0] + 0.3  # and joint 0 too fast (6 rad/s)
    a = np.column_stack([q, np.ones(3)])
    res = validate_chunk("xarm7", a, check_collision=False)
    kinds = [(v.kind, v.step, v.joint) for v in res.violations]
    assert kinds[:2] == [("joint_position", 1, 3), ("joint_velocity", 1, 0)]
    assert res.counts["joint_position"] == 1 and set(res.counts) == set(KINDS)
    assert res.q_start.tolist() == res.q_path[0].tolist()  # no start state: the path's first row
    with_start = validate_chunk("xarm7", a, kin.home, check_collision=False)
    np.testing.assert_array_equal(with_start.q_start, kin.home)
    assert with_start.min_clearance == math.inf  # collisions not checked
    assert res.repaired.shape == a.shape and res.repaired[:, -1].tolist() == [1.0, 1.0, 1.0]
    assert res.repair_size == pytest.approx(float(np.sqrt(np.mean((res.repaired - a) ** 2))))
    assert res.repair_size > 0


def test_unreachable_limit_is_the_position_tolerance():
    a = ee_rows(3)
    a[1, 0] = 2.0
    res = validate_chunk("ur5", a, position_tolerance=2e-3, check_collision=False)
    u = res.of_kind("unreachable")
    assert [v.step for v in u] == [1, 2] and all(v.limit == 2e-3 for v in u)
    assert u[0].detail.startswith("position error ") and " m, rotation error " in u[0].detail
    assert res.reachable.tolist() == [True, False, False]


def test_gripper_is_carried_and_never_flagged():
    a = ee_rows(3, gripper=0.0)
    a[:, 6] = [0.0, 1.0, 0.25]
    res = validate_chunk("ur5", a, check_collision=False)
    assert res.executable and res.repaired[:, 6].tolist() == [0.0, 1.0, 0.25]
    assert res.convention == "ee_delta" and res.robot == "ur5"


def test_ee_delta_chunk_starts_from_the_given_start_state():
    kin = kinematics_for("ur5")
    q0 = kin.home + np.array([0.1, -0.1, 0.1, 0.0, 0.1, 0.0])
    res = validate_chunk("ur5", ee_rows(3), q0, check_collision=False)
    assert res.executable, res.violations
    np.testing.assert_array_equal(res.q_start, q0)
    np.testing.assert_allclose(res.targets, np.tile(kin.pose(q0)[0], (3, 1)), atol=1e-12)
    np.testing.assert_allclose(res.q_path, np.tile(q0, (3, 1)), atol=1e-6)
