"""Recorded robot motion replayed in Drake: tool-pose states solved to joints, action chunks validated.

A recording's state is either joint positions (our own recordings, ROS 2 joint states, LeRobot
datasets of registered robots) or an end-effector pose (RLDS datasets such as BridgeData V2:
x, y, z, roll, pitch, yaw, gripper). A pose state is first replayed on the robot: warm-started
IK of every recorded pose, which tells how much of the recorded motion the registered model can
reach and follow within its joint speed limits; the IK solutions are then the start states of
the action chunks. Episodes of robots that are not registered are skipped with that reason.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from pydrake.math import RollPitchYaw

from sim_eval.kinematics import kinematics_for, solve_ik_chain
from sim_eval.robots.registry import get_spec
from sim_eval.validation import ValidationResult, joint_speeds, validate_chunk

EE_POSE_STATE = ("x", "y", "z", "roll", "pitch", "yaw")  # an end-effector pose state (RLDS), then the gripper


def state_is_ee_pose(state_names: Iterable[str]) -> bool:
    """Whether a state's first six columns are a tool pose (x, y, z, roll, pitch, yaw) rather than joints."""
    return tuple(state_names)[:6] == EE_POSE_STATE


def replay_ee_states(robot: str, states: np.ndarray) -> tuple[dict, np.ndarray]:
    """Recorded tool poses (T, >= 6: x y z [m], roll pitch yaw [rad], base frame) replayed on ``robot``.

    Every pose is solved by IK warm-started from the previous tick (the first from home), once for
    the position alone and once for the full pose (roll-pitch-yaw read as Drake's
    ``RollPitchYaw``: R = Rz(yaw) Ry(pitch) Rx(roll)). A tick is *within limits* when its full-pose
    solution exists and the joint speeds from the previous tick stay within the velocity limits at
    the robot's control rate (IK solutions lie within the position limits by construction).

    Returns the summary (shares of ticks, largest errors) and the joint path of the full-pose
    solve, with the position-only solution where the full pose is out of reach.
    """
    spec, kin = get_spec(robot), kinematics_for(robot)
    states = np.asarray(states, dtype=float)
    if states.ndim != 2 or states.shape[1] < 6:
        raise ValueError(f"robot '{robot}': an end-effector state needs 6 columns, got shape {states.shape}")
    P = states[:, :3]
    Rs = np.stack([RollPitchYaw(*row[3:6]).ToRotationMatrix().matrix() for row in states])
    q_pos, res_pos = solve_ik_chain(kin, P, None, kin.home)
    q_pose, res_pose = solve_ik_chain(kin, P, Rs, q_pos[0])
    pos_ok = np.array([r.success for r in res_pos])
    pose_ok = np.array([r.success for r in res_pose])
    q_path = np.where(pose_ok[:, None], q_pose, q_pos)
    speeds = joint_speeds(q_path, None, spec.control_rate_hz)
    speed_ok = np.ones(len(states), dtype=bool)
    speed_ok[1:] = np.all(speeds[1:] <= kin.velocity + 1e-9, axis=1)
    within = pose_ok & speed_ok
    n = len(states)
    summary = {
        "ticks": n,
        "reachable_position": round(float(pos_ok.mean()), 4) if n else float("nan"),
        "reachable_pose": round(float(pose_ok.mean()), 4) if n else float("nan"),
        "within_velocity": round(float(speed_ok.mean()), 4) if n else float("nan"),
        "within_limits": round(float(within.mean()), 4) if n else float("nan"),
        "max_position_error_m": round(max(r.position_error for r in res_pos), 5) if n else float("nan"),
        "max_rotation_error_rad": round(max(r.rotation_error for r in res_pose), 5) if n else float("nan"),
        "peak_speed_share": round(float(np.nanmax(speeds[1:] / kin.velocity)), 4) if n > 1 else float("nan"),
    }
    return summary, q_path


def validate_episode(robot: str, actions: np.ndarray, states: np.ndarray, chunk_size: int) -> list[ValidationResult]:
    """A recorded episode cut into consecutive chunks of ``chunk_size`` actions, each validated from
    the joint state recorded at its first tick (the arm columns of ``states``)."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    dof = get_spec(robot).dof
    return [
        validate_chunk(robot, actions[s : s + chunk_size], states[s, :dof], check_collision=True)
        for s in range(0, len(actions), chunk_size)
    ]


def episode_summary(results: list[ValidationResult]) -> dict:
    kinds = results[0].counts if results else {}
    return {
        "chunks": len(results),
        "executable": int(sum(r.executable for r in results)),
        "violations": {k: int(sum(r.counts.get(k, 0) for r in results)) for k in kinds},
    }


def unregistered_reason(robot: str) -> str:
    return f"unregistered_robot: robot '{robot}' is not in the embodiment registry (register it in a robots file)"


def replay_metrics(per_episode: dict) -> dict[str, float]:
    """Tick-weighted shares of the replayed tool-pose states, per robot (``drake/<robot>/replay_*``)."""
    by_robot: dict[str, list[dict]] = {}
    for uid, s in per_episode.items():
        if "replay" in s:
            by_robot.setdefault(uid.split("/")[0], []).append(s["replay"])
    out = {}
    for robot, reps in by_robot.items():
        ticks = np.array([r["ticks"] for r in reps], float)
        for k in ("reachable_position", "reachable_pose", "within_velocity", "within_limits"):
            out[f"drake/{robot}/replay_{k}"] = float(np.dot(ticks, [r[k] for r in reps]) / ticks.sum())
        out[f"drake/{robot}/replay_ticks"] = float(ticks.sum())
    return out
