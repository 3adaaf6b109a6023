"""The tool-motion action space: what every body shares, and its decoding through one body's kinematics.

A chunk in tool space is, for each of its ``C`` ticks ``s + 1 .. s + C`` (the ticks a window's
actions command), the tool point's displacement from where it is at the window's start in units
of the robot's reach, the rotation from the start orientation to the tick's as a rotation vector
(base frame), and the gripper command normalized with the robot's own statistics (``-1`` .. ``1``,
the unified tensor's last column). The generator lays every task out in units of each robot's
reach, so these quantities mean the same on every body; joint angles do not.

``decode_tool_chunk`` turns such a chunk into the body's own normalized actions: for a
joint-position robot, the tool poses are solved back with warm-started inverse kinematics on the
robot's Drake model from its current joint state (``sim_eval.kinematics.solve_ik_chain``); for an
end-effector-delta robot they become its per-tick deltas. Nothing is clipped: an IK that fails
returns its best configuration, which the Drake validation then judges.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from assets.core.feature_keys import ACTION, EE_POSE, OBS_STATE
from assets.windows.prepare import normalizer
from models.ravla.configuration_ravla import TOOL_DIM
from sim_eval.rotations import quat_to_matrix

if TYPE_CHECKING:
    from models.ravla.windows import EpisodeTensors


def tool_chunk(e: EpisodeTensors, start: int, chunk_size: int) -> np.ndarray:
    """(C, 7) the recorded tool motion of the window at ``start`` (ticks past the end repeat the last)."""
    from sim_eval.kinematics import matrix_to_rotvec

    pose = e.raw.features[EE_POSE]
    T = e.n_ticks
    ticks = np.minimum(np.arange(start + 1, start + chunk_size + 1), T - 1)
    R0 = quat_to_matrix(pose[start, 3:7])
    out = np.zeros((chunk_size, TOOL_DIM), np.float32)
    out[:, :3] = (pose[ticks, :3] - pose[start, :3]) / e.reach
    for c, t in enumerate(ticks):
        out[c, 3:6] = matrix_to_rotvec(quat_to_matrix(pose[t, 3:7]) @ R0.T)
    a_ticks = np.minimum(np.arange(start, start + chunk_size), T - 1)
    out[:, 6] = e.actions[a_ticks, e.action_cols[-1]]
    return out


def tool_chunks(ws, rows: np.ndarray | None = None) -> np.ndarray:
    """(N, C, 7) ``tool_chunk`` of every window of a ``WindowSet`` (or of ``rows``)."""
    C = ws.arrays["actions"].shape[1]
    rows = np.arange(len(ws)) if rows is None else rows
    return np.stack([tool_chunk(ws.episodes[ws.episode[r]], int(ws.start[r]), C) for r in rows]).astype(np.float32)


def decode_tool_chunk(
    e: EpisodeTensors, start: int, chunk: np.ndarray, stats: dict, width: int, orientation: bool = True
) -> np.ndarray:
    """(C, W) the body's normalized actions (unified layout) for a (C, 7) per-tick tool-space chunk from
    the window at ``start``: IK on the robot's Drake model (joint position) or per-tick deltas (ee delta).
    ``orientation=False`` decodes the tool positions only (IK on positions; an end-effector-delta robot is
    commanded no rotation)."""
    return decode_at(*episode_args(e, start), e.action_cols, chunk, stats, width, orientation)


def episode_args(e: EpisodeTensors, start: int) -> tuple:
    """(robot, convention, joint state, tool pose, reach) of an episode at ``start``, as the decoders take them."""
    return e.robot, e.convention, e.raw.features[OBS_STATE][start], e.raw.features[EE_POSE][start], e.reach


def decode_at(
    robot: str,
    convention: str,
    state: np.ndarray,
    pose: np.ndarray,
    reach: float,
    action_cols: np.ndarray,
    chunk: np.ndarray,
    stats: dict,
    width: int,
    orientation: bool = True,
) -> np.ndarray:
    """``decode_tool_chunk`` from a raw joint state and tool pose (p_WG, quaternion wxyz) [base frame]."""
    from sim_eval.kinematics import ee_deltas_from_poses, kinematics_for, rotvec_to_matrix, solve_ik_chain

    chunk = np.asarray(chunk, float)
    C = len(chunk)
    p0, R0 = np.asarray(pose[:3], float), quat_to_matrix(pose[3:7])
    P = p0[None] + chunk[:, :3] * reach
    Rs = np.stack([rotvec_to_matrix(r) @ R0 for r in chunk[:, 3:6]])
    n_act = normalizer(stats, robot, convention, ACTION)
    dims = len(action_cols)
    native = np.zeros((C, dims))
    if convention == "joint_position":
        kin = kinematics_for(robot)
        q0 = np.asarray(state, float)[: kin.dof]
        qs, _ = solve_ik_chain(kin, P, Rs if orientation else None, q0)
        native[:, : dims - 1] = qs[:, : dims - 1]
    else:  # positions only: the orientation is held (no rotation commanded)
        R_path = Rs if orientation else np.broadcast_to(R0, Rs.shape)
        native[:, : dims - 1] = ee_deltas_from_poses(p0, R0, P, R_path)[:, : dims - 1]
    out = np.zeros((C, width), np.float32)
    out[:, action_cols] = n_act.normalize(native, clip=False)
    out[:, action_cols[-1]] = chunk[:, 6]  # the gripper is already in normalized units
    return out


def decode_tool_chunks(ws, chunks: np.ndarray, stats: dict, orientation: bool = True) -> np.ndarray:
    """(N, C, W) ``decode_tool_chunk`` of every window of a ``WindowSet``."""
    W = ws.arrays["actions"].shape[2]
    out = np.zeros((len(ws), chunks.shape[1], W), np.float32)
    for r in range(len(ws)):
        e = ws.episodes[ws.episode[r]]
        out[r] = decode_tool_chunk(e, int(ws.start[r]), chunks[r], stats, W, orientation)
    return out


# --- the same motion on a clock of its own --------------------------------------------------------
# Bodies run at different control rates (10 to 30 Hz here), so a chunk of C ticks spans a different
# time on each. A policy that predicts the tool's motion at fixed times after the window's start
# (``time_grid``) says the same thing to every body; each samples it at its own ticks (``at_ticks``).
TIME_STEP_S = 0.1


def time_grid(chunk_size: int, step_s: float = TIME_STEP_S) -> np.ndarray:
    """(C,) the times [s] after a window's start at which a time-based tool chunk is given."""
    return step_s * np.arange(1, chunk_size + 1)


