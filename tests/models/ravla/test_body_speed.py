"""The body clock: a body's speed capability from its real Drake model and limits, the log-log pace
model fitted on source bodies (its line, the clamp at the sources' range, a body with data keeping its
own pace), the statistics that carry it, and a window's tool targets and decoding on the body's clock."""

from __future__ import annotations

import numpy as np
import pytest

from assets.core.feature_keys import EE_POSE
from assets.windows.prepare import EpisodeArrays
from models.ravla.body_speed import (
    BODY_CLOCK_KEY,
    DIRECTIONS,
    MOVING_REACH_PER_S,
    SpeedModel,
    body_capability,
    clock_factor,
    moving_speed,
    speed_capability,
    with_body_clock,
)
from sim_eval.kinematics import kinematics_for
from sim_eval.robots.descriptor import descriptor_for


def test_directions_are_26_unit_vectors_in_opposite_pairs():
    assert DIRECTIONS.shape == (26, 3)
    np.testing.assert_allclose(np.linalg.norm(DIRECTIONS, axis=1), 1.0)
    for d in DIRECTIONS:  # the set is symmetric: the median does not favour a side
        assert np.isclose(DIRECTIONS, -d).all(1).any()


def test_capability_scales_with_the_velocity_limits_and_inversely_with_reach(monkeypatch):
    kin = kinematics_for("panda")
    q = kin.home
    base = speed_capability("panda", q, 1.0)
    assert base > 0
    assert speed_capability("panda", q, 2.0) == pytest.approx(base / 2)
    monkeypatch.setattr(kin, "velocity", kin.velocity * 3.0)
    assert speed_capability("panda", q, 1.0) == pytest.approx(3.0 * base)


