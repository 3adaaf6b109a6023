"""Inputs that mean the same on every body: where the instructed things lie and how the tool moves,
in the robot's base frame and in units of its reach.

Per window start tick:

* ``scene`` (``SCENE_DIM``): the instructed object's and plate's table positions (colour keypoints
  of the frame cast onto the table through the episode's recorded calibration), each with a
  found flag and its offset from the tool, the instruction's direction and task kind (its words,
  ``models.encoders.scene.ground_instruction``, the grounding the curation judge uses too);
* ``motion_in`` (``MOTION_DIM``): the tool's velocity over the last tick in reach per second and
  its angular velocity [rad/s] and the gripper command in force. Neither the control
  period (it would be extrapolated on a faster body) nor how much of the episode has elapsed (a
  deployed policy does not know it) is an input.

Nothing here reads ground truth: the object positions come from pixels and the calibration the
recording claims, the task kind from the instruction's words.
"""

from __future__ import annotations

import functools

import numpy as np

from assets.core.feature_keys import EE_POSE
from models.encoders.scene import OBJECT_HEIGHT_M, PLATE_HEIGHT_M, TASK_KINDS, ground_instruction, task_kind
from models.ravla.configuration_ravla import MOTION_DIM, SCENE_DIM

# object xy, found, plate xy, found, object - tool, plate - tool, direction, toward base, kind
assert SCENE_DIM == 2 + 1 + 2 + 1 + 2 + 2 + 2 + 1 + len(TASK_KINDS)


@functools.lru_cache(maxsize=4096)
def _grounding(text: str):
    """``ground_instruction`` once per instruction: every window of an episode asks for the same one."""
    return ground_instruction(text)


def instruction_code(text: str) -> np.ndarray:
    """(2 + 1 + len(TASK_KINDS),) direction (unit, base frame, zero if none), toward-the-base flag, kind one-hot."""
    g = _grounding(text)
    out = np.zeros(3 + len(TASK_KINDS), np.float32)
    if g.direction is not None:
        out[:2] = g.direction
    out[2] = float(g.toward_base)
    out[3 + TASK_KINDS.index(task_kind(text))] = 1.0
    return out


def scene_vector(
    keypoints: np.ndarray | None, calibration: dict | None, instruction: str, tool_xy: np.ndarray
) -> np.ndarray:
    """(SCENE_DIM,) for one frame, positions in metres (base frame); ``tool_xy`` the tool's (x, y) [m]."""
    from models.encoders.scene import table_xy

    g = _grounding(instruction)
    out = np.zeros(SCENE_DIM, np.float32)
    if keypoints is not None:
        obj = table_xy(keypoints, g.object_color, calibration, OBJECT_HEIGHT_M)
        plate = table_xy(keypoints, g.plate_color, calibration, PLATE_HEIGHT_M)
        if obj is not None:
            out[0:2], out[2], out[6:8] = obj, 1.0, obj - tool_xy
        if plate is not None:
            out[3:5], out[5], out[8:10] = plate, 1.0, plate - tool_xy
    out[10:] = instruction_code(instruction)
    return out


def scene_inputs(e, tick: int, keypoints: np.ndarray | None, calibration: dict | None) -> np.ndarray:
    """``scene_vector`` of an ``EpisodeTensors`` at ``tick``, positions in units of the robot's reach."""
    tool_xy = np.asarray(e.raw.features[EE_POSE][tick, :2], float)
    out = scene_vector(keypoints, calibration, e.instruction, tool_xy)
    out[[0, 1, 3, 4, 6, 7, 8, 9]] /= e.reach
    return out


def motion_inputs(e, tick: int, rate_hz: float) -> np.ndarray:
    """(MOTION_DIM,) the tool's velocity over the last tick (reach/s), its angular velocity (rad/s) and the
    gripper command in force (normalized; the unified tensor's last column, the same on every body,
    whereas the joint state's gripper entry is not recorded alike). At tick 0 the velocities are 0 and
    the gripper command is the first one."""
    from sim_eval.kinematics import matrix_to_rotvec
    from sim_eval.rotations import quat_to_matrix

    pose = e.raw.features[EE_POSE]
    out = np.zeros(MOTION_DIM, np.float32)
    if tick > 0:
        out[:3] = (pose[tick, :3] - pose[tick - 1, :3]) / e.reach * rate_hz
        out[3:6] = matrix_to_rotvec(quat_to_matrix(pose[tick, 3:7]) @ quat_to_matrix(pose[tick - 1, 3:7]).T) * rate_hz
    out[6] = e.actions[max(tick - 1, 0), e.action_cols[-1]]  # the gripper command in force (normalized)
    return out
