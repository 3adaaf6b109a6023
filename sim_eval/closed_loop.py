"""Closed-loop rollouts in Drake: a controller acts every control tick, the robot executes what it
commanded through the validator's clipping and rate limits, and the objects on the table respond.

The loop (``rollout``) is generic: a ``SimTask`` says where the robot starts, which objects lie on
the table, what the instruction is, how many ticks the attempt may take, how to render the camera
and how success is decided; a controller is anything with ``reset()`` and
``select_action(observation) -> action row`` (the LeRobot policy face, the scripted expert, hold).

What the robot executes (``execute_row``) is what ``sim_eval.validation`` would make of the row:
joint targets clipped to the joint limits and each tick's joint step scaled into
``VELOCITY_SAFETY`` of the velocity limits (its direction kept); an end-effector-delta row is
integrated from the current tool pose and solved by IK (``validate_chunk``). The raw row is checked
first, so a rollout also reports the share of ticks whose command was executable as commanded.

Objects follow contact rules (``ContactRules``, ``TableWorld``) that reproduce what the generator's
scripted episodes show, but decided from the executed state rather than from the script:

* **grasp**: when the gripper closes (its opening falls below ``closed_below``) with the tool point
  low (below ``grasp_height``) and within ``grasp_radius`` of a graspable object's centre
  (horizontally), that object is held: it keeps its offset from the tool point;
* **release**: when the gripper opens again the held object drops onto the table where it is;
* **push**: a closed gripper's tool point below ``push_height`` is a disc of radius
  ``pusher_radius``; a held stick below ``push_height`` is a capsule (its segment along the base x
  axis, radius ``stick_radius``). A cube that overlaps a pusher is moved out along the contact
  normal until it just touches it (no friction, no rotation). Plates never move.

Nothing here knows the task families: that is the scene builder's (``assets.generator.closed_loop``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

CUBE, PLATE, STICK = "cube", "plate", "stick"
MAX_SUBSTEP_M = 0.005  # contact rules are applied at most this far apart along the tool's path
GRASPABLE = (CUBE, STICK)


@dataclass(frozen=True)
class ContactRules:
    """Sizes and thresholds of the contact rules (metres; gripper opening 0 closed .. 1 open)."""

    grasp_radius: float
    grasp_height: float
    push_height: float
    pusher_radius: float  # cube centre to tool point when a closed gripper just touches it
    stick_radius: float  # cube centre to the stick's axis when the stick just touches it
    stick_half_length: float
    rest_height: Mapping[str, float]  # kind -> height of its centre when it lies on the table
    closed_below: float = 0.5


@dataclass
class TableObject:
    name: str
    kind: str  # CUBE | PLATE | STICK
    position: np.ndarray  # (3,) centre, robot base frame [m]


@dataclass
class TableWorld:
    """The objects on the table and what the gripper holds; ``step`` applies the contact rules."""

    rules: ContactRules
    objects: dict[str, TableObject]
    held: str | None = None
    held_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gripper: float = 1.0  # the executed opening of the last step

    @classmethod
    def of(cls, rules: ContactRules, objects: list[TableObject], gripper: float = 1.0) -> TableWorld:
        return cls(
            rules, {o.name: TableObject(o.name, o.kind, np.array(o.position, float)) for o in objects}, gripper=gripper
        )

    def positions(self) -> dict[str, np.ndarray]:
        return {n: o.position.copy() for n, o in self.objects.items()}

    def step(self, p_tool: np.ndarray, gripper: float) -> None:
        """Advance by one tick: the tool point is now at ``p_tool`` with the gripper opening ``gripper``."""
        r = self.rules
        p_tool = np.asarray(p_tool, float)
        was_closed, closed = self.gripper < r.closed_below, gripper < r.closed_below
        if self.held is not None and not closed:  # release: it drops onto the table where it is
            o = self.objects[self.held]
            o.position[2] = r.rest_height[o.kind]
            self.held = None
        if self.held is None and closed and not was_closed:
            self.held = self._graspable_at(p_tool)
            if self.held is not None:
                self.held_offset = self.objects[self.held].position - p_tool
        if self.held is not None:
            self.objects[self.held].position = p_tool + self.held_offset
        self.gripper = float(gripper)
        self._push(p_tool, closed)

    def _graspable_at(self, p_tool: np.ndarray) -> str | None:
        """The nearest graspable object within the grasp radius of a low tool point, or None."""
        r = self.rules
        if p_tool[2] >= r.grasp_height:
            return None
        best, best_d = None, math.inf
        for name, o in sorted(self.objects.items()):
            d = float(np.linalg.norm(o.position[:2] - p_tool[:2]))
            if o.kind in GRASPABLE and d < r.grasp_radius and d < best_d:
                best, best_d = name, d
        return best

    def _push(self, p_tool: np.ndarray, closed: bool) -> None:
        r = self.rules
        stick = self.objects.get(self.held) if self.held is not None else None
        for name, o in self.objects.items():
            if o.kind != CUBE or name == self.held:
                continue
            if stick is not None and stick.kind == STICK:
                if stick.position[2] < r.push_height:
                    a = stick.position[:2] - np.array([r.stick_half_length, 0.0])
                    b = stick.position[:2] + np.array([r.stick_half_length, 0.0])
                    o.position[:2] = push_out(o.position[:2], closest_on_segment(o.position[:2], a, b), r.stick_radius)
            elif self.held is None and closed and p_tool[2] < r.push_height:
                o.position[:2] = push_out(o.position[:2], p_tool[:2], r.pusher_radius)


def closest_on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The point of segment ``a``-``b`` nearest to ``p`` (2-D)."""
    ab = b - a
    t = float(np.clip((p - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
    return a + t * ab


def push_out(centre: np.ndarray, contact: np.ndarray, radius: float) -> np.ndarray:
    """``centre`` moved along ``centre - contact`` to ``radius`` from ``contact`` if it lies closer
    (exactly at ``radius`` it stays); a centre on the contact point itself is left where it is."""
    d = centre - contact
    n = float(np.linalg.norm(d))
    if n >= radius or n < 1e-9:
        return centre
    return contact + d * (radius / n)


# --- executing commands -------------------------------------------------------------------------
@dataclass(frozen=True)
class Executed:
    q: np.ndarray  # the arm configuration after the tick
    gripper: float  # the executed opening (clipped to [0, 1])
    raw_ok: bool  # the row was executable as commanded (limits, velocities, reachability)


def execute_row(robot: str, q: np.ndarray, row: np.ndarray) -> Executed:
    """One tick of ``row`` (the robot's action layout) from configuration ``q``, through the validator's
    clipping and rate limits (``sim_eval.validation``); collisions are not checked here."""
    from sim_eval.validation import (
        VELOCITY_SAFETY,
        check_joint_positions,
        check_joint_velocities,
        kinematics_for,
        rate_limit,
        validate_chunk,
    )

    kin = kinematics_for(robot)
    spec = kin.spec
    row = np.asarray(row, float)
    if row.shape != (spec.action_dim,) or not np.all(np.isfinite(row)):
        raise ValueError(f"{robot}: an action row must be {spec.action_dim} finite numbers, got {row.tolist()}")
    g = float(np.clip(row[-1], 0.0, 1.0))
    if spec.action_convention == "joint_position":
        target = row[None, : spec.dof]
        bad = check_joint_positions(target, kin.lower, kin.upper)
        bad += check_joint_velocities(target, q, kin.velocity, spec.control_rate_hz)
        q_next = rate_limit(
            np.clip(target, kin.lower, kin.upper), q, kin.velocity, spec.control_rate_hz, VELOCITY_SAFETY
        )
        return Executed(q_next[0], g, not bad)
    res = validate_chunk(robot, row[None], q_start=q, check_collision=False)
    return Executed(res.q_path[0], g, bool(res.executable))


# --- the loop -----------------------------------------------------------------------------------
class Controller(Protocol):
    def reset(self) -> None: ...

    def select_action(self, observation: Mapping) -> np.ndarray: ...


@dataclass
class SimTask:
    """One closed-loop attempt: the robot, its start, the table, the instruction, the time allowed,
    how success is decided (``success(world) -> (bool, reason)``) and how the camera renders
    (``render(q, gripper, positions) -> HxWx3 uint8``; None: no camera)."""

    robot: str
    q_start: np.ndarray
    objects: list[TableObject]
    instruction: str
    horizon: int  # control ticks
    rules: ContactRules
    success: Callable[[TableWorld], tuple[bool, str]]
    render: Callable[[np.ndarray, float, dict[str, np.ndarray]], np.ndarray] | None = None
    name: str = ""
    camera_key: str = "observation.images.rgb"


class Observation(dict):
    """A LeRobot observation whose camera frame is rendered only when a controller reads it."""

    def __init__(self, values: dict, camera_key: str | None, render: Callable[[], np.ndarray] | None):
        super().__init__(values)
        self._camera_key, self._render = camera_key, render
        self.rendered = 0

    def _frame(self) -> np.ndarray:
        if not dict.__contains__(self, self._camera_key):
            dict.__setitem__(self, self._camera_key, self._render())
            self.rendered += 1
        return dict.__getitem__(self, self._camera_key)

    def __getitem__(self, key):
        if self._render is not None and key == self._camera_key:
            return self._frame()
        return dict.__getitem__(self, key)

    def get(self, key, default=None):
        return self[key] if key in self else default

    def __contains__(self, key) -> bool:
        return (self._render is not None and key == self._camera_key) or dict.__contains__(self, key)

    def keys(self):
        return list(dict.keys(self)) + (
            [self._camera_key] if self._render is not None and not dict.__contains__(self, self._camera_key) else []
        )

    def __iter__(self):
        return iter(self.keys())

    def items(self):
        return [(k, self[k]) for k in self.keys()]


@dataclass
class RolloutResult:
    task: str
    robot: str
    success: bool
    reason: str
    ticks: int
    raw_ok_share: float  # ticks whose command was executable as commanded
    frames_rendered: int
    seconds: float
    final_positions: dict[str, list[float]]
    video: list[np.ndarray] = field(default_factory=list, repr=False)


def rollout(task: SimTask, controller: Controller, video_every: int = 0) -> RolloutResult:
    """Run ``controller`` on ``task`` for ``task.horizon`` ticks; ``video_every`` > 0 keeps every n-th
    tick's camera frame (the first and the last included)."""
    import time

    from sim_eval.kinematics import kinematics_for, pose_vector

    t0 = time.perf_counter()
    kin = kinematics_for(task.robot)
    world = TableWorld.of(task.rules, task.objects)
    q, g = np.array(task.q_start, float), 1.0
    controller.reset()
    ok = rendered = 0
    video: list[np.ndarray] = []

    def frame(q_now: np.ndarray, g_now: float) -> np.ndarray:
        return task.render(q_now, g_now, world.positions())

    for k in range(task.horizon):
        p, R = kin.pose(q)
        values = {
            "observation.state": q.copy(),
            "observation.ee_pose": pose_vector(p, R),
            "observation.gripper": np.array([g]),
            "task": task.instruction,
        }
        obs = Observation(values, task.camera_key, (lambda q=q, g=g: frame(q, g)) if task.render else None)
        if video_every > 0 and task.render and k % video_every == 0:
            video.append(obs[task.camera_key])
        row = np.asarray(controller.select_action(obs), float).reshape(-1)
        rendered += obs.rendered
        ex = execute_row(task.robot, q, row)
        for _, g_sub, p_sub in substeps(kin, q, g, p, ex.q, ex.gripper):
            world.step(p_sub, g_sub)
        q, g = ex.q, ex.gripper
        ok += ex.raw_ok
    if video_every > 0 and task.render:
        video.append(frame(q, g))
    success, reason = task.success(world)
    return RolloutResult(
        task=task.name,
        robot=task.robot,
        success=bool(success),
        reason=reason,
        ticks=task.horizon,
        raw_ok_share=ok / max(task.horizon, 1),
        frames_rendered=rendered,
        seconds=time.perf_counter() - t0,
        final_positions={n: p.round(4).tolist() for n, p in world.positions().items()},
        video=video,
    )


def substeps(
    kin, q0: np.ndarray, g0: float, p0: np.ndarray, q1: np.ndarray, g1: float, max_step_m: float = MAX_SUBSTEP_M
) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """The tick from (``q0``, ``g0``; tool point ``p0``) to (``q1``, ``g1``) as joint-space steps whose tool
    points lie at most about ``max_step_m`` apart, each with its tool point, ending exactly at (``q1``,
    ``g1``): a slow body (10 Hz) moves its tool several centimetres a tick, and a contact test at the
    ticks alone would let the tool pass through a cube. Forward kinematics runs once per step."""
    p1 = kin.pose(q1)[0]
    n = max(1, int(math.ceil(float(np.linalg.norm(p1 - p0)) / max_step_m)))
    out = []
    for i in range(1, n):
        q = q0 + (q1 - q0) * (i / n)
        out.append((q, g0 + (g1 - g0) * (i / n), kin.pose(q)[0]))
    return out + [(q1, g1, p1)]


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % by default); (0, 1) with no trials."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # the interval always holds p; min / max keep rounding (1 - 1e-16 at 10 of 10) from putting it outside
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))
