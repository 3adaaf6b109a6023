"""The visible-outcome rule on its boundaries (on the plate's rim, a third of the way, 60 degrees off),
and injected wrong placements that the rule calls failures with their margins."""

from __future__ import annotations

import numpy as np
import pytest

from assets.generator.outcome import (
    HARDLY_MOVED,
    MARGIN_DEG,
    MARGIN_PROGRESS,
    PLATE_MARGIN_M,
    WRONG_WAY_DEG,
    outcome,
    wrong_goal,
)
from assets.generator.scene import CUBE_SIZE, TARGET_RADIUS

START, GOAL = np.array([0.4, 0.1]), np.array([0.4, 0.3])  # intended: 0.2 m to the left (+y)


def _at(progress: float, angle_deg: float) -> np.ndarray:
    a = np.radians(angle_deg)
    return START + progress * 0.2 * np.array([np.sin(a), np.cos(a)])


def test_pick_and_place_is_on_the_plate_or_not():
    plate = np.zeros(2)  # at the origin, so that the rim's distance is exactly TARGET_RADIUS
    inside = outcome(START, plate, plate + [TARGET_RADIUS * 0.999, 0.0], plate_xy=plate)
    assert inside.success and inside.reason == "ends on the plate"
    rim = outcome(START, plate, plate + [0.0, TARGET_RADIUS], plate_xy=plate)  # on the rim: not on the plate
    assert not rim.success and rim.reason == "ends off the plate"
    assert rim.plate_distance_m == pytest.approx(TARGET_RADIUS)


@pytest.mark.parametrize(
    ("progress", "angle", "success", "reason"),
    [
        (1.0, 0.0, True, "moved the instructed way"),
        (0.5, WRONG_WAY_DEG - 1e-6, True, "moved the instructed way"),
        (0.5, WRONG_WAY_DEG + 1e-6, False, "moved the wrong way"),  # from 60 degrees off: the wrong way
        (1.0, 180.0, False, "moved the wrong way"),
        (HARDLY_MOVED * 1.001, 0.0, True, "moved the instructed way"),
        (HARDLY_MOVED * 0.999, 0.0, False, "hardly moved"),
        (0.0, 0.0, False, "hardly moved"),
        (0.2, 170.0, False, "hardly moved"),  # too short to have a direction worth judging
    ],
)
def test_directional_boundaries(progress, angle, success, reason):
    got = outcome(START, GOAL, _at(progress, angle))
    assert (got.success, got.reason) == (success, reason)
    assert got.progress == pytest.approx(progress, abs=1e-9)
    if reason != "hardly moved":
        assert got.angle_deg == pytest.approx(angle, abs=1e-6)


def test_a_goal_at_the_start_is_an_error():
    with pytest.raises(ValueError, match="goal away from the object's start"):
        outcome(START, START, GOAL)


def test_the_record_is_json_ready_and_names_the_reason():
    d = outcome(START, GOAL, _at(0.5, 90.0)).as_dict()
    assert d == {"success": False, "reason": "moved the wrong way", "angle_deg": 90.0, "progress": 0.5}


def test_injected_wrong_placements_fail_with_their_margin():
    rng = np.random.default_rng(0)
    kinds = set()
    for _ in range(2000):
        g = wrong_goal(rng, START, GOAL)
        got = outcome(START, GOAL, g)
        assert not got.success
        kinds.add(got.reason)
        if got.reason == "hardly moved":
            assert got.progress <= HARDLY_MOVED - MARGIN_PROGRESS + 1e-9
        else:
            assert got.angle_deg >= WRONG_WAY_DEG + MARGIN_DEG - 1e-6
            assert 0.8 - 1e-9 <= got.progress <= 1.2 + 1e-9
    assert kinds == {"hardly moved", "moved the wrong way"}
    plate = np.array([0.5, -0.2])
    for _ in range(500):
        g = wrong_goal(rng, START, plate, plate_xy=plate)
        d = np.linalg.norm(g - plate)
        assert d >= TARGET_RADIUS + CUBE_SIZE / 2 + PLATE_MARGIN_M - 1e-12  # the whole cube clear of the rim
        assert not outcome(START, plate, g, plate_xy=plate).success
