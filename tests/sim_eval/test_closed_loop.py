"""The closed-loop simulator: contact rules on their boundaries, execution through the validator's
clipping and rate limits, the lazy camera, and the Wilson interval."""

import math

import numpy as np
import pytest

from sim_eval.closed_loop import (
    CUBE,
    PLATE,
    STICK,
    ContactRules,
    Observation,
    SimTask,
    TableObject,
    TableWorld,
    closest_on_segment,
    execute_row,
    push_out,
    rollout,
    substeps,
    wilson_interval,
)

RULES = ContactRules(
    grasp_radius=0.024,
    grasp_height=0.04,
    push_height=0.04,
    pusher_radius=0.04,
    stick_radius=0.03,
    stick_half_length=0.11,
    rest_height={CUBE: 0.02, PLATE: 0.002, STICK: 0.01},
)


def world(*objects, gripper=1.0):
    return TableWorld.of(RULES, list(objects), gripper=gripper)


def cube(x=0.4, y=0.0):
    return TableObject("cube_red", CUBE, np.array([x, y, 0.02]))


# --- push_out -------------------------------------------------------------------------------------
def test_push_out_moves_an_overlapping_centre_to_the_radius_along_the_normal():
    out = push_out(np.array([0.03, 0.0]), np.zeros(2), 0.04)
    np.testing.assert_allclose(out, [0.04, 0.0])


def test_push_out_leaves_a_centre_exactly_at_the_radius():
    c = np.array([0.0, 0.04])
    np.testing.assert_array_equal(push_out(c, np.zeros(2), 0.04), c)


def test_closest_on_segment_clamps_to_the_ends():
    a, b = np.array([0.0, 0.0]), np.array([1.0, 0.0])
    np.testing.assert_allclose(closest_on_segment(np.array([0.5, 0.3]), a, b), [0.5, 0.0])
    np.testing.assert_allclose(closest_on_segment(np.array([1.7, 0.3]), a, b), [1.0, 0.0])


# --- grasp and release ----------------------------------------------------------------------------
def test_closing_low_over_a_cube_grasps_it_and_it_follows_the_tool():
    w = world(cube())
    w.step(np.array([0.41, 0.0, 0.02]), 0.49)  # closes below 0.5, 1 cm off centre, below 4 cm
    assert w.held == "cube_red"
    w.step(np.array([0.41, 0.1, 0.15]), 0.0)
    np.testing.assert_allclose(w.objects["cube_red"].position, [0.40, 0.1, 0.15])


def test_an_opening_of_exactly_the_threshold_is_not_closed():
    w = world(cube())
    w.step(np.array([0.4, 0.0, 0.02]), 0.5)
    assert w.held is None


@pytest.mark.parametrize(
    "tool, held",
    [
        ((0.4 + 0.024, 0.0, 0.02), None),  # exactly at the grasp radius: missed
        ((0.4 + 0.0239, 0.0, 0.02), "cube_red"),
        ((0.4, 0.0, 0.04), None),  # exactly at the grasp height: too high
        ((0.4, 0.0, 0.0399), "cube_red"),
    ],
)
def test_grasp_radius_and_height_boundaries(tool, held):
    w = world(cube())
    w.step(np.array(tool), 0.0)
    assert w.held == held


def test_a_gripper_that_was_already_closed_does_not_grasp():
    w = world(cube(), gripper=0.0)
    w.step(np.array([0.4, 0.0, 0.02]), 0.0)
    assert w.held is None


def test_opening_releases_the_cube_onto_the_table_where_it_is():
    w = world(cube())
    w.step(np.array([0.4, 0.0, 0.02]), 0.0)
    w.step(np.array([0.5, 0.1, 0.03]), 0.0)
    w.step(np.array([0.5, 0.1, 0.03]), 0.6)
    assert w.held is None
    np.testing.assert_allclose(w.objects["cube_red"].position, [0.5, 0.1, 0.02])


# --- pushing ----------------------------------------------------------------------------------------
def test_a_closed_low_tool_pushes_the_cube_and_an_open_one_straddles_it():
    w = world(cube(), gripper=0.0)
    w.step(np.array([0.37, 0.0, 0.02]), 0.0)  # 3 cm from the centre, radius 4 cm
    np.testing.assert_allclose(w.objects["cube_red"].position[:2], [0.41, 0.0])
    w2 = world(cube())
    w2.step(np.array([0.37, 0.0, 0.02]), 1.0)
    np.testing.assert_allclose(w2.objects["cube_red"].position[:2], [0.4, 0.0])


def test_a_tool_at_the_push_height_passes_over_the_cube():
    w = world(cube(), gripper=0.0)
    w.step(np.array([0.39, 0.0, 0.04]), 0.0)
    np.testing.assert_allclose(w.objects["cube_red"].position[:2], [0.4, 0.0])


