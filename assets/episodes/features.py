"""The features of an xembody LeRobot dataset and the columns of one episode (keys: ``assets.core.feature_keys``)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from assets.core.feature_keys import (
    ACTION,
    EE_DELTA,
    EE_POSE,
    FRAME_VALID_PREFIX,
    GRIPPER,
    OBS_IMAGES_PREFIX,
    OBS_STATE,
)
from assets.episodes.sync import SyncedEpisode


def camera_key(cam: str) -> str:
    """LeRobot feature key of a camera (readers may name it either way)."""
    return cam if cam.startswith(OBS_IMAGES_PREFIX) else f"{OBS_IMAGES_PREFIX}{cam}"


def camera_short(cam: str) -> str:
    return cam[len(OBS_IMAGES_PREFIX) :] if cam.startswith(OBS_IMAGES_PREFIX) else cam


def valid_key(cam: str) -> str:
    """Key of a camera's per-tick validity mask. LeRobot treats every feature whose name contains
    "image" as an image when it aggregates statistics, so the word is replaced."""
    return f"{FRAME_VALID_PREFIX}{camera_short(cam).replace('image', 'cam')}"


def dataset_features(ep: SyncedEpisode, frame_shapes: dict[str, tuple[int, int, int]], use_videos: bool) -> dict:
    """LeRobot feature spec of a robot's dataset, from its first episode and its cameras' frame shapes."""
    state_names = ep.raw.state.names if ep.raw.state and ep.raw.state.names else None
    action_names = ep.raw.action.names if ep.raw.action and ep.raw.action.names else None
    f: dict[str, dict] = {
        OBS_STATE: {"dtype": "float32", "shape": (ep.state.shape[1],), "names": state_names},
        ACTION: {"dtype": "float32", "shape": (ep.action.shape[1],), "names": action_names},
    }
    if "gripper" in ep.extras:
        f[GRIPPER] = {"dtype": "float32", "shape": (1,), "names": None}
    if "ee_pose" in ep.extras:
        f[EE_POSE] = {"dtype": "float32", "shape": (7,), "names": ["x", "y", "z", "qw", "qx", "qy", "qz"]}
        f[EE_DELTA] = {"dtype": "float32", "shape": (7,), "names": ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"]}
    for cam, shape in frame_shapes.items():
        f[camera_key(cam)] = {
            "dtype": "video" if use_videos else "image",
            "shape": shape,
            "names": ["height", "width", "channel"],
        }
        f[valid_key(cam)] = {"dtype": "float32", "shape": (1,), "names": None}
    return f


def canonical_ee_delta(ee_pose: np.ndarray, gripper: np.ndarray | None) -> np.ndarray:
    """[dp (3), rotation vector of R_{k+1} R_k^T (3), gripper of k+1] from a (T, 7) xyz+wxyz track."""
    from scipy.spatial.transform import Rotation

    T = ee_pose.shape[0]
    nxt = np.vstack([ee_pose[1:], ee_pose[-1:]])
    dp = nxt[:, :3] - ee_pose[:, :3]
    q_now = Rotation.from_quat(ee_pose[:, [4, 5, 6, 3]])
    q_next = Rotation.from_quat(nxt[:, [4, 5, 6, 3]])
    drot = (q_next * q_now.inv()).as_rotvec()
    g = np.zeros(T) if gripper is None else np.concatenate([gripper[1:, 0], gripper[-1:, 0]])
    return np.column_stack([dp, drot, g])


def numeric_columns(
    ep: SyncedEpisode, features: dict, cameras: Iterable[str], ee_delta: np.ndarray | None
) -> dict[str, np.ndarray]:
    """An episode's non-image feature columns, one row per control tick."""
    cols = {OBS_STATE: ep.state.astype(np.float32), ACTION: ep.action.astype(np.float32)}
    if GRIPPER in features:
        cols[GRIPPER] = ep.extras["gripper"][:, :1].astype(np.float32)
    if ee_delta is not None:
        cols[EE_POSE] = ep.extras["ee_pose"].astype(np.float32)
        cols[EE_DELTA] = ee_delta.astype(np.float32)
    for cam in cameras:
        cols[valid_key(cam)] = (np.asarray(ep.image_index[cam]) >= 0).astype(np.float32)[:, None]
    return cols
