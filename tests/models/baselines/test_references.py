"""The reference predictions every experiment reports: ``hold`` (the current command kept), the per-robot
few-shot ridge (its leave-one-out lambda, the robots too thin to fit), and the bounds that see the truth
(``mean_action``, ``tool_ik`` through the robot's real Drake kinematics), scored with ``window_ape``."""

from __future__ import annotations

import numpy as np

from assets.core.feature_keys import ACTION, OBS_STATE
from assets.windows.prepare import normalizer
from models.baselines.references import (
    BOUNDS,
    REFERENCES,
    RIDGE_LAMBDAS,
    _loo_ridge,
    few_shot_ridge,
    hold_chunk,
    hold_chunks,
    mean_action_chunks,
    tool_ik_chunks,
)
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.training import window_ape
from models.ravla.windows import Features, episode_tensors, texts_needed, window_set

CFG = RAVLAConfig()
C, W = CFG.chunk_size, CFG.action_width


def _tensors(eps, stats):
    info = {e.uid: {"instruction": "push the red cube", "calibration": None} for e in eps}
    return [episode_tensors(e, info, stats, CFG) for e in eps], info


def _windows(eps, stats, stride: int = 1, full_only: bool = False):
    """Every window (kinematic_map=False: the joint state carries the gripper, see test_tool_space's xfail)."""
    tensors, info = _tensors(eps, stats)
    feats = Features(visual={}, text={t: np.zeros(384, np.float32) for t in texts_needed(eps, info)})
    ws = window_set(tensors, stride, feats, CFG, kinematic_map=False)
    if full_only:
        ws = ws.subset(np.flatnonzero(ws.arrays["action_mask"].any(2).all(1)))
    return ws


def _by_uid(data) -> dict:
    return {e.uid: e for e in data["episodes"]}


# --- hold ------------------------------------------------------------------------------------------
def test_hold_a_joint_position_robot_keeps_its_state_and_gripper(kinematic_data):
    stats = kinematic_data["stats"]
    (e,), _ = _tensors([_by_uid(kinematic_data)["so101/kin0"]], stats)
    n_act = normalizer(stats, "so101", "joint_position", ACTION)
    for s in (0, 7, e.n_ticks - 1):
        out = hold_chunk(e, s, C, stats, W)
        assert out.shape == (C, W) and out.dtype == np.float32
        state = e.raw.features[OBS_STATE][s]  # 5 joints + the gripper opening
        want = n_act.normalize(state[None], clip=False)[0]
        np.testing.assert_allclose(out[:, e.action_cols], np.broadcast_to(want, (C, 6)), atol=1e-6)
        np.testing.assert_array_equal(out[:, ~e.action_mask], 0.0)
        assert np.unique(out, axis=0).shape[0] == 1  # every tick the same


def test_hold_an_ee_delta_robot_commands_zero_motion_and_its_gripper(kinematic_data):
    stats = kinematic_data["stats"]
    (e,), _ = _tensors([_by_uid(kinematic_data)["ur5/kin1"]], stats)
    n_act = normalizer(stats, "ur5", "ee_delta", ACTION)
    s = 5
    out = hold_chunk(e, s, C, stats, W)
    g = e.raw.features[OBS_STATE][s, -1]
    want = n_act.normalize(np.array([[0, 0, 0, 0, 0, 0, g]]), clip=False)[0]
    assert np.abs(want[:6]).max() > 0.01  # the normalized zero motion is not zero
    np.testing.assert_allclose(out[:, e.action_cols], np.broadcast_to(want, (C, 7)), atol=1e-6)
    np.testing.assert_array_equal(out[:, ~e.action_mask], 0.0)
    assert list(np.flatnonzero(e.action_mask)) == [0, 1, 2, 3, 4, 5, W - 1]