def test_a_held_low_stick_sweeps_the_cube_sideways():
    stick = TableObject("tool", STICK, np.array([0.3, 0.05, 0.01]))
    w = world(cube(0.4, 0.0), stick)
    w.step(np.array([0.3, 0.05, 0.01]), 0.0)  # grasp the stick at its middle
    assert w.held == "tool"
    w.step(np.array([0.3, 0.02, 0.03]), 0.0)  # the stick's axis 2 cm beside the cube: pushed to 3 cm
    np.testing.assert_allclose(w.objects["cube_red"].position[:2], [0.4, -0.01], atol=1e-9)
    w.step(np.array([0.3, 0.02, 0.2]), 0.0)  # lifted: no contact
    w.step(np.array([0.3, -0.05, 0.2]), 0.0)
    np.testing.assert_allclose(w.objects["cube_red"].position[:2], [0.4, -0.01], atol=1e-9)


def test_plates_never_move():
    plate = TableObject("target_blue", PLATE, np.array([0.4, 0.0, 0.002]))
    w = world(plate, gripper=0.0)
    w.step(np.array([0.39, 0.0, 0.01]), 0.0)
    np.testing.assert_allclose(w.objects["target_blue"].position, [0.4, 0.0, 0.002])


# --- execution ------------------------------------------------------------------------------------
def test_a_joint_target_inside_the_limits_and_speeds_is_executed_as_commanded():
    q = np.zeros(5)
    row = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.3])  # 0.1 rad in one tick of 30 Hz: 3 rad/s < 10
    ex = execute_row("so101", q, row)
    np.testing.assert_allclose(ex.q, row[:5])
    assert ex.raw_ok and ex.gripper == pytest.approx(0.3)


def test_a_target_beyond_the_limit_is_clipped_and_counted_as_not_executable():
    q = np.array([1.9, 0.0, 0.0, 0.0, 0.0])
    ex = execute_row("so101", q, np.array([2.5, 0.0, 0.0, 0.0, 0.0, 1.7]))
    assert not ex.raw_ok
    assert ex.q[0] == pytest.approx(1.91986)  # the upper limit, within one tick's reach
    assert ex.gripper == 1.0  # openings clip to [0, 1]


def test_a_step_faster_than_the_velocity_limit_is_scaled_to_the_safety_share():
    ex = execute_row("so101", np.zeros(5), np.array([1.0, 0.5, 0.0, 0.0, 0.0, 1.0]))
    assert not ex.raw_ok
    step = 0.95 * 10.0 / 30.0  # VELOCITY_SAFETY * limit / rate
    np.testing.assert_allclose(ex.q[:2], [step, step / 2])  # the direction is kept


def test_a_row_of_the_wrong_width_names_the_robot():
    with pytest.raises(ValueError, match="so101: an action row must be 6 finite numbers"):
        execute_row("so101", np.zeros(5), np.zeros(5))


def test_substeps_bound_the_tool_step_and_end_on_the_target():
    from sim_eval.kinematics import kinematics_for

    kin = kinematics_for("so101")
    q0, q1 = np.zeros(5), np.array([0.6, 0.3, 0.0, 0.0, 0.0])
    steps = substeps(kin, q0, 1.0, kin.pose(q0)[0], q1, 0.0, 0.005)
    dist = np.linalg.norm(kin.pose(q1)[0] - kin.pose(q0)[0])
    assert len(steps) == math.ceil(dist / 0.005)
    np.testing.assert_allclose(steps[-1][0], q1)
    assert steps[-1][1] == 0.0


# --- the loop -------------------------------------------------------------------------------------
class _Still:
    def __init__(self, look: bool):
        self.look, self.calls = look, 0

    def reset(self):
        self.calls = 0

    def select_action(self, obs):
        self.calls += 1
        if self.look:
            assert obs["observation.images.rgb"].shape == (2, 2, 3)
        return np.concatenate([obs["observation.state"], [1.0]])


def _task(render):
    return SimTask(
        robot="so101",
        q_start=np.zeros(5),
        objects=[cube()],
        instruction="push the red cube forward",
        horizon=4,
        rules=RULES,
        success=lambda w: (bool(w.objects["cube_red"].position[0] > 0.5), "moved"),
        render=render,
        name="t",
    )


def test_the_camera_renders_only_when_the_controller_reads_it():
    calls = []

    def render(q, g, positions):
        calls.append(1)
        return np.zeros((2, 2, 3), np.uint8)

    blind = rollout(_task(render), _Still(look=False))
    assert blind.frames_rendered == 0 and not calls and blind.raw_ok_share == 1.0 and not blind.success
    seeing = rollout(_task(render), _Still(look=True))
    assert seeing.frames_rendered == 4 and len(calls) == 4


def test_the_observation_lists_the_camera_key_before_it_is_rendered():
    obs = Observation({"task": "x"}, "observation.images.rgb", lambda: np.ones((1, 1, 3), np.uint8))
    assert "observation.images.rgb" in obs and "observation.images.rgb" in obs.keys()
    assert obs.rendered == 0
    assert obs.get("observation.images.rgb").sum() == 3 and obs.rendered == 1


# --- Wilson -----------------------------------------------------------------------------------------
def test_wilson_interval_known_values():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == 1.0  # exactly: a plot's error bar must not go negative
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