def _interp_rows(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(x, xp, fp[:, j]) for j in range(fp.shape[1])], 1)


def tool_trajectory(e: EpisodeTensors, start: int, grid: np.ndarray) -> np.ndarray:
    """(len(grid), 7) the recorded tool motion of the window at ``start`` at ``grid`` seconds after it
    (linear between ticks; past the episode's end, its last pose)."""
    from sim_eval.kinematics import matrix_to_rotvec

    pose = e.raw.features[EE_POSE]
    T, rate = e.n_ticks, e.rate_hz
    horizon = min(T - 1, start + int(np.ceil(grid[-1] * rate)) + 1)
    ticks = np.arange(start, horizon + 1)
    R0 = quat_to_matrix(pose[start, 3:7])
    rel = np.zeros((len(ticks), TOOL_DIM))
    rel[:, :3] = (pose[ticks, :3] - pose[start, :3]) / e.reach
    for i, t in enumerate(ticks):
        rel[i, 3:6] = matrix_to_rotvec(quat_to_matrix(pose[t, 3:7]) @ R0.T)
    # row k of the actions commands tick k + 1: the gripper command reaching tick t is actions[t - 1]
    rel[:, 6] = e.actions[np.maximum(ticks - 1, 0), e.action_cols[-1]]
    t_rel = (ticks - start) / rate
    return _interp_rows(np.asarray(grid, float), t_rel, rel).astype(np.float32)