def test_hold_gripper_needs_a_state_as_wide_as_the_action(synthetic):
    """The state carries the gripper when it has as many entries as the action (boundary: exactly that
    many); a joint state one entry short has none, and hold keeps the gripper command in force
    (the action of the tick before; the first action at tick 0)."""
    by = {e.uid: e for e in synthetic["episodes"]}
    stats = synthetic["stats"]
    for uid, conv in (("so101/ep0", "joint_position"), ("ur5/ep0", "ee_delta")):
        e = episode_tensors(by[uid], synthetic["info"], stats, CFG)
        state = e.raw.features[OBS_STATE]
        assert state.shape[1] == len(e.action_cols) - 1  # one short: no gripper
        n_act = normalizer(stats, e.robot, conv, ACTION)
        out = hold_chunk(e, 3, C, stats, W)
        native = np.zeros(len(e.action_cols))
        if conv == "joint_position":
            native[:-1] = state[3]
        expect = n_act.normalize(native[None], clip=False)[0]
        np.testing.assert_allclose(out[0, e.action_cols[:-1]], expect[:-1], atol=1e-6)
        assert out[0, e.action_cols[-1]] == e.actions[2, e.action_cols[-1]]  # the command in force at tick 3
        assert hold_chunk(e, 0, C, stats, W)[0, e.action_cols[-1]] == e.actions[0, e.action_cols[-1]]


def test_hold_is_exact_on_an_episode_that_never_moves(kinematic_data, kin_tools):
    stats = kinematic_data["stats"]
    still = []
    for robot in ("so101", "panda", "ur5"):
        q = np.tile(kin_tools.centres[robot], (20, 1))
        still.append(kin_tools.from_path(robot, 9, q, np.full(20, 0.4)))
    ws = _windows(still, stats, stride=3)
    ape = window_ape(hold_chunks(ws, stats), ws)
    assert ape.shape == (len(ws),) and len(ws) == 21
    np.testing.assert_array_equal(ape, 0.0)


def test_mean_action_is_at_most_hold_and_masked(kinematic_data):
    stats = kinematic_data["stats"]
    eps = [_by_uid(kinematic_data)[u] for u in ("so101/kin0", "panda/kin1", "ur5/kin2")]
    ws = _windows(eps, stats, stride=2)
    mean, hold = mean_action_chunks(ws), hold_chunks(ws, stats)
    m = ws.arrays["action_mask"]
    assert mean.shape == ws.arrays["actions"].shape and mean.dtype == np.float32
    cols = m.any(1)  # (N, W): each window's robot's columns
    np.testing.assert_array_equal(mean[~np.broadcast_to(cols[:, None, :], m.shape)], 0.0)  # padding columns
    np.testing.assert_array_equal(mean, np.broadcast_to(mean[:, :1], mean.shape))  # held, also past the end
    a_mean, a_hold = window_ape(mean, ws), window_ape(hold, ws)
    assert (a_mean <= a_hold + 1e-7).all()  # the masked mean is the best constant chunk; hold is a constant chunk
    assert (a_mean < a_hold).mean() > 0.9 and a_hold.min() > 0.01
    r = int(np.flatnonzero(m[:, -1].any(1) == False)[0])  # noqa: E712  a window running past the end
    valid = m[r].any(1)
    want = ws.arrays["actions"][r][valid].mean(0)
    np.testing.assert_allclose(mean[r][valid], np.broadcast_to(want * m[r][0], (valid.sum(), W)), atol=1e-6)


# --- the few-shot ridge --------------------------------------------------------------------------
def _linear(ws, stats, B: np.ndarray | None, rng, noise: float = 0.0):
    """Random [state, ee] inputs and actions = hold + [state * mask, ee, 1] @ B (masked)."""
    a = ws.arrays
    a["state"] = rng.normal(size=a["state"].shape).astype(np.float32) * a["state_mask"]
    a["ee"] = rng.normal(size=a["ee"].shape).astype(np.float32)
    X = np.column_stack([a["state"] * a["state_mask"], a["ee"], np.ones(len(ws))])
    change = X @ B if B is not None else np.zeros((len(ws), C * W))
    change = change + noise * rng.normal(size=change.shape)
    a["actions"] = ((hold_chunks(ws, stats) + change.reshape(len(ws), C, W)) * a["action_mask"]).astype(np.float32)
    return ws


