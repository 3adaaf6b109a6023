"""The tool-motion action space on real Drake kinematics: a recorded chunk encoded to tool space and
decoded back through the robot's own IK (joint position) or per-tick deltas (ee delta) reproduces the
robot's normalized actions; the time grid, ``tool_trajectory`` and ``at_ticks`` on constant-velocity
motion, where linear interpolation is exact, at their boundaries (a window at the last tick, the grid's
first and last times, past the episode's end)."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RotationMatrix

from assets.core.feature_keys import ACTION, EE_DELTA, EE_POSE, OBS_STATE
from assets.windows.prepare import EpisodeArrays, normalizer
from models.ravla.configuration_ravla import TOOL_DIM, RAVLAConfig
from models.ravla.tool_space import (
    TIME_STEP_S,
    at_ticks,
    decode_policy_chunks,
    decode_tool_chunk,
    time_grid,
    tool_chunk,
    tool_chunks,
    tool_trajectory,
)
from models.ravla.windows import Features, episode_tensors, texts_needed, window_set
from sim_eval.kinematics import kinematics_for, matrix_to_rotvec, rotvec_to_matrix, solve_ik_chain
from sim_eval.rotations import quat_to_matrix

CFG = RAVLAConfig(action_space="tool")
C, W = CFG.chunk_size, CFG.action_width
INFO_NONE = {"instruction": "push the red cube to the left", "calibration": None}


def _tensors(ep: EpisodeArrays, stats: dict):
    return episode_tensors(ep, {ep.uid: INFO_NONE}, stats, CFG)


def _by_uid(data) -> dict:
    return {e.uid: e for e in data["episodes"]}


def _expected(e, s: int) -> np.ndarray:
    """The window's recorded normalized actions, the last row repeated past the end (as tool_chunk does)."""
    return e.actions[np.minimum(np.arange(s, s + C), e.n_ticks - 1)]


def _ik_path(kin_tools, robot: str, T: int, orientation: bool) -> tuple[np.ndarray, np.ndarray]:
    """A joint path as warm-started IK follows a smooth tool path (3 cm circle, slow turn) from the centre."""
    kin = kinematics_for(robot)
    q0 = np.asarray(kin_tools.centres[robot], float)
    p0, R0 = kin.pose(q0)
    t = np.arange(1, T) / (T - 1)
    P = p0 + 0.03 * np.column_stack([0.5 * np.sin(2 * np.pi * t), 0.5 * (1 - np.cos(2 * np.pi * t)), 0.3 * t])
    Rs = np.stack([rotvec_to_matrix(np.array([0.2, -0.1, 0.3]) * tt) @ R0 for tt in t]) if orientation else None
    qs, res = solve_ik_chain(kin, P, Rs, q0)
    assert all(r.success for r in res)
    return np.vstack([q0, qs]), 0.5 + 0.5 * np.cos(np.pi * np.arange(T) / (T - 1))


# --- tool_chunk ----------------------------------------------------------------------------------
def test_tool_chunk_is_the_recorded_displacement_rotation_and_gripper(kinematic_data):
    e = _tensors(_by_uid(kinematic_data)["so101/kin0"], kinematic_data["stats"])
    pose, s = e.raw.features[EE_POSE], 3
    ch = tool_chunk(e, s, C)
    assert ch.shape == (C, TOOL_DIM) and ch.dtype == np.float32
    R0 = RotationMatrix(Quaternion(pose[s, 3:7] / np.linalg.norm(pose[s, 3:7]))).matrix()
    for c in range(C):
        t = s + c + 1
        np.testing.assert_allclose(ch[c, :3], (pose[t, :3] - pose[s, :3]) / e.reach, atol=1e-6)
        Rt = RotationMatrix(Quaternion(pose[t, 3:7] / np.linalg.norm(pose[t, 3:7]))).matrix()
        np.testing.assert_allclose(ch[c, 3:6], matrix_to_rotvec(Rt @ R0.T), atol=1e-6)
        assert ch[c, 6] == e.actions[s + c, W - 1]  # the command that reaches tick s + c + 1


