"""Retargeting decisions on their boundaries: the scale's bounds, anchors on the box faces, option checks."""

from __future__ import annotations

import numpy as np
import pytest

from sim_eval.retarget import DEFAULT_FIT_MARGIN_M, fit_scale, is_compatible, retarget, retarget_chunk, task_family
from sim_eval.robots.registry import UnknownRobotError
from sim_eval.validation import kinematics_for

LO, HI = -np.ones(3) * 0.1, np.ones(3) * 0.2


def deltas(*rows) -> np.ndarray:
    return np.array(rows, dtype=float)


# --- fit_scale --------------------------------------------------------------------------------
def test_fit_scale_never_raises_the_requested_scale_and_never_goes_below_zero():
    small = deltas([0.01, 0.0, 0.0])
    assert fit_scale(np.zeros(3), small, LO, HI, 0.3) == 0.3  # room for 20x: the request stands
    assert fit_scale(np.zeros(3), small, LO, HI, 2.0) == 2.0
    assert fit_scale(np.zeros(3), small, LO, HI, -0.5) == 0.0  # the lower bound holds whatever comes in
    assert fit_scale(np.zeros(3), deltas([0.0, 0.0, 0.0]), LO, HI, 1.0) == 1.0  # no motion: nothing to fit


def test_fit_scale_uses_each_side_of_the_box():
    assert fit_scale(np.zeros(3), deltas([0.5, 0.0, 0.0]), LO, HI, 1.0) == pytest.approx(0.4)  # upper x
    assert fit_scale(np.zeros(3), deltas([-0.5, 0.0, 0.0]), LO, HI, 1.0) == pytest.approx(0.2)  # lower x
    assert fit_scale(np.zeros(3), deltas([0.0, 0.0, -0.2]), LO, HI, 1.0) == pytest.approx(0.5)  # lower z
    # The tightest row and axis wins.
    rows = deltas([0.1, 0.0, 0.0], [0.0, 0.4, 0.0], [0.0, 0.0, -0.25])
    assert fit_scale(np.zeros(3), rows, LO, HI, 1.0) == pytest.approx(0.4)  # z: 0.1 / 0.25


def test_fit_scale_anchor_on_a_face_and_outside_the_box():
    on_upper = np.array([0.2, 0.0, 0.0])
    assert fit_scale(on_upper, deltas([0.1, 0.0, 0.0]), LO, HI, 1.0) == 0.0  # no room at all
    assert fit_scale(on_upper, deltas([-0.1, 0.0, 0.0]), LO, HI, 1.0) == 1.0  # moving inwards is free
    on_lower = np.array([-0.1, 0.0, 0.0])
    assert fit_scale(on_lower, deltas([-0.1, 0.0, 0.0]), LO, HI, 1.0) == 0.0
    outside = np.array([0.5, 0.0, -0.5])  # x and z outside: those axes do not constrain
    assert fit_scale(outside, deltas([1.0, 0.0, -1.0]), LO, HI, 1.0) == 1.0
    assert fit_scale(outside, deltas([1.0, 0.5, -1.0]), LO, HI, 1.0) == pytest.approx(0.4)  # y still does


def test_fit_scale_ignores_motion_below_a_picometre():
    on_upper = np.array([0.2, 0.0, 0.0])
    assert fit_scale(on_upper, deltas([1e-13, 0.0, 0.0]), LO, HI, 1.0) == 1.0
    assert fit_scale(on_upper, deltas([2e-12, 0.0, 0.0]), LO, HI, 1.0) == 0.0
    on_lower = np.array([-0.1, 0.0, 0.0])
    assert fit_scale(on_lower, deltas([-1e-13, 0.0, 0.0]), LO, HI, 1.0) == 1.0
    assert fit_scale(on_lower, deltas([-2e-12, 0.0, 0.0]), LO, HI, 1.0) == 0.0


