"""Closed-loop evaluation scenes of the built-in tasks: layouts no recorded episode used, the scripted
expert and hold as controllers, and success by the labels' rule.

A scene is drawn the way the generator draws an episode (``generator.plan_episode``: a layout the
expert can execute without self-collision), but from a random stream of its own: the seed sequence
``(seed, robot, family, index, EVAL_STREAM)`` is one no recording is generated from, so no
training, memory-bank or test episode shares a layout with an evaluation scene. No defect is
injected: the expert is meant to succeed.

``sim_task`` turns a scene into a ``sim_eval.closed_loop.SimTask``: the generator's table and
objects (``scene.scene_for``), contact rules sized from the generator's objects, a time limit of
``HORIZON_FACTOR`` times the expert's own plan plus ``HORIZON_SLACK_S``, and success as the labels
decide it (``outcome.outcome``) with the object released (a cube still in the gripper above the
plate has not been placed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from assets.generator.expert import Plan, evaluate_plan
from assets.generator.generator import plan_episode
from assets.generator.outcome import outcome
from assets.generator.profiles import DefectRates
from assets.generator.scene import CUBE_SIZE, TOOL_LENGTH
from assets.generator.tasks import TASK_FAMILIES, Layout
from sim_eval.closed_loop import CUBE, PLATE, STICK, ContactRules, SimTask, TableObject, TableWorld
from sim_eval.robots.registry import builtin_robot_names, get_spec

EVAL_STREAM = 0x5CE7E  # the seed-sequence entry that sets evaluation scenes apart from recordings
MAX_DRAWS = 20
HORIZON_FACTOR = 1.5
HORIZON_SLACK_S = 1.0
NO_DEFECTS = DefectRates(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
CUBE_REST_Z, PLATE_REST_Z, STICK_REST_Z = CUBE_SIZE / 2, 0.002, 0.01

# Sized so that the scripted expert's episodes come out as the generator records them: a push starts
# with the tool CUBE_SIZE / 2 + 0.02 behind the cube (tasks.waypoints_for), a grasp lies within
# CUBE_SIZE * 0.6 of the centre (generator._object_tracks), the stick is 2 cm thick.
RULES = ContactRules(
    grasp_radius=CUBE_SIZE * 0.6,
    grasp_height=CUBE_SIZE,
    push_height=CUBE_SIZE,
    pusher_radius=CUBE_SIZE / 2 + 0.02,
    stick_radius=CUBE_SIZE / 2 + 0.01,
    stick_half_length=TOOL_LENGTH / 2,
    rest_height={CUBE: CUBE_REST_Z, PLATE: PLATE_REST_Z, STICK: STICK_REST_Z},
)


@dataclass
class EvalScene:
    robot: str
    family: str
    index: int
    layout: Layout
    plan: Plan  # the scripted expert's
    q_start: np.ndarray
    rate_hz: float

    @property
    def name(self) -> str:
        return f"{self.robot}-{self.family}-eval{self.index:03d}"

    @property
    def horizon(self) -> int:
        return int(math.ceil((HORIZON_FACTOR * self.plan.duration + HORIZON_SLACK_S) * self.rate_hz))


def eval_rng(seed: int, robot: str, family: str, index: int) -> np.random.Generator:
    return np.random.default_rng(
        [seed, builtin_robot_names().index(robot), TASK_FAMILIES.index(family), index, EVAL_STREAM]
    )


def solved_at_start(layout: Layout) -> bool:
    """The labels' rule already calls the untouched table a success (a small robot's plate can be drawn
    under the cube: ``tasks.sample_layout`` gives up looking for a distant one after 50 draws)."""
    plate = layout.goal_xy if layout.target else None
    return bool(plate is not None and outcome(layout.obj_xy, layout.goal_xy, layout.obj_xy, plate).success)


def eval_scene(robot: str, family: str, index: int, seed: int = 0) -> EvalScene:
    """One scene; a layout that is solved before the robot moves is drawn again (from the same stream)."""
    from sim_eval.robots.plant import load_robot

    r = load_robot(robot)
    rng = eval_rng(seed, robot, family, index)
    for _ in range(MAX_DRAWS):
        layout, _, plan, _, _ = plan_episode(r, family, rng, NO_DEFECTS)
        if not solved_at_start(layout):
            return EvalScene(robot, family, index, layout, plan, r.home.copy(), float(get_spec(robot).control_rate_hz))
    raise ValueError(f"{robot} {family}: no evaluation layout that is unsolved at the start in {MAX_DRAWS} draws")


def eval_scenes(robot: str, n: int, seed: int = 0, families: tuple[str, ...] = TASK_FAMILIES) -> list[EvalScene]:
    """``n`` scenes of ``robot``, the families taken in turn (scene i: family i mod len, index i // len)."""
    return [eval_scene(robot, families[i % len(families)], i // len(families), seed) for i in range(n)]


def table_objects(layout: Layout) -> list[TableObject]:
    out = [TableObject(layout.obj, CUBE, np.array([*layout.obj_xy, CUBE_REST_Z]))]
    if layout.target:
        out.append(TableObject(layout.target, PLATE, np.array([*layout.goal_xy, PLATE_REST_Z])))
    if layout.tool_xy is not None:
        out.append(TableObject("tool", STICK, np.array([*layout.tool_xy, STICK_REST_Z])))
    return out


def scene_success(layout: Layout, world: TableWorld) -> tuple[bool, str]:
    """The labels' rule (``outcome.outcome``) on where the object ended, which must not be held."""
    if world.held == layout.obj:
        return False, "still held at the end"
    final = world.objects[layout.obj].position[:2]
    seen = outcome(layout.obj_xy, layout.goal_xy, final, layout.goal_xy if layout.target else None)
    return seen.success, seen.reason


def sim_task(scene: EvalScene, render: bool = True) -> SimTask:
    render_fn = None
    if render:
        from pydrake.math import RigidTransform

        from assets.generator.scene import scene_for

        renderer = scene_for(scene.robot)

        def render_fn(q, g, positions):
            return renderer.render(q, g, {n: RigidTransform(np.asarray(p, float)) for n, p in positions.items()})

    return SimTask(
        robot=scene.robot,
        q_start=scene.q_start,
        objects=table_objects(scene.layout),
        instruction=scene.layout.instruction,
        horizon=scene.horizon,
        rules=RULES,
        success=lambda world: scene_success(scene.layout, world),
        render=render_fn,
        name=scene.name,
    )


class ExpertController:
    """The scripted expert on a scene: it tracks its own plan, one control tick ahead. A joint-position
    robot is commanded the plan's next configuration; an end-effector-delta robot the step from its
    current tool pose to the plan's next one (so it corrects what execution did)."""

    needs_camera = False

    def __init__(self, scene: EvalScene):
        from sim_eval.kinematics import kinematics_for

        self.scene, self.kin = scene, kinematics_for(scene.robot)
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def select_action(self, observation) -> np.ndarray:
        from sim_eval.kinematics import matrix_to_rotvec

        self.k += 1
        nxt = evaluate_plan(self.scene.plan, np.array([self.k / self.scene.rate_hz]))
        q_next, g_next = nxt.q[0], float(nxt.gripper[0])
        if self.kin.spec.action_convention == "joint_position":
            return np.concatenate([q_next, [g_next]])
        p, R = self.kin.pose(np.asarray(observation["observation.state"], float))
        p_next, R_next = self.kin.pose(q_next)
        return np.concatenate([p_next - p, matrix_to_rotvec(R_next @ R.T), [g_next]])


class HoldController:
    """Nothing learned: the arm keeps its configuration (or commands no tool motion) and the gripper
    its opening, every tick."""

    needs_camera = False

    def __init__(self, robot: str):
        self.spec = get_spec(robot)

    def reset(self) -> None:
        pass

    def select_action(self, observation) -> np.ndarray:
        g = float(np.asarray(observation.get("observation.gripper", [1.0]), float).reshape(-1)[0])
        if self.spec.action_convention == "joint_position":
            return np.concatenate([np.asarray(observation["observation.state"], float), [g]])
        return np.concatenate([np.zeros(6), [g]])
