"""One robot observation (a raw row of the logged model) -> the feature row the policy engine reads.

A raw row (``models.ravla.pyfunc.RAW_COLUMNS`` and ``OPTIONAL_COLUMNS``) holds what a robot has: its
name, an RGB frame (a base64 PNG or JPEG string; in-process also an HxWx3 uint8 array), the instruction
text, the joint state as the dataset records it, and optionally its tool pose, last tick's tool pose,
the gripper command in force and the camera calibration. :func:`parse_observations` checks and completes
it (the tool pose by the robot's Drake forward kinematics, the calibration from the robot's registered
camera); :func:`feature_row` then computes every feature exactly as training does for the same frame and
poses (``models.ravla.windows.window_set``):

* ``scene_features``: ``models.ravla.scene_inputs.scene_vector`` of the frame's colour keypoints and the
  calibration, positions divided by the robot's reach (``scene_inputs``);
* ``motion_features``: the tool's velocity over the last control tick (reach / s) and angular velocity
  (rad / s) and the gripper command normalized as the action's gripper column (``motion_inputs``); no
  previous pose: zero velocity, as at a recording's first tick;
* ``rest_features`` and ``rest_state``: the last rest of the arm that the optional ``joint_log`` (its last
  joint states at the control rate) confirms, as a keypose policy reads it (``rest_features``); no log:
  the arm rests now.

The frame and instruction features come from the encoders (``models.deploy.encoders``), run by the caller
in batches. A bad row raises ``PolicyInputError`` naming its row, its column and the problem.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass

import numpy as np

from assets.core.feature_keys import ACTION, OBS_STATE
from assets.windows.prepare import normalizer
from models.ravla.configuration_ravla import MOTION_DIM
from models.ravla.pyfunc import OPTIONAL_COLUMNS, RAW_COLUMNS
from models.ravla.windows import PolicyInputError

POSE_DIM = 7  # x y z qw qx qy qz, robot base frame
OPEN = 1.0  # the gripper command assumed when a row gives none (robot units: 0 closed .. 1 open)
SCENE_POSITIONS = [0, 1, 3, 4, 6, 7, 8, 9]  # the scene vector's entries in metres (scene_inputs divides them)


@dataclass
class Observation:
    """One checked raw row, completed: every field the features need."""

    robot: str
    convention: str
    frame: np.ndarray  # HxWx3 uint8 RGB
    instruction: str
    state: np.ndarray  # as the dataset records it (arm joints)
    ee_pose: np.ndarray  # (7,) given, or the forward kinematics of the state
    previous_ee_pose: np.ndarray | None  # (7,) last control tick's tool pose; None: no motion yet
    gripper_command: float  # robot units, the last command in force
    calibration: dict  # width, height, K, X_BC
    reach: float  # the robot's p95 reach [m]
    rate_hz: float  # its control rate
    joint_log: np.ndarray | None = None  # (n, dof) its last arm joint states, oldest first, ending with this one


# -- frames ------------------------------------------------------------------------------------------
def encode_image(frame: np.ndarray, fmt: str = "png", jpeg_quality: int = 95) -> str:
    """A base64 string of an HxWx3 uint8 RGB frame as PNG (lossless) or JPEG: the ``image`` column."""
    import cv2

    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"encode_image: a frame is HxWx3 uint8 RGB, got shape {frame.shape} dtype {frame.dtype}")
    ext = {"png": ".png", "jpeg": ".jpg", "jpg": ".jpg"}.get(fmt.lower())
    if ext is None:
        raise ValueError(f"encode_image: format '{fmt}' is neither png nor jpeg")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if ext == ".jpg" else []
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(frame[:, :, ::-1]), params)
    if not ok:
        raise ValueError(f"encode_image: OpenCV could not encode a {frame.shape} frame as {fmt}")
    return base64.b64encode(buf.tobytes()).decode("ascii")


def decode_image(value, where: str = "column 'image'") -> np.ndarray:
    """The HxWx3 uint8 RGB frame of an ``image`` value: a base64 PNG / JPEG string (a ``data:`` URL
    prefix allowed), its bytes, or (in-process) the frame itself."""
    import cv2

    if isinstance(value, np.ndarray):
        if value.ndim == 3 and value.shape[2] == 3 and value.dtype == np.uint8:
            return value
        raise PolicyInputError(f"{where}: an array frame must be HxWx3 uint8 RGB, got {value.shape} {value.dtype}")
    if isinstance(value, str):
        text = value.split(",", 1)[1] if value.startswith("data:") else value
        try:
            value = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError):
            raise PolicyInputError(f"{where}: not a base64 string (expected a base64 PNG or JPEG)") from None
    if not isinstance(value, bytes | bytearray):
        raise PolicyInputError(f"{where}: expected a base64 PNG or JPEG string, got {type(value).__name__}")
    img = cv2.imdecode(np.frombuffer(value, np.uint8), cv2.IMREAD_COLOR) if value else None
    if img is None:
        raise PolicyInputError(f"{where}: the bytes are not an image OpenCV decodes (expected PNG or JPEG)")
    return np.ascontiguousarray(img[:, :, ::-1])


# -- robot facts -------------------------------------------------------------------------------------
def default_calibration(robot: str) -> dict:
    """The registered camera's calibration as a recording writes it (``assets.generator.generator``):
    width, height, K (3x3) and X_BC (x y z qw qx qy qz, robot base frame), rounded alike."""
    from sim_eval.robots.descriptor import intrinsic_matrix, look_at, pose_to_list
    from sim_eval.robots.registry import get_spec

    cam = get_spec(robot).camera
    X_BC = look_at(np.array(cam.eye), np.array(cam.target))
    return {
        "width": cam.width,
        "height": cam.height,
        "K": intrinsic_matrix(cam).round(6).tolist(),
        "X_BC": [round(v, 7) for v in pose_to_list(X_BC)],
    }


def tool_pose(robot: str, q_arm) -> np.ndarray:
    """(7,) the tool pose [x y z qw qx qy qz] (base frame) of an arm configuration, by the robot's Drake
    forward kinematics: the quantity a recording's ``observation.ee_pose`` holds."""
    from sim_eval.kinematics import kinematics_for, pose_vector

    return pose_vector(*kinematics_for(robot).pose(np.asarray(q_arm, float)))