def test_few_shot_ridge_recovers_an_exact_linear_relation(kinematic_data):
    stats = kinematic_data["stats"]
    rng = np.random.default_rng(0)
    by = _by_uid(kinematic_data)
    d = CFG.state_width + 7 + 1
    B = {r: rng.normal(0, 0.2, (d, C * W)) for r in ("so101", "ur5")}
    # an episode listed three times: only its windows' count matters, their inputs are drawn below
    fit = _windows(3 * [by["so101/kin0"], by["so101/kin1"], by["ur5/kin0"], by["ur5/kin1"]], stats, full_only=True)
    ev = _windows([by["so101/kin2"], by["ur5/kin2"]], stats, full_only=True)
    for ws in (fit, ev):
        robots = np.array(ws.robots)
        for r in B:
            idx = np.flatnonzero(robots == r)
            sub = _linear(ws.subset(idx), stats, B[r], rng)
            for k in ("state", "ee", "actions"):
                ws.arrays[k][idx] = sub.arrays[k]
    assert len(fit) == 108 and len(ev) == 18  # 9 full windows an episode
    out, lambdas = few_shot_ridge(fit, ev, stats)
    assert lambdas == {"so101": 0.01, "ur5": 0.01}  # noiseless: the least shrinkage
    ape = window_ape(out, ev)
    assert ape.max() < 1e-3  # held-out windows of the same robot (measured 3.3e-4: the lambda's shrinkage)
    assert window_ape(hold_chunks(ev, stats), ev).min() > 0.4  # while hold is far off


def test_loo_ridge_lambda_follows_the_noise():
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.normal(size=(30, 10)), np.ones(30)])
    B = rng.normal(size=(11, 4))
    coef, lam = _loo_ridge(X, X @ B)
    assert lam == RIDGE_LAMBDAS[0] == 0.01
    np.testing.assert_allclose(coef, B, atol=5e-3)
    _, lam_noise = _loo_ridge(X, rng.normal(size=(30, 4)))
    assert lam_noise > 0.01 and lam_noise == RIDGE_LAMBDAS[-1]
    # The intercept is not shrunk: a constant target is fitted exactly at any lambda.
    coef, _ = _loo_ridge(X, np.full((30, 2), 5.0), lambdas=(100.0,))
    np.testing.assert_allclose(coef[-1], 5.0, atol=1e-9)
    np.testing.assert_allclose(coef[:-1], 0.0, atol=1e-9)
    # A tie (every lambda fits a zero target with zero error): the first listed wins.
    assert _loo_ridge(X, np.zeros((30, 2)), lambdas=(1.0, 0.1, 10.0))[1] == 1.0


def test_few_shot_ridge_needs_two_fit_windows_of_the_robot(kinematic_data):
    stats = kinematic_data["stats"]
    rng = np.random.default_rng(1)
    by = _by_uid(kinematic_data)
    d = CFG.state_width + 7 + 1
    ev = _linear(_windows([by["so101/kin2"], by["ur5/kin2"], by["panda/kin2"]], stats, 4), stats, None, rng, 0.3)
    pool = _linear(_windows([by["so101/kin0"], by["ur5/kin0"]], stats, 4), stats, rng.normal(0, 0.2, (d, C * W)), rng)
    robots = np.array(pool.robots)
    so, ur = np.flatnonzero(robots == "so101"), np.flatnonzero(robots == "ur5")
    hold = hold_chunks(ev, stats)
    ev_robots = np.array(ev.robots)
    for n_so, n_ur in ((1, 2), (2, 1), (0, 3)):
        fit = pool.subset(np.concatenate([so[:n_so], ur[:n_ur]]))
        out, lambdas = few_shot_ridge(fit, ev, stats)
        assert set(lambdas) == {r for r, n in (("so101", n_so), ("ur5", n_ur)) if n >= 2}
        assert all(v in RIDGE_LAMBDAS for v in lambdas.values())
        for r, n in (("so101", n_so), ("ur5", n_ur), ("panda", 0)):  # panda: no fit windows at all
            rows = ev_robots == r
            if n >= 2:
                assert np.abs(out[rows] - hold[rows]).max() > 1e-3, (r, n)
                np.testing.assert_array_equal(
                    out[rows][~ev.arrays["action_mask"][rows]], hold[rows][~ev.arrays["action_mask"][rows]]
                )
            else:
                np.testing.assert_array_equal(out[rows], hold[rows])
    # No fit windows at all: hold everywhere; a fitted robot absent from the evaluation gets no lambda.
    out, lambdas = few_shot_ridge(pool.subset(np.zeros(0, np.int64)), ev, stats)
    assert lambdas == {} and np.array_equal(out, hold)
    only_so = ev.subset(np.flatnonzero(ev_robots == "so101"))
    assert set(few_shot_ridge(pool, only_so, stats)[1]) == {"so101"}