def test_tool_chunk_past_the_end_repeats_the_last_pose(kinematic_data):
    e = _tensors(_by_uid(kinematic_data)["so101/kin1"], kinematic_data["stats"])
    T = e.n_ticks
    last = tool_chunk(e, T - 1, C)  # a window at the last tick: no motion at all
    np.testing.assert_array_equal(last[:, :6], 0.0)
    np.testing.assert_array_equal(last[:, 6], e.actions[T - 1, W - 1])
    before = tool_chunk(e, T - 2, C)  # one tick of motion, then that pose held
    assert np.abs(before[0, :6]).max() > 1e-3
    np.testing.assert_array_equal(before[1:, :6], np.broadcast_to(before[0, :6], (C - 1, 6)))
    np.testing.assert_array_equal(before[:2, 6], e.actions[[T - 2, T - 1], W - 1])
    np.testing.assert_array_equal(before[2:, 6], e.actions[T - 1, W - 1])


# --- the round trip through the robot's kinematics -------------------------------------------------
def _round_trip(e, stats, orientation: bool, starts=None) -> tuple[float, float]:
    """(max |normalized action error| over the robot's columns, max joint error [rad]) of every window."""
    n_act = normalizer(stats, e.robot, e.convention, ACTION)
    worst_n = worst_rad = 0.0
    for s in range(e.n_ticks) if starts is None else starts:
        dec = decode_tool_chunk(e, s, tool_chunk(e, s, C), stats, W, orientation=orientation)
        assert dec.shape == (C, W) and dec.dtype == np.float32
        np.testing.assert_array_equal(dec[:, ~e.action_mask], 0.0)  # nothing outside the robot's columns
        np.testing.assert_array_equal(dec[:, W - 1], tool_chunk(e, s, C)[:, 6])  # the gripper passes through
        ref = _expected(e, s)
        worst_n = max(worst_n, float(np.abs(dec - ref)[:, e.action_cols].max()))
        native = n_act.unnormalize(dec[:, e.action_cols], clip=False)
        raw = e.raw.features[ACTION][np.minimum(np.arange(s, s + C), e.n_ticks - 1)]
        worst_rad = max(worst_rad, float(np.abs(native - raw)[:, :-1].max()))
    return worst_n, worst_rad


def test_round_trip_so101_reproduces_the_joint_actions(kinematic_data):
    """5 DoF and a full pose: the IK solution is locally unique, so the recorded joints come back to the
    IK's tolerances (measured over every window of three episodes: at most 0.021 normalized, 5.3e-3 rad;
    the IK stops at 1 mm / 0.01 rad)."""
    stats = kinematic_data["stats"]
    for uid in ("so101/kin0", "so101/kin1", "so101/kin2"):
        worst_n, worst_rad = _round_trip(_tensors(_by_uid(kinematic_data)[uid], stats), stats, True)
        assert worst_n < 0.025, uid
        assert worst_rad < 6e-3, uid


def test_round_trip_panda_reproduces_an_ik_followed_path(kinematic_data, kin_tools):
    """7 DoF: a recorded path that warm-started IK follows (as the decoder does) comes back (measured:
    2.5e-4 rad, 0.001 normalized)."""
    stats = kinematic_data["stats"]
    e = _tensors(kin_tools.from_path("panda", 7, *_ik_path(kin_tools, "panda", 24, True)), stats)
    worst_n, worst_rad = _round_trip(e, stats, True, starts=range(0, e.n_ticks, 2))
    assert worst_n < 0.002
    assert worst_rad < 5e-4