def at_ticks(traj: np.ndarray, grid: np.ndarray, rate_hz: float, chunk_size: int) -> np.ndarray:
    """(C, 7) a time-based tool chunk sampled at a body's ticks ``1 .. C`` after the window's start
    (the motion starts from rest at time 0; beyond the grid's end it holds its last value)."""
    t = np.arange(1, chunk_size + 1) / rate_hz
    xp = np.concatenate([[0.0], grid])
    fp = np.vstack([np.concatenate([np.zeros(6), traj[:1, 6]]), traj])
    return _interp_rows(t, xp, fp).astype(np.float32)


VELOCITY_HEADROOM = 0.95  # time-scaled chunks use at most this share of each joint's velocity limit
TIME_SCALING_ROUNDS = 3  # re-solves after slowing down (IK's path changes with the targets' spacing)


def joint_speed_ratio(robot: str, convention: str, state, action_cols, rate_hz: float, chunk, stats: dict) -> float:
    """The largest |dq| * rate / velocity limit over a decoded normalized (C, W) chunk of a joint-position
    robot, from its raw joint state ``state`` (0 for other conventions)."""
    from sim_eval.robots.descriptor import descriptor_for

    if convention != "joint_position":
        return 0.0
    d = descriptor_for(robot)
    n_act = normalizer(stats, robot, convention, ACTION)
    q = n_act.unnormalize(np.asarray(chunk, float)[:, action_cols], clip=False)[:, : d.dof]
    q = np.vstack([np.asarray(state, float)[: d.dof], q])
    return float((np.abs(np.diff(q, axis=0)) * rate_hz / np.asarray(d.joint_velocity, float)).max())


def decode_trajectory(
    robot: str,
    convention: str,
    state: np.ndarray,
    pose: np.ndarray,
    reach: float,
    rate_hz: float,
    action_cols: np.ndarray,
    trajectory: np.ndarray,
    stats: dict,
    width: int,
    orientation: bool,
    time_factor: float = 1.0,
    headroom: float = VELOCITY_HEADROOM,
) -> np.ndarray:
    """(C, W) normalized actions of one robot for a tool-space policy's (C, 7) time-grid output: sampled at
    the robot's ticks (``at_ticks``; on the body's clock, ``time_factor`` reference seconds per second,
    ``models.ravla.body_speed``) and decoded (``decode_at``).

    The time grid is the same on every body, but a body's joints may not follow a tool motion as fast as
    the sources' did: where the decoded joints of a joint-position robot would move faster than
    ``headroom`` of a velocity limit, the motion is sampled slower by that factor (uniform time
    scaling of the predicted path with the body's own limits, part of decoding for that body) and
    solved again, up to ``TIME_SCALING_ROUNDS`` times."""
    C = len(trajectory)
    grid = time_grid(C)
    args = (robot, convention, state, pose, reach, action_cols)
    slow = 1.0 / time_factor
    out = decode_at(*args, at_ticks(trajectory, grid, rate_hz * slow, C), stats, width, orientation)
    for _ in range(TIME_SCALING_ROUNDS):
        ratio = joint_speed_ratio(robot, convention, state, action_cols, rate_hz, out, stats) / headroom
        if ratio <= 1.0:
            break
        slow *= ratio
        out = decode_at(*args, at_ticks(trajectory, grid, rate_hz * slow, C), stats, width, orientation)
    return out


def decode_policy_chunks(ws, trajectories: np.ndarray, stats: dict, orientation: bool) -> np.ndarray:
    """(N, C, W) each window's normalized actions for a tool-space policy's (N, C, 7) time-grid output
    (``decode_trajectory`` with the window's robot, joint state, tool pose and body clock; ``orientation``:
    the policy's ``RAVLAConfig.ik_orientation``)."""
    C, W = ws.arrays["actions"].shape[1:]
    out = np.zeros((len(ws), C, W), np.float32)
    for r in range(len(ws)):
        e = ws.episodes[ws.episode[r]]
        s = int(ws.start[r])
        out[r] = decode_trajectory(
            *episode_args(e, s), e.rate_hz, e.action_cols, trajectories[r], stats, W, orientation, e.clock
        )
    return out