# --- the true tool motion through the robot's own kinematics ------------------------------------------
def test_tool_ik_bound_on_real_kinematics(kinematic_data):
    stats = kinematic_data["stats"]
    by = _by_uid(kinematic_data)
    ws = _windows([by["so101/kin0"], by["ur5/kin0"]], stats, stride=2)
    out = tool_ik_chunks(ws, stats)
    m = ws.arrays["action_mask"]
    np.testing.assert_array_equal(out[~np.broadcast_to(m.any(1)[:, None, :], m.shape)], 0.0)  # padding columns
    ape = window_ape(out, ws)
    robots = np.array(ws.robots)
    assert ape[robots == "so101"].max() < 0.01  # measured 0.0022 (the IK's tolerance)
    assert ape[robots == "ur5"].max() < 1e-6
    assert window_ape(hold_chunks(ws, stats), ws).mean() > 20 * ape.mean()


def test_the_reference_table():
    assert set(REFERENCES) == {"hold", "few_shot_ridge", "mean_action", "tool_ik"}
    assert BOUNDS == {"mean_action", "tool_ik"} and BOUNDS < set(REFERENCES)
    assert all(REFERENCES[b].startswith("Bound:") for b in BOUNDS)
    assert not any(REFERENCES[r].startswith("Bound:") for r in set(REFERENCES) - BOUNDS)
    assert RIDGE_LAMBDAS == (0.01, 0.1, 1.0, 10.0, 100.0)


def test_the_ridge_controller_predicts_what_ridge_chunks_predicts_for_a_window(kinematic_data, tmp_path):
    from assets.core.feature_keys import EE_POSE
    from models.baselines.references import RidgeController, RidgeFit, fit_few_shot_ridge, ridge_chunks

    stats = kinematic_data["stats"]
    by = _by_uid(kinematic_data)
    fit = fit_few_shot_ridge(_windows([by["so101/kin0"], by["so101/kin1"]], stats, 2), stats)
    fit.save(tmp_path / "ridge.npz")
    fit = RidgeFit.load(tmp_path / "ridge.npz")  # what closed-loop evaluation reads back
    assert set(fit.coef) == {"so101"} and (fit.chunk_size, fit.action_width, fit.state_width) == (C, W, CFG.state_width)
    ev = _windows([by["so101/kin2"]], stats, 3, full_only=True)
    want = ridge_chunks(fit, ev, stats)
    ctl = RidgeController(fit, stats, "so101")
    n_act = normalizer(stats, "so101", "joint_position", ACTION)
    for r in range(len(ev)):
        e, s = ev.episodes[ev.episode[r]], int(ev.start[r])
        got = ctl.chunk(e.raw.features[OBS_STATE][s], e.raw.features[EE_POSE][s])
        np.testing.assert_allclose(got, n_act.unnormalize(want[r][:, e.action_cols], clip=False), atol=1e-5)
    # played one row per call, a new chunk once the queue is empty
    obs = {"observation.state": e.raw.features[OBS_STATE][s], "observation.ee_pose": e.raw.features[EE_POSE][s]}
    ctl.reset()
    rows = [ctl.select_action(obs) for _ in range(C + 1)]
    np.testing.assert_allclose(rows[C], rows[0])
    assert ctl.gripper == rows[C][-1]