def test_round_trip_panda_on_any_joint_path_reaches_the_recorded_tool_poses(kinematic_data):
    """A redundant arm's recorded null-space motion is not in the tool's motion: the decoded joints may
    differ, but they put the tool on every recorded pose to the IK's tolerances (1 mm, 0.01 rad)."""
    stats = kinematic_data["stats"]
    e = _tensors(_by_uid(kinematic_data)["panda/kin0"], stats)
    n_act = normalizer(stats, "panda", "joint_position", ACTION)
    kin = kinematics_for("panda")
    pose = e.raw.features[EE_POSE]
    for s in (0, 5, 11):
        dec = decode_tool_chunk(e, s, tool_chunk(e, s, C), stats, W)
        q = n_act.unnormalize(dec[:, e.action_cols], clip=False)[:, :7]
        for c in range(C):
            t = min(s + c + 1, e.n_ticks - 1)
            p, R = kin.pose(q[c])
            assert np.linalg.norm(p - pose[t, :3]) < 1e-3
            assert np.linalg.norm(matrix_to_rotvec(R @ quat_to_matrix(pose[t, 3:7]).T)) < 1e-2


def test_round_trip_ur5_is_exact_to_float_precision(kinematic_data):
    stats = kinematic_data["stats"]
    for uid in ("ur5/kin0", "ur5/kin1"):
        e = _tensors(_by_uid(kinematic_data)[uid], stats)
        worst_n, _ = _round_trip(e, stats, True)
        assert worst_n < 2e-6, uid  # measured 6e-7: the float32 chunk


def test_position_only_decode_of_an_ee_delta_body_commands_no_rotation(kinematic_data):
    stats = kinematic_data["stats"]
    e = _tensors(_by_uid(kinematic_data)["ur5/kin0"], stats)
    n_act = normalizer(stats, e.robot, e.convention, ACTION)
    zero_rot = n_act.normalize(np.zeros((1, len(e.action_cols))), clip=False)[0][3:6]
    for s in (0, 5, e.n_ticks - 1):
        dec = decode_tool_chunk(e, s, tool_chunk(e, s, C), stats, W, orientation=False)
        full = decode_tool_chunk(e, s, tool_chunk(e, s, C), stats, W, orientation=True)
        np.testing.assert_allclose(dec[:, e.action_cols[:3]], full[:, e.action_cols[:3]], atol=2e-6)  # positions
        np.testing.assert_allclose(dec[:, e.action_cols[3:6]], np.broadcast_to(zero_rot, (C, 3)), atol=1e-6)


def test_position_only_decode_on_5_dof(kinematic_data, kin_tools):
    """``orientation=False`` on so101: a path that position-only IK follows comes back (measured 0.005
    normalized, 1.2e-3 rad); on any path the decoded joints put the tool point on the recorded positions."""
    stats = kinematic_data["stats"]
    e = _tensors(kin_tools.from_path("so101", 8, *_ik_path(kin_tools, "so101", 24, False)), stats)
    worst_n, worst_rad = _round_trip(e, stats, False, starts=range(0, e.n_ticks, 2))
    assert worst_n < 0.007
    assert worst_rad < 1.7e-3
    # Any recorded path: the tool positions are reached (the wrist is free, so its joints may differ).
    e = _tensors(_by_uid(kinematic_data)["so101/kin0"], stats)
    n_act = normalizer(stats, "so101", "joint_position", ACTION)
    kin = kinematics_for("so101")
    for s in (0, 9):
        dec = decode_tool_chunk(e, s, tool_chunk(e, s, C), stats, W, orientation=False)
        q = n_act.unnormalize(dec[:, e.action_cols], clip=False)[:, :5]
        t = np.minimum(np.arange(s + 1, s + C + 1), e.n_ticks - 1)
        reached = np.array([kin.pose(qc)[0] for qc in q])
        assert np.linalg.norm(reached - e.raw.features[EE_POSE][t, :3], axis=1).max() < 1e-3


# --- the time grid ---------------------------------------------------------------------------------
def test_time_grid_values():
    assert TIME_STEP_S == 0.1
    np.testing.assert_allclose(time_grid(3), [0.1, 0.2, 0.3], rtol=0, atol=1e-15)
    np.testing.assert_allclose(time_grid(2, step_s=0.25), [0.25, 0.5])
    assert time_grid(16)[-1] == pytest.approx(1.6) and len(time_grid(16)) == 16
    assert time_grid(0).shape == (0,)


V = np.array([0.02, -0.01, 0.005])  # [m / tick]
OMEGA = np.array([0.01, 0.02, -0.015])  # [rad / tick] about a fixed axis: the rotation vector is linear in time