# -- features ----------------------------------------------------------------------------------------
def scene_features(
    keypoints: np.ndarray, calibration: dict | None, instruction: str, ee_pose: np.ndarray, reach: float
) -> np.ndarray:
    """(SCENE_DIM,) the scene vector of one frame's colour keypoints, positions in units of reach
    (``models.ravla.scene_inputs.scene_inputs``)."""
    from models.ravla.scene_inputs import scene_vector

    out = scene_vector(keypoints, calibration, instruction, np.asarray(ee_pose, float)[:2])
    out[SCENE_POSITIONS] /= reach
    return out


def gripper_feature(stats: dict, robot: str, convention: str, command: float) -> float:
    """A gripper command in robot units, normalized as the action's gripper (last) column."""
    n = normalizer(stats, robot, convention, ACTION)
    row = np.zeros(len(n.span))
    row[-1] = command
    return float(n.normalize(row[None], clip=False)[0, -1])


def motion_features(
    ee_pose: np.ndarray, previous_ee_pose: np.ndarray | None, reach: float, rate_hz: float, gripper: float
) -> np.ndarray:
    """(MOTION_DIM,) the tool's velocity over the last tick [reach / s], its angular velocity [rad / s]
    and the normalized gripper command (``models.ravla.scene_inputs.motion_inputs``)."""
    from sim_eval.kinematics import matrix_to_rotvec
    from sim_eval.rotations import quat_to_matrix

    out = np.zeros(MOTION_DIM, np.float32)
    if previous_ee_pose is not None:
        pose, prev = np.asarray(ee_pose, float), np.asarray(previous_ee_pose, float)
        out[:3] = (pose[:3] - prev[:3]) / reach * rate_hz
        out[3:6] = matrix_to_rotvec(quat_to_matrix(pose[3:7]) @ quat_to_matrix(prev[3:7]).T) * rate_hz
    out[6] = gripper
    return out


