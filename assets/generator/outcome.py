"""Whether an episode succeeded, decided the way a careful person watching it would decide.

A label is only worth scoring a judge against if someone could decide it from the frames and the
instruction alone. In pick-and-place the plate shows where the object belongs: the object ends on it
or it does not. In the directional tasks (push, pull, relocate, sweep with a tool) nothing on the table
marks the goal, so the only visible facts are which way the object moved and how far. There the rule
is: a failure moves the object the wrong way (at least ``WRONG_WAY_DEG`` off the instructed direction)
or hardly at all (less than ``HARDLY_MOVED`` of the intended distance); anything else moved it the way
the instruction says, which anyone watching would call a success.

``outcome`` decides success for every episode from where the object started and ended.
``wrong_goal`` places the goal of an injected wrong placement so that the rule calls it a failure with
a margin (``MARGIN_DEG``, ``MARGIN_PROGRESS``, ``PLATE_MARGIN_M``), so that physics moving the object a
little off its planned end never makes the label undecidable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from assets.generator.scene import CUBE_SIZE, TARGET_RADIUS

WRONG_WAY_DEG = 60.0  # the object moved at least this far off the instructed direction
HARDLY_MOVED = 1.0 / 3.0  # the object moved less than this share of the intended distance
MARGIN_DEG = 20.0  # an injected wrong-way placement lies at least this much beyond WRONG_WAY_DEG
MARGIN_PROGRESS = 0.1  # an injected short placement lies at least this much below HARDLY_MOVED
PLATE_MARGIN_M = 0.02  # an injected off-plate placement leaves the cube this far clear of the plate's rim


@dataclass(frozen=True)
class Outcome:
    success: bool
    reason: str  # what makes it a success or a failure, in words a label reader understands
    angle_deg: float | None = None  # directional tasks: angle between the motion and the instructed one
    progress: float | None = None  # directional tasks: distance moved / intended distance
    plate_distance_m: float | None = None  # pick and place: object centre to plate centre

    def as_dict(self) -> dict:
        out: dict = {"success": self.success, "reason": self.reason}
        for k in ("angle_deg", "progress", "plate_distance_m"):
            v = getattr(self, k)
            if v is not None:
                out[k] = round(float(v), 4)
        return out


def on_plate(obj_xy: np.ndarray, plate_xy: np.ndarray) -> bool:
    """The cube's centre lies on the plate (inside its rim)."""
    return float(np.linalg.norm(np.asarray(obj_xy) - np.asarray(plate_xy))) < TARGET_RADIUS


def outcome(start_xy, goal_xy, final_xy, plate_xy=None) -> Outcome:
    """The visible outcome of an episode: ``plate_xy`` given (pick and place), on the plate or not;
    otherwise the direction and distance the object moved against the intended ``goal_xy - start_xy``."""
    start, goal, final = (np.asarray(x, float)[:2] for x in (start_xy, goal_xy, final_xy))
    if plate_xy is not None:
        d = float(np.linalg.norm(final - np.asarray(plate_xy, float)[:2]))
        ok = d < TARGET_RADIUS
        return Outcome(ok, "ends on the plate" if ok else "ends off the plate", plate_distance_m=d)
    intended, moved = goal - start, final - start
    dist = float(np.linalg.norm(intended))
    if dist <= 0:
        raise ValueError("a directional task needs a goal away from the object's start")
    progress = float(np.linalg.norm(moved)) / dist
    if progress < HARDLY_MOVED:
        return Outcome(False, "hardly moved", progress=progress)
    angle = float(np.degrees(np.arccos(np.clip(moved @ intended / (np.linalg.norm(moved) * dist), -1.0, 1.0))))
    if angle >= WRONG_WAY_DEG:
        return Outcome(False, "moved the wrong way", angle_deg=angle, progress=progress)
    return Outcome(True, "moved the instructed way", angle_deg=angle, progress=progress)


def wrong_goal(rng: np.random.Generator, start_xy, goal_xy, plate_xy=None) -> np.ndarray:
    """Where an injected wrong placement puts the object: off the plate (pick and place), or, for a
    directional task, the wrong way (half of the draws) or hardly moved, each with its margin."""
    start, goal = np.asarray(start_xy, float)[:2], np.asarray(goal_xy, float)[:2]
    if plate_xy is not None:
        a = rng.uniform(0, 2 * np.pi)
        r = TARGET_RADIUS + CUBE_SIZE / 2 + PLATE_MARGIN_M + rng.uniform(0.0, 0.04)
        return np.asarray(plate_xy, float)[:2] + r * np.array([np.cos(a), np.sin(a)])
    intended = goal - start
    if rng.random() < 0.5:  # the wrong way: rotated by 80..180 degrees either side, a similar distance
        turn = np.radians(rng.uniform(WRONG_WAY_DEG + MARGIN_DEG, 180.0)) * rng.choice([-1.0, 1.0])
        c, s = np.cos(turn), np.sin(turn)
        return start + rng.uniform(0.8, 1.2) * np.array([[c, -s], [s, c]]) @ intended
    # hardly at all: along the instructed direction, well short of a third of the way
    return start + rng.uniform(0.05, HARDLY_MOVED - MARGIN_PROGRESS) * intended