def _constant_velocity(kin_tools, robot: str, T: int = 40) -> EpisodeArrays:
    """The tool moves at constant velocity and turns at a constant rate; the gripper command ramps linearly."""
    KIN_CONVENTIONS, KIN_CENTRES, quat_wxyz = kin_tools.conventions, kin_tools.centres, kin_tools.quat_wxyz

    k = np.arange(T)
    R0 = rotvec_to_matrix(np.array([0.3, -0.2, 0.1]))
    p = np.array([0.3, 0.1, 0.2]) + k[:, None] * V
    pose = np.column_stack([p, [quat_wxyz(rotvec_to_matrix(OMEGA * i) @ R0) for i in k]])
    g = 0.1 + 0.02 * np.minimum(k, T - 2)  # row k's gripper command (it reaches tick k + 1); the last row repeats
    dof = len(KIN_CENTRES[robot])
    state = np.column_stack([np.tile(KIN_CENTRES[robot], (T, 1)), np.full(T, 0.5)])
    if KIN_CONVENTIONS[robot] == "joint_position":
        action = np.column_stack([state[:, :dof], g])
    else:
        action = np.column_stack([np.tile(V, (T, 1)), np.tile(OMEGA, (T, 1)), g])
    delta = np.column_stack([np.tile(V, (T, 1)), np.tile(OMEGA, (T, 1)), g])
    return EpisodeArrays(
        f"{robot}/cv",
        robot,
        0,
        KIN_CONVENTIONS[robot],
        {OBS_STATE: state, ACTION: action, EE_POSE: pose, EE_DELTA: delta},
    )


@pytest.mark.parametrize("robot", ["ur5", "so101"])  # 10 and 30 Hz
def test_tool_trajectory_of_constant_velocity_is_the_exact_displacement(robot, kinematic_data, kin_tools):
    e = _tensors(_constant_velocity(kin_tools, robot), kinematic_data["stats"])
    rate, T, s = e.rate_hz, e.n_ticks, 4
    grid = time_grid(C)
    traj = tool_trajectory(e, s, grid)
    assert traj.shape == (C, TOOL_DIM) and traj.dtype == np.float32
    ticks_moved = np.minimum(grid * rate, T - 1 - s)  # past the episode's end: its last pose
    np.testing.assert_allclose(traj[:, :3], ticks_moved[:, None] * V / e.reach, atol=1e-6)
    np.testing.assert_allclose(traj[:, 3:6], ticks_moved[:, None] * OMEGA, atol=1e-6)
    if rate == 10:  # 1.6 s is 16 ticks: inside the 40-tick episode
        assert ticks_moved[-1] == pytest.approx(16)
    else:  # 1.6 s is 48 ticks: the trajectory holds the last pose from tick 39 on
        held = grid * rate >= T - 1 - s - 1e-9
        assert held.sum() == 5 and not held[10]  # 1.1 s = 33 ticks < 35; 1.2 s = 36 ticks >= 35
        np.testing.assert_array_equal(traj[held, :6], np.broadcast_to(traj[-1, :6], (held.sum(), 6)))
    # The gripper command reaching tick t is actions[t - 1]: linear, so exact between ticks.
    g_norm = e.actions[:, W - 1]
    slope = g_norm[1] - g_norm[0]
    expected_g = g_norm[0] + slope * (s + np.minimum(grid * rate, T - 1 - s) - 1)
    np.testing.assert_allclose(traj[:, 6], expected_g, atol=1e-5)
    # At time 0 the motion is zero and the gripper is the command in force.
    at0 = tool_trajectory(e, s, np.array([0.0, 0.1]))
    np.testing.assert_array_equal(at0[0, :6], 0.0)
    assert at0[0, 6] == pytest.approx(g_norm[s - 1])