def feature_row(
    obs: Observation, image_features: np.ndarray, instruction_features: np.ndarray, keypoints: np.ndarray, stats: dict
) -> dict:
    """The engine's input row (``models.ravla.pyfunc.INPUT_COLUMNS`` and ``SHARED_COLUMNS``) of one
    observation, given its frame's encoder features and colour keypoints."""
    g = gripper_feature(stats, obs.robot, obs.convention, obs.gripper_command)
    return {
        "robot": obs.robot,
        "image_features": np.asarray(image_features, np.float32),
        "instruction_features": np.asarray(instruction_features, np.float32),
        "state": obs.state,
        "ee_pose": obs.ee_pose,
        "scene_features": scene_features(keypoints, obs.calibration, obs.instruction, obs.ee_pose, obs.reach),
        "motion_features": motion_features(obs.ee_pose, obs.previous_ee_pose, obs.reach, obs.rate_hz, g),
        **rest_features(obs, g),
    }


def rest_features(obs: Observation, gripper: float) -> dict:
    """``rest_features`` (the last rest the joint log confirms: its tool offset from the tool [reach], the
    seconds since; and the gripper command in force) and ``rest_state`` (the arm's joints there), as a keypose policy
    reads them in training (``models.ravla.keypose.rest_inputs``); without a log the arm rests now."""
    from models.ravla.keypose import find_events, last_known
    from sim_eval.robots.descriptor import descriptor_for

    d = descriptor_for(obs.robot)
    now = np.asarray(obs.state, float)[: d.dof]
    if obs.joint_log is None or len(obs.joint_log) < 2:
        return {"rest_features": np.array([0.0, 0.0, 0.0, 0.0, gripper], np.float32), "rest_state": now}
    log = np.asarray(obs.joint_log, float)
    events = find_events(log, obs.rate_hz, np.asarray(d.joint_velocity))
    t = events[last_known(events, len(log) - 1)].tick
    offset = (tool_pose(obs.robot, log[t])[:3] - np.asarray(obs.ee_pose[:3], float)) / obs.reach
    elapsed = (len(log) - 1 - t) / obs.rate_hz
    return {"rest_features": np.array([*offset, elapsed, gripper], np.float32), "rest_state": log[t]}


# -- checking raw rows -------------------------------------------------------------------------------
def _absent(v) -> bool:
    if v is None:
        return True
    if isinstance(v, float) and math.isnan(v):
        return True
    return type(v).__name__ in ("NAType", "NaTType")


def _vector(v, where: str, n: int | None = None) -> np.ndarray:
    try:
        x = np.asarray(v, float)
    except (TypeError, ValueError):
        raise PolicyInputError(f"{where}: expected a list of numbers, got {type(v).__name__}") from None
    if x.ndim != 1:
        raise PolicyInputError(f"{where}: expected a flat list of numbers, got shape {x.shape}")
    if n is not None and x.shape[0] != n:
        raise PolicyInputError(f"{where}: expected {n} numbers, got {x.shape[0]}")
    if not np.isfinite(x).all():
        raise PolicyInputError(f"{where}: has a non-finite value")
    return x


def _calibration(v, where: str) -> dict:
    if isinstance(v, str):
        try:
            v = json.loads(v)
        except json.JSONDecodeError as exc:
            raise PolicyInputError(f"{where}: not JSON ({exc.msg}); expected {{width, height, K, X_BC}}") from None
    if not isinstance(v, Mapping):
        raise PolicyInputError(f"{where}: expected a JSON object {{width, height, K, X_BC}}, got {type(v).__name__}")
    missing = [k for k in ("width", "height", "K", "X_BC") if k not in v]
    if missing:
        raise PolicyInputError(f"{where}: lacks {missing}")
    if np.asarray(v["K"], float).shape != (3, 3):
        raise PolicyInputError(f"{where}: 'K' must be 3x3")
    _vector(v["X_BC"], f"{where} 'X_BC'", POSE_DIM)
    return dict(v)


def _robot(v, where: str, stats: dict, robots: Collection[str]):
    from sim_eval.robots.descriptor import descriptor_for
    from sim_eval.robots.registry import UnknownRobotError

    if not isinstance(v, str):
        raise PolicyInputError(f"{where}: expected a robot name, got {type(v).__name__}")
    try:
        d = descriptor_for(v)
    except UnknownRobotError as exc:
        raise PolicyInputError(f"{where}: {exc}") from None
    if v not in robots or f"{v}|{d.action_convention}" not in stats.get("groups", {}):
        raise PolicyInputError(
            f"{where}: this model has no normalization statistics or embodiment prompt for robot '{v}' "
            f"(it knows {sorted(robots)})"
        )
    return d


