"""Closed-loop scenes: unseen layouts, the expert succeeds, hold does not, success as the labels decide it."""

import dataclasses

import numpy as np
import pytest

from assets.generator.closed_loop import (
    RULES,
    ExpertController,
    HoldController,
    eval_scene,
    eval_scenes,
    scene_success,
    sim_task,
    solved_at_start,
    table_objects,
)
from assets.generator.generator import plan_episode
from assets.generator.scene import TARGET_RADIUS
from assets.generator.tasks import TASK_FAMILIES
from sim_eval.closed_loop import TableWorld, rollout


@pytest.mark.parametrize("robot", ["so101", "pepper_arm"])
def test_the_expert_succeeds_and_hold_fails_on_every_family_of_a_target(robot):
    for scene in eval_scenes(robot, len(TASK_FAMILIES)):
        task = sim_task(scene, render=False)
        expert = rollout(task, ExpertController(scene))
        assert expert.success, (scene.name, expert.reason)
        assert expert.raw_ok_share == 1.0  # the plan keeps every joint under 60 % of its limit
        hold = rollout(task, HoldController(robot))
        assert not hold.success, (scene.name, hold.reason)


def test_the_expert_of_a_slow_end_effector_delta_robot_still_pushes():
    # ur5 runs at 10 Hz: a tick moves the tool several cm; contacts are applied in sub-steps
    scene = eval_scene("ur5", "push", 0)
    assert rollout(sim_task(scene, render=False), ExpertController(scene)).success


def test_scenes_are_reproducible_and_not_the_recordings_layouts():
    from assets.generator.profiles import DefectRates
    from sim_eval.robots.plant import load_robot
    from sim_eval.robots.registry import builtin_robot_names

    a, b = eval_scene("so101", "push", 3), eval_scene("so101", "push", 3)
    np.testing.assert_array_equal(a.layout.obj_xy, b.layout.obj_xy)
    # the recording of the same (seed, robot, family, index) draws from the 4-entry seed sequence
    rng = np.random.default_rng([0, builtin_robot_names().index("so101"), TASK_FAMILIES.index("push"), 3])
    recorded, *_ = plan_episode(load_robot("so101"), "push", rng, DefectRates())
    assert not np.allclose(recorded.obj_xy, a.layout.obj_xy)
    assert eval_scene("so101", "push", 4).layout.obj_xy.tolist() != a.layout.obj_xy.tolist()


def test_solved_at_start_boundary():
    scene = eval_scene("so101", "pick_place", 0)
    inside = dataclasses.replace(scene.layout, goal_xy=scene.layout.obj_xy + [TARGET_RADIUS * 0.999, 0.0])
    edge = dataclasses.replace(scene.layout, goal_xy=scene.layout.obj_xy + [TARGET_RADIUS, 0.0])
    assert solved_at_start(inside) and not solved_at_start(edge)
    assert not solved_at_start(eval_scene("so101", "push", 0).layout)  # directional tasks start unsolved


def test_a_cube_still_held_over_the_plate_is_not_placed():
    layout = eval_scene("so101", "pick_place", 0).layout
    world = TableWorld.of(RULES, table_objects(layout))
    world.objects[layout.obj].position[:2] = layout.goal_xy
    assert scene_success(layout, world) == (True, "ends on the plate")
    world.held = layout.obj
    assert scene_success(layout, world) == (False, "still held at the end")


def test_the_horizon_gives_the_expert_half_again_its_plan_and_a_second():
    scene = eval_scene("pepper_arm", "relocate", 0)
    assert scene.horizon == int(np.ceil((1.5 * scene.plan.duration + 1.0) * 12.0))