@pytest.mark.parametrize("robot", ["ur5", "so101"])  # 10 Hz: ticks on the grid; 30 Hz: between grid points
def test_at_ticks_of_the_trajectory_is_the_tool_chunk_for_constant_velocity(robot, kinematic_data, kin_tools):
    e = _tensors(_constant_velocity(kin_tools, robot), kinematic_data["stats"])
    grid = time_grid(C)
    last_exact = e.n_ticks - 1 - int(round(grid[0] * e.rate_hz))  # the grid's first time still inside the episode
    for s in (2, 17, last_exact):
        chunk = tool_chunk(e, s, C)
        sampled = at_ticks(tool_trajectory(e, s, grid), grid, e.rate_hz, C)
        assert sampled.shape == (C, TOOL_DIM) and sampled.dtype == np.float32
        np.testing.assert_allclose(sampled[:, :6], chunk[:, :6], atol=1e-6)
        first = int(round(grid[0] * e.rate_hz)) - 1  # the first tick at or after the grid's first time
        np.testing.assert_allclose(sampled[first:, 6], chunk[first:, 6], atol=1e-6)
        # Before the grid's first time the gripper is the first grid value (the motion starts from rest).
        np.testing.assert_array_equal(sampled[:first, 6], tool_trajectory(e, s, grid)[0, 6])
        if e.rate_hz == 30:
            assert first == 2 and abs(sampled[0, 6] - chunk[0, 6]) > 1e-3
    # One tick later the motion stops before the grid's first time: the ramp from rest is no longer exact
    # (30 Hz) while on a 10 Hz body every tick is a grid time, so nothing is interpolated.
    s = last_exact + 1
    sampled = at_ticks(tool_trajectory(e, s, grid), grid, e.rate_hz, C)
    gap = np.abs(sampled[:, :6] - tool_chunk(e, s, C)[:, :6]).max()
    assert (gap > 1e-3) if e.rate_hz == 30 else (gap < 1e-6)


def test_at_ticks_boundaries_zero_at_time_zero_and_hold_past_the_grid():
    grid = time_grid(4)  # 0.1 .. 0.4 s
    traj = np.arange(4 * TOOL_DIM, dtype=np.float32).reshape(4, TOOL_DIM) + 1.0
    out = at_ticks(traj, grid, 30.0, C)
    # Ticks 1 and 2 (1/30, 2/30 s) lie between time 0 (zero motion) and the first grid point.
    np.testing.assert_allclose(out[0, :6], traj[0, :6] / 3, rtol=1e-6)
    np.testing.assert_allclose(out[1, :6], traj[0, :6] * 2 / 3, rtol=1e-6)
    np.testing.assert_allclose(out[2], traj[0], rtol=1e-6)  # exactly on the first grid time
    np.testing.assert_allclose(out[10], traj[2] + (traj[3] - traj[2]) * (11 / 30 - 0.3) / 0.1, rtol=1e-5)
    np.testing.assert_allclose(out[11], traj[3], rtol=1e-6)  # 12 / 30 = 0.4 s: the grid's last time
    np.testing.assert_array_equal(out[12:], np.broadcast_to(traj[3], (C - 12, TOOL_DIM)))  # held beyond it
    out10 = at_ticks(traj, grid, 10.0, C)
    np.testing.assert_allclose(out10[:4], traj, rtol=1e-6)  # 10 Hz ticks are the grid times
    np.testing.assert_array_equal(out10[4:], np.broadcast_to(traj[3], (C - 4, TOOL_DIM)))