# --- task families --------------------------------------------------------------------------------
def test_task_family_normalises_and_rejects():
    assert task_family("  Pick_Place\n") == "pick_place"
    for bad in ("", "   ", None, 3):
        with pytest.raises(ValueError, match="task family must be a non-empty string"):
            task_family(bad)


def test_is_compatible_checks_robots_before_families():
    a = np.zeros((4, 7))
    with pytest.raises(UnknownRobotError):
        is_compatible(a, "ur5", "push", "atlas", "pick")
    with pytest.raises(UnknownRobotError):
        is_compatible(a, "atlas", "push", "ur5", "pick")
    assert is_compatible(a, "ur5", "push", "panda", "pick") is False  # different families: no retarget needed


# --- retarget options -------------------------------------------------------------------------------
def ee_motion(dx: float, n: int = 6) -> np.ndarray:
    a = np.zeros((n, 7))
    a[:, 0], a[:, 6] = dx, 1.0
    return a


@pytest.mark.parametrize("scale", [0.0, -0.1, float("nan"), float("inf"), "big", None])
def test_retarget_rejects_bad_scales(scale):
    with pytest.raises(ValueError, match="scale must be a positive number or 'reach'"):
        retarget(ee_motion(0.01), "ur5", "panda", scale=scale)


def test_retarget_rejects_bad_orientation_option():
    with pytest.raises(ValueError, match="orientation must be True, False or 'auto'"):
        retarget(ee_motion(0.01), "ur5", "panda", orientation="yes")


def test_requested_scale_is_applied_about_the_anchor():
    res = retarget(ee_motion(0.01), "ur5", "panda", scale=0.5, fit_workspace=False)
    assert res.scale == 0.5 and DEFAULT_FIT_MARGIN_M == 0.02
    np.testing.assert_allclose(res.targets_b - res.anchor_b, 0.5 * (res.source.tool_path - res.anchor_a), atol=1e-12)
    np.testing.assert_allclose(res.targets_b[-1] - res.anchor_b, [0.03, 0.0, 0.0], atol=1e-3)
    assert res.orientation is True and res.ok
    assert res.actions.shape == (6, 8) and res.actions[:, -1].tolist() == [1.0] * 6


def test_reach_scale_is_the_ratio_of_the_descriptors_reach():
    from sim_eval.robots.descriptor import descriptor_for

    res = retarget(ee_motion(0.005), "ur5", "panda", scale="reach", fit_workspace=False)
    expected = descriptor_for("panda").workspace["p95_reach"] / descriptor_for("ur5").workspace["p95_reach"]
    assert res.scale == pytest.approx(expected)


def test_explicit_orientation_off_and_start_state():
    home_p = kinematics_for("panda").home
    res = retarget(ee_motion(0.01), "ur5", "panda", q_start_b=home_p, orientation=False)
    assert res.orientation is False
    np.testing.assert_array_equal(res.q_start_b, home_p)
    np.testing.assert_allclose(res.anchor_b, kinematics_for("panda").pose(home_p)[0])
    chunk = retarget_chunk(ee_motion(0.01), "ur5", "panda", q_start_b=home_p, orientation=False)
    np.testing.assert_allclose(chunk, res.actions)


def test_ok_needs_every_tick_reached_and_a_clean_validation():
    big = ee_motion(0.3, n=4)  # 1.2 m forward: beyond the panda
    res = retarget(big, "ur5", "panda", fit_workspace=False, check_collision=False)
    assert res.ik_failures and not res.ok
    assert res.ik_failures == sorted(res.ik_failures) and res.ik_failures[-1] == 3
    # IK reaches every tick, but B's validation (here against a tiny box) does not pass: not ok either.
    tiny = {"lower": [-0.01] * 3, "upper": [0.01] * 3}
    boxed = retarget(ee_motion(0.01), "ur5", "panda", workspace=tiny, workspace_margin=0.0, check_collision=False)
    assert boxed.ik_failures == [] and boxed.validation.counts["workspace"] == 6
    assert not boxed.validation.executable and not boxed.ok