def test_capability_is_the_binding_joint_at_its_limit():
    """Moving at the capability along a direction whose binding joint is the median's, that joint
    reaches exactly its limit (the definition, checked on the real Jacobian)."""
    kin = kinematics_for("xarm7")
    q = kin.home
    J = kin.jacobian(q)[3:]
    dq = np.linalg.pinv(J) @ DIRECTIONS.T
    per_dir = 1.0 / (np.abs(dq) / kin.velocity[:, None]).max(0)  # m/s at which the first joint saturates
    assert speed_capability("xarm7", q, 1.0) == pytest.approx(np.median(per_dir))
    k = int(np.argsort(per_dir)[len(per_dir) // 2])
    ratio = np.abs(dq[:, k] * per_dir[k]) / kin.velocity
    assert ratio.max() == pytest.approx(1.0)


def test_body_capability_orders_bodies_by_their_joints():
    # kinova's joints are about a third as fast as panda's, over a similar reach
    assert body_capability("kinova") < 0.5 * body_capability("panda")
    reach = float(descriptor_for("so101").workspace["p95_reach"])
    assert body_capability("so101") == pytest.approx(speed_capability("so101", kinematics_for("so101").home, reach))


def test_speed_model_fits_the_log_log_line_and_predicts_new_bodies():
    m = SpeedModel.fit({"a": 0.1, "b": 0.4}, {"a": 1.0, "b": 4.0})
    assert m.slope == pytest.approx(1.0)
    assert m.intercept == pytest.approx(np.log(0.1))
    assert m.reference == pytest.approx(0.2)  # geometric mean of the sources' paces
    assert m.pace("a") == 0.1  # a body with data keeps its own pace
    assert m.pace("new", capability=2.0) == pytest.approx(0.2)
    assert m.time_factor("new", capability=2.0) == pytest.approx(1.0)
    assert m.time_factor("new", capability=0.5) == pytest.approx(0.25)
    # outside the sources' range: extrapolated, or held at the range's ends when clamped
    assert m.pace("new", capability=16.0) == pytest.approx(1.6)
    c = SpeedModel.fit({"a": 0.1, "b": 0.4}, {"a": 1.0, "b": 4.0}, clamp=True)
    assert c.pace("new", capability=16.0) == pytest.approx(0.4)
    assert c.pace("new", capability=0.25) == pytest.approx(0.1)
    assert c.pace("new", capability=4.0) == pytest.approx(0.4)  # the boundary itself is inside


def test_speed_model_of_one_body_or_equal_capabilities_has_no_slope():
    with pytest.raises(ValueError, match="at least one source body"):
        SpeedModel.fit({}, {})
    one = SpeedModel.fit({"a": 0.1}, {"a": 1.0})
    assert one.slope == 0.0 and one.time_factor("new", capability=50.0) == pytest.approx(1.0)
    m = SpeedModel.fit({"a": 0.1, "b": 0.4}, {"a": 2.0, "b": 2.0})
    assert m.slope == 0.0
    assert m.pace("new", capability=9.0) == pytest.approx(0.2)


def test_speed_model_round_trips_through_a_dict():
    m = SpeedModel.fit({"a": 0.1, "b": 0.3, "c": 0.5}, {"a": 0.5, "b": 2.0, "c": 3.0}, clamp=True)
    assert m.reference == pytest.approx((0.1 * 0.3 * 0.5) ** (1 / 3))  # geometric mean, not the median (0.3)
    assert SpeedModel.from_dict(m.to_dict()) == m


def _moving(robot: str, speed_reach_per_s: float, rest_ticks: int, T: int = 30):
    """An episode of ``robot`` whose tool moves along x at ``speed`` (reach/s) after ``rest_ticks`` at rest."""
    d = descriptor_for(robot)
    step = speed_reach_per_s * float(d.workspace["p95_reach"]) / d.control_rate_hz
    x = np.concatenate([np.zeros(rest_ticks), step * np.arange(1, T - rest_ticks + 1)])
    pose = np.column_stack([0.4 + x, np.full(T, 0.1), np.full(T, 0.2), np.tile([1, 0, 0, 0], (T, 1))])
    return EpisodeArrays(f"{robot}/ep0", robot, 0, d.action_convention, {EE_POSE: pose})


def test_moving_speed_is_the_median_over_moving_ticks_only():
    speeds = moving_speed([_moving("panda", 0.3, rest_ticks=20), _moving("ur5", 0.5, rest_ticks=5)])
    assert speeds["panda"] == pytest.approx(0.3)
    assert speeds["ur5"] == pytest.approx(0.5)


def test_moving_speed_threshold_is_strict():
    """A tool creeping just under the rest threshold is at rest (the robot has no moving tick); just over, moving."""
    assert moving_speed([_moving("panda", MOVING_REACH_PER_S * (1 - 1e-9), rest_ticks=0)]) == {}
    assert moving_speed([_moving("panda", MOVING_REACH_PER_S * 1.01, rest_ticks=0)])["panda"] == pytest.approx(
        MOVING_REACH_PER_S * 1.01
    )


def test_statistics_carry_the_source_clock_without_changing_the_rest():
    stats = {"groups": {"x": 1}}
    out = with_body_clock(stats, [_moving("panda", 0.3, 5), _moving("xarm7", 0.45, 5)])
    assert BODY_CLOCK_KEY not in stats and out["groups"] == stats["groups"]
    m = SpeedModel.from_dict(out[BODY_CLOCK_KEY])
    assert m.measured == pytest.approx({"panda": 0.3, "xarm7": 0.45})
    assert clock_factor(out, "panda") == pytest.approx(0.3 / np.sqrt(0.3 * 0.45))
    assert clock_factor(stats, "panda") == 1.0  # statistics without a clock: wall seconds
    assert with_body_clock(stats, [_moving("panda", 0.0, 5)]) == stats  # no moving source tool: no clock
    # a body without data is predicted from its capability, which for so101's fast joints is a fast clock
    assert clock_factor(out, "so101") > clock_factor(out, "kinova")