# --- a policy's time-grid output decoded for every window -------------------------------------------
def test_decode_policy_chunks_shape_columns_and_the_recorded_motion(kinematic_data):
    eps = [_by_uid(kinematic_data)[u] for u in ("so101/kin0", "ur5/kin0")]
    info = {e.uid: INFO_NONE for e in eps}
    stats = kinematic_data["stats"]
    tensors = [episode_tensors(e, info, stats, CFG) for e in eps]
    feats = Features(visual={}, text={t: np.zeros(384, np.float32) for t in texts_needed(eps, info)})
    ws = window_set(tensors, 6, feats, CFG, kinematic_map=False)
    assert len(ws) == 8 and ws.robots == ["so101"] * 4 + ["ur5"] * 4
    np.testing.assert_array_equal(ws.arrays["scene"][:, :10], 0.0)  # no keypoints: no positions
    rng = np.random.default_rng(0)
    out = decode_policy_chunks(ws, rng.normal(0, 0.01, (len(ws), C, TOOL_DIM)).astype(np.float32), stats, False)
    assert out.shape == (len(ws), C, W) and out.dtype == np.float32
    for r in range(len(ws)):
        e = ws.episodes[ws.episode[r]]
        np.testing.assert_array_equal(out[r][:, ~e.action_mask], 0.0)
        assert np.abs(out[r][:, e.action_cols]).max() > 0
    # ur5 runs at 10 Hz: its ticks are the grid's times, so the recorded trajectory decodes to its actions.
    ur = np.flatnonzero(np.array(ws.robots) == "ur5")
    dec = decode_policy_chunks(ws.subset(ur), ws.arrays["tool"][ur], stats, orientation=True)
    m = ws.arrays["action_mask"][ur]
    np.testing.assert_allclose(dec * m, ws.arrays["actions"][ur], atol=2e-5)
    # and equals decode_tool_chunk of tool_chunks on those windows
    np.testing.assert_allclose(tool_chunks(ws, ur), ws.arrays["tool"][ur], atol=1e-6)


def test_window_set_with_the_gripper_in_the_joint_state(kinematic_data):
    e = _tensors(_by_uid(kinematic_data)["so101/kin0"], kinematic_data["stats"])
    assert e.raw.features[OBS_STATE].shape[1] == 6  # 5 joints + the gripper opening
    feats = Features(visual={}, text={t: np.zeros(384, np.float32) for t in texts_needed([e.raw], {e.uid: INFO_NONE})})
    ws = window_set([e], 6, feats, CFG)  # kinematic_map=True, as query windows are built
    assert len(e.joint_scale) == 5
    assert ws.arrays["jmap"].shape == (4, W, 3) and np.abs(ws.arrays["jmap"][:, :5]).max() > 0


def test_body_clock_runs_the_grid_at_the_bodys_pace_in_targets_and_decoding(kinematic_data):
    """A body clock of 2 (the body moves twice the reference pace): its windows' tool targets are the
    recorded motion at half the grid's times, and decoding them gives back the recorded actions for the
    ticks the grid covers (0.8 s of a 10 Hz ur5's 1.6 s chunk), the grid's last value after."""
    from dataclasses import replace

    from models.ravla.body_speed import BODY_CLOCK_KEY, SpeedModel

    e0 = _by_uid(kinematic_data)["ur5/kin0"]
    info = {e0.uid: INFO_NONE}
    stats = {**kinematic_data["stats"], BODY_CLOCK_KEY: SpeedModel(0.0, 0.0, 0.2, {"ur5": 0.4}).to_dict()}
    e = episode_tensors(e0, info, stats, CFG)
    assert e.clock == pytest.approx(2.0)
    assert episode_tensors(e0, info, stats, replace(CFG, clock="wall")).clock == 1.0
    feats = Features(visual={}, text={t: np.zeros(384, np.float32) for t in texts_needed([e0], info)})
    ws = window_set([e], 6, feats, CFG, kinematic_map=False)
    for r, s in enumerate(ws.start):
        np.testing.assert_allclose(ws.arrays["tool"][r], tool_trajectory(e, int(s), time_grid(C) / 2.0), atol=1e-7)
    dec = decode_policy_chunks(ws, ws.arrays["tool"], stats, orientation=True)
    m = ws.arrays["action_mask"]
    covered = C // 2
    np.testing.assert_allclose((dec * m)[:, :covered], ws.arrays["actions"][:, :covered], atol=2e-5)
    # the same targets decoded on wall seconds (an episode whose clock is 1) are another motion
    wall_e = episode_tensors(e0, info, stats, replace(CFG, clock="wall"))
    wall = decode_policy_chunks(
        window_set([wall_e], 6, feats, CFG, kinematic_map=False), ws.arrays["tool"], stats, True
    )
    assert np.abs((wall * m)[:, :covered] - ws.arrays["actions"][:, :covered]).max() > 1e-3  # the clock matters