def parse_observations(df, stats: dict, robots: Collection[str]) -> list[Observation]:
    """The checked, completed observations of the raw rows of ``df`` (a DataFrame or a list of dicts);
    ``robots``: the robots the model has embodiment prompts for.

    Raises:
        PolicyInputError: a required column is missing, or a row's value is not what its column holds
            (an unknown robot, an undecodable image, a state of the wrong length, ...).
    """
    rows = df.to_dict("records") if hasattr(df, "to_dict") else list(df)
    columns = set(df.columns) if hasattr(df, "columns") else set().union(*map(set, rows)) if rows else set()
    missing = [c for c in RAW_COLUMNS if c not in columns]
    if missing:
        raise PolicyInputError(
            f"robot input: missing column(s) {missing}; expected {list(RAW_COLUMNS)} (+ optional {list(OPTIONAL_COLUMNS)})"
        )
    return [_observation(i, row, stats, robots) for i, row in enumerate(rows)]


def _observation(i: int, row: Mapping, stats: dict, robots: Collection[str]) -> Observation:
    def where(col: str) -> str:
        return f"robot input row {i}, column '{col}'"

    for col in RAW_COLUMNS:
        if _absent(row.get(col)):
            raise PolicyInputError(f"{where(col)}: missing value")
    d = _robot(row["robot"], where("robot"), stats, robots)
    robot, conv = row["robot"], d.action_convention
    frame = decode_image(row["image"], where("image"))
    if not isinstance(row["instruction"], str):
        raise PolicyInputError(f"{where('instruction')}: expected a str, got {type(row['instruction']).__name__}")
    n_state = len(normalizer(stats, robot, conv, OBS_STATE).span)
    state = _vector(row["state"], where("state"))
    if state.shape[0] != n_state:
        raise PolicyInputError(
            f"{where('state')}: robot '{robot}' records {n_state} joint positions, got {state.shape[0]}"
        )
    if _absent(row.get("ee_pose")):
        if state.shape[0] < d.dof:
            raise PolicyInputError(
                f"{where('ee_pose')}: missing, and the state's {state.shape[0]} values are fewer than the "
                f"{d.dof} arm joints forward kinematics needs"
            )
        pose = tool_pose(robot, state[: d.dof])
    else:
        pose = _vector(row["ee_pose"], where("ee_pose"), POSE_DIM)
    prev = row.get("previous_ee_pose")
    prev = None if _absent(prev) else _vector(prev, where("previous_ee_pose"), POSE_DIM)
    g = row.get("gripper_command")
    if _absent(g):
        g = OPEN
    elif isinstance(g, bool) or not isinstance(g, int | float | np.number) or not math.isfinite(float(g)):
        raise PolicyInputError(f"{where('gripper_command')}: expected a finite number, got {g!r}")
    cal = row.get("calibration")
    cal = default_calibration(robot) if _absent(cal) else _calibration(cal, where("calibration"))
    log = row.get("joint_log")
    if not _absent(log):
        try:
            log = np.asarray(log, float)
        except (TypeError, ValueError):
            raise PolicyInputError(f"{where('joint_log')}: expected rows of {d.dof} joint positions") from None
        if log.ndim != 2 or log.shape[1] != d.dof or not np.isfinite(log).all():
            raise PolicyInputError(
                f"{where('joint_log')}: expected finite rows of {d.dof} arm joint positions, got shape {log.shape}"
            )
        if not np.allclose(log[-1], state[: d.dof], atol=1e-6):
            raise PolicyInputError(f"{where('joint_log')}: its last row is not the row's joint state")
    else:
        log = None
    return Observation(
        robot=robot,
        convention=conv,
        frame=frame,
        instruction=row["instruction"],
        state=state,
        ee_pose=pose,
        previous_ee_pose=prev,
        gripper_command=float(g),
        calibration=cal,
        reach=float(d.workspace["p95_reach"]),
        rate_hz=float(d.control_rate_hz),
        joint_log=log,
    )
