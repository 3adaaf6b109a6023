"""Task families of the built-in dataset: layouts, waypoint scripts and templated instructions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from assets.generator.expert import Waypoint
from assets.generator.scene import COLORS, CUBE_SIZE, TOOL_LENGTH

TASK_FAMILIES = ("pick_place", "relocate", "push", "pull", "tool_use")

INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "pick_place": (
        "pick up the {obj} and place it on the {target}",
        "put the {obj} on the {target}",
        "move the {obj} onto the {target}",
        "grab the {obj} and set it down on the {target}",
    ),
    "relocate": (
        "move the {obj} to the {direction}",
        "relocate the {obj} a little to the {direction}",
        "pick the {obj} up and put it down further to the {direction}",
        "shift the {obj} toward the {direction}",
    ),
    "push": (
        "push the {obj} {direction_adv}",
        "slide the {obj} {direction_adv} along the table",
        "nudge the {obj} {direction_adv}",
        "shove the {obj} {direction_adv}",
    ),
    "pull": (
        "pull the {obj} toward the robot",
        "drag the {obj} closer",
        "pull the {obj} back toward the base",
        "bring the {obj} closer by pulling it",
    ),
    "tool_use": (
        "use the stick to push the {obj} {direction_adv}",
        "pick up the stick and sweep the {obj} {direction_adv}",
        "grab the tool and use it to move the {obj} {direction_adv}",
        "with the stick, push the {obj} {direction_adv}",
    ),
}
OBJECT_WORDS = ("cube", "block")
DIRECTIONS = {
    "left": np.array([0.0, 1.0]),
    "right": np.array([0.0, -1.0]),
    "front": np.array([1.0, 0.0]),
    "back": np.array([-1.0, 0.0]),
}
DIRECTION_ADV = {"left": "to the left", "right": "to the right", "front": "forward", "back": "backward"}


@dataclass
class Layout:
    """Where things are at the start, and what the expert should achieve (base frame)."""

    family: str
    obj: str  # scene body, e.g. "cube_red"
    obj_xy: np.ndarray
    goal_xy: np.ndarray  # where the object should end up
    target: str | None = None  # scene body of the placement disk (pick_place)
    tool_xy: np.ndarray | None = None
    direction: str = "front"
    instruction: str = ""
    template_index: int = 0


def sample_point(rng: np.random.Generator, reach: float, center_angle: float) -> np.ndarray:
    r = rng.uniform(0.42, 0.72) * reach
    a = center_angle + rng.uniform(-0.55, 0.55)
    return np.array([r * np.cos(a), r * np.sin(a)])


def sample_layout(family: str, rng: np.random.Generator, reach: float, center_angle: float = 0.0) -> Layout:
    if family not in TASK_FAMILIES:
        raise ValueError(f"unknown task family '{family}'; known: {', '.join(TASK_FAMILIES)}")
    colors = list(COLORS)
    c_obj, c_tgt = rng.choice(colors, size=2, replace=False)
    obj = f"cube_{c_obj}"
    obj_xy = sample_point(rng, reach, center_angle)
    step = 0.22 * reach
    direction = str(rng.choice(list(DIRECTIONS)))
    layout = Layout(family, obj, obj_xy, obj_xy.copy(), direction=direction)
    if family == "pick_place":
        for _ in range(50):
            goal = sample_point(rng, reach, center_angle)
            if np.linalg.norm(goal - obj_xy) > 2.5 * CUBE_SIZE + 0.05:
                break
        layout.goal_xy, layout.target = goal, f"target_{c_tgt}"
    elif family == "relocate":
        layout.goal_xy = obj_xy + step * DIRECTIONS[direction]
    elif family == "push":
        layout.goal_xy = obj_xy + 0.7 * step * DIRECTIONS[direction]
    elif family == "pull":
        toward = -obj_xy / np.linalg.norm(obj_xy)
        layout.goal_xy = obj_xy + 0.7 * step * toward
    elif family == "tool_use":
        direction = str(rng.choice(["left", "right"]))
        layout.direction = direction
        layout.goal_xy = obj_xy + 0.6 * step * DIRECTIONS[direction]
        # The stick lies nearer the base, parallel to the x axis.
        layout.tool_xy = obj_xy + np.array([-0.3 * reach, 0.0]) - 0.5 * step * DIRECTIONS[direction]
    k = int(rng.integers(len(INSTRUCTIONS[family])))
    word = str(rng.choice(OBJECT_WORDS))
    layout.template_index = k
    layout.instruction = INSTRUCTIONS[family][k].format(
        obj=f"{c_obj} {word}", target=f"{c_tgt} plate", direction=direction, direction_adv=DIRECTION_ADV[direction]
    )
    return layout


def waypoints_for(layout: Layout, hover: float, grasp_offset: np.ndarray | None = None) -> list[Waypoint]:
    """The expert's script for a layout. ``grasp_offset`` shifts the grasp (missed-grasp defect)."""
    z_obj = CUBE_SIZE / 2
    off = np.zeros(2) if grasp_offset is None else grasp_offset
    p = lambda xy, z: np.array([xy[0], xy[1], z])  # noqa: E731
    o, g = layout.obj_xy, layout.goal_xy
    f = layout.family
    if f in ("pick_place", "relocate"):
        z_place = z_obj + (0.004 if f == "pick_place" else 0.0)
        return [
            Waypoint(p(o + off, hover), 1.0, "pre_grasp"),
            Waypoint(p(o + off, z_obj), 0.0, "grasp", dwell_s=0.3, attach=layout.obj),
            Waypoint(p(o + off, hover), 0.0, "lift"),
            Waypoint(p(g + off, hover), 0.0, "pre_place"),
            Waypoint(p(g + off, z_place), 1.0, "place", dwell_s=0.3, detach=True),
            Waypoint(p(g + off, hover), 1.0, "retreat"),
        ]
    if f in ("push", "pull"):
        d = g - o
        u = d / max(np.linalg.norm(d), 1e-9)
        # Contact on the side facing away from the motion: behind the object for a push, on its far
        # side (away from the base) for a pull, which drags it back toward the robot.
        behind = o - u * (CUBE_SIZE / 2 + 0.02)
        end = g - u * (CUBE_SIZE / 2 + 0.02)
        z = 0.02
        return [
            Waypoint(p(behind, hover), 0.0, "pre_contact"),
            Waypoint(p(behind, z), 0.0, "contact"),
            Waypoint(p(end, z), 0.0, "push" if f == "push" else "pull", push=layout.obj),
            Waypoint(p(end, hover), 0.0, "retreat"),
        ]
    if f == "tool_use":
        assert layout.tool_xy is not None
        t = layout.tool_xy
        d = g - o
        u = d / max(np.linalg.norm(d), 1e-9)
        # The tool is grasped at its middle; its far end must sit behind the object.
        grip_to_obj = (o - u * (CUBE_SIZE / 2 + 0.015)) - (t + np.array([TOOL_LENGTH / 2 - 0.02, 0.0]))
        sweep_start = t + grip_to_obj
        return [
            Waypoint(p(t, hover), 1.0, "pre_grasp_tool"),
            Waypoint(p(t, 0.01), 0.0, "grasp_tool", dwell_s=0.3, attach="tool"),
            Waypoint(p(t, hover), 0.0, "lift_tool"),
            Waypoint(p(sweep_start, hover), 0.0, "pre_sweep"),
            Waypoint(p(sweep_start, 0.03), 0.0, "lower_tool"),
            Waypoint(p(sweep_start + d, 0.03), 0.0, "sweep", push=layout.obj),
            Waypoint(p(sweep_start + d, hover), 0.0, "retreat"),
        ]
    raise ValueError(f"unknown task family '{f}'")
