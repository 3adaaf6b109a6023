"""Keyposes: the rests of a demonstration found from its joint states alone (and only from the states a
robot has at each moment), the timing law recovered from demonstrations that follow one, the joint path
that continues a motion under way and reproduces the demonstration from its true keyposes, and decoding
through a real Drake model."""

from __future__ import annotations

import numpy as np
import pytest

from assets.generator.expert import MIN_SEGMENT_S, Plan, Segment, Waypoint, evaluate_plan, segment_duration
from models.ravla.keypose import (
    DIP_SHARE,
    REST_SHARE,
    History,
    TimingLaw,
    decode_keyposes,
    find_events,
    joint_path,
    keypose_targets,
    last_known,
    timing_samples,
)

V_MAX = np.array([1.0, 2.0, 1.5])
RATE = 20.0


def _plan() -> Plan:
    """Start -> A (move), a pause closing the gripper, A -> B (move), B -> C (move, no stop between)."""
    q0, qa, qb, qc = np.zeros(3), np.array([0.8, -0.4, 0.3]), np.array([0.2, 0.6, -0.5]), np.array([0.9, 0.9, 0.0])
    wp = Waypoint(np.zeros(3), 1.0, "w")
    segs = [
        Segment(q0, qa, 1.0, 1.0, segment_duration(q0, qa, V_MAX), wp),
        Segment(qa, qa, 1.0, 0.0, 0.3, wp),
        Segment(qa, qb, 0.0, 0.0, segment_duration(qa, qb, V_MAX), wp),
        Segment(qb, qc, 0.0, 0.0, segment_duration(qb, qc, V_MAX), wp),
    ]
    return Plan(segs, q0)


def _rollout(plan: Plan):
    n = int(np.floor((plan.duration + 0.3) * RATE)) + 1
    return evaluate_plan(plan, np.arange(n) / RATE)


def test_events_lie_on_the_plans_rests():
    plan = _plan()
    r = _rollout(plan)
    ev = find_events(r.q, RATE, V_MAX)
    bounds = np.cumsum([0.0] + [s.duration for s in plan.segments]) * RATE  # segment ends, in ticks
    assert [e.kind for e in ev] == ["start", "arrive", "leave", "dip", "arrive"]
    for e, b in zip(ev[1:], bounds[1:]):
        assert abs(e.tick - b) <= 1.0  # the sampled rest lies within a tick of the plan's
    assert all(e.known > e.tick for e in ev[1:])


def test_an_event_is_found_from_the_states_up_to_the_tick_that_confirms_it():
    r = _rollout(_plan())
    full = find_events(r.q, RATE, V_MAX)
    for e in full[1:]:
        seen = find_events(r.q[: e.known + 1], RATE, V_MAX)
        assert e.tick in [x.tick for x in seen]
        assert e.tick not in [x.tick for x in find_events(r.q[: e.known], RATE, V_MAX)]


def test_rest_and_dip_thresholds_on_their_boundaries():
    rate, v = 10.0, np.ones(1)

    def q_of(speeds):  # one joint moving at these shares of its limit, tick to tick
        return np.concatenate([[0.0], np.cumsum(np.asarray(speeds) / rate)])[:, None]

    at_rest = [0.5, 0.5, REST_SHARE * 0.999, REST_SHARE * 0.999, 0.5, 0.5]
    assert [e.kind for e in find_events(q_of(at_rest), rate, v)] == ["start", "arrive", "leave"]
    moving = [0.5, 0.5, REST_SHARE, REST_SHARE * 1.001, 0.5, 0.5]  # exactly the share: still moving
    assert "arrive" not in [e.kind for e in find_events(q_of(moving), rate, v)]
    under = [0.5, 1.0, DIP_SHARE * 0.99, 1.0, 0.5]
    assert [e.kind for e in find_events(q_of(under), rate, v)] == ["start", "dip"]
    at = [0.5, 1.0, DIP_SHARE * 1.0, 1.0, 0.5]  # a minimum at exactly the share of the peak is no dip
    assert [e.kind for e in find_events(q_of(at), rate, v)] == ["start"]


def test_the_timing_law_is_recovered_and_a_stall_does_not_pull_it():
    rng = np.random.default_rng(0)
    segs = []
    for _ in range(60):
        dq = rng.uniform(-0.4, 0.4, 3)  # a third of them shorter than the floor
        need = float((np.abs(dq) / V_MAX).max())
        segs.append((need, segment_duration(np.zeros(3), dq, V_MAX)))
    segs += [(1.2, 0.1), (0.9, 0.15)]  # stalled: stopped long before the law says
    law = TimingLaw.fit(segs, [0.3, 0.3, 0.35])
    assert law.scale == pytest.approx(1.875 / 0.6, rel=0.03)  # QUINTIC_PEAK / VELOCITY_MARGIN
    assert law.floor_s == pytest.approx(MIN_SEGMENT_S, abs=0.02)
    assert law.dwell_s == 0.3
    with pytest.raises(ValueError, match="no motion"):
        TimingLaw.fit([], [])


def test_timing_samples_of_a_recording():
    r = _rollout(_plan())
    tool = r.q.copy()  # a stand-in tool position: still exactly where the joints are
    moves, pauses = timing_samples(r.q, tool, 1.0, RATE, V_MAX)
    assert len(moves) == 3 and len(pauses) == 1
    assert pauses[0] == pytest.approx(0.3, abs=2.5 / RATE)  # a slowing arm rests up to a tick early


def test_the_true_keyposes_reproduce_the_demonstration():
    plan = _plan()
    r = _rollout(plan)
    tool, grip = r.q.copy(), r.gripper.copy()
    ev = find_events(r.q, RATE, V_MAX)
    law = TimingLaw(1.875 / 0.6, MIN_SEGMENT_S, 0.3)
    C, worst = 16, 0.0
    for s in range(2, len(r.q) - C):
        a = last_known(ev, s)
        nxt = [ev[min(a + 1 + i, len(ev) - 1)].tick for i in range(3)]
        t = ev[a].tick
        hist = History(r.q[t], tool[t], float(grip[t]), (s - t) / RATE)
        q, g = joint_path(r.q[s], hist, [r.q[k] for k in nxt], [tool[k] for k in nxt], [grip[k] for k in nxt],
                          law, V_MAX, RATE, C, 1.0)  # fmt: skip
        worst = max(worst, float(np.abs(q - r.q[s + 1 : s + C + 1]).max()))
    assert worst < 0.12  # radians: the sampled rests are a tick off at most


def test_keypose_targets_are_the_next_rests_after_the_known_one():
    r = _rollout(_plan())
    ev = find_events(r.q, RATE, V_MAX)
    tool, grip = r.q.copy(), r.gripper.copy()
    s = ev[1].known  # the first arrival just confirmed
    kp = keypose_targets(ev, s, tool, grip, 2.0, k=3)
    np.testing.assert_allclose(kp[0, :3], (tool[ev[2].tick] - tool[s]) / 2.0, atol=1e-6)
    last = keypose_targets(ev, len(r.q) - 1, tool, grip, 2.0, k=3)  # past the last rest it repeats
    np.testing.assert_allclose(last[0], last[2])
    # past the last event the recording's last tick is the target: a gripper that closes after the arm came to
    # rest for good (a stalled grasp) closes in the targets, where the arrival's command would reopen it
    assert ev[-1].kind == "arrive" and grip[ev[-1].tick] == grip[-1]
    stalled = grip.copy()
    stalled[ev[-1].tick + 2 :] = 0.2
    kp = keypose_targets(ev, ev[-1].known, tool, stalled, 2.0, k=3)
    np.testing.assert_allclose(kp[:, 3], 0.2)
    np.testing.assert_allclose(kp[:, :3], np.tile((tool[-1] - tool[ev[-1].known]) / 2.0, (3, 1)), atol=1e-6)
    before = keypose_targets(ev, ev[-2].known, tool, stalled, 2.0, k=3)  # the arrival first, then the end
    np.testing.assert_allclose(before[:, 3], [stalled[ev[-1].tick], 0.2, 0.2])


@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_decoding_the_current_pose_holds_a_real_arm_still(robot, kinematic_data):
    """Every keypose where the tool is now: a joint-position arm is commanded its joint state at every tick,
    an end-effector-delta arm no motion (through the real Drake model and the real statistics)."""
    from assets.core.feature_keys import ACTION, EE_POSE, OBS_STATE
    from assets.windows.prepare import normalizer
    from sim_eval.robots.descriptor import descriptor_for

    e = next(x for x in kinematic_data["episodes"] if x.robot == robot)
    stats, d = kinematic_data["stats"], descriptor_for(robot)
    q, pose = e.features[OBS_STATE][5, : d.dof], e.features[EE_POSE][5]
    hist = History(q, pose[:3], 1.0, 0.0)
    dims = d.dof + 1
    conv = "joint_position" if robot == "panda" else "ee_delta"
    out = decode_keyposes(robot, conv, q, pose, 1.0, d.control_rate_hz, np.arange(dims), hist,
                          np.array([[0.0, 0.0, 0.0, 1.0]] * 3), TimingLaw(3.0, 0.4, 0.3), stats, 12, 8)  # fmt: skip
    back = normalizer(stats, robot, conv, ACTION).unnormalize(out[:, :dims], clip=False)[:, : d.dof]
    if robot == "panda":  # the body's IK may turn the wrist to its approach axis; the tool point stays put
        from sim_eval.kinematics import kinematics_for

        np.testing.assert_allclose(kinematics_for(robot).pose(back[-1])[0], pose[:3], atol=5e-3)
    else:
        np.testing.assert_allclose(back.sum(0)[:3], 0.0, atol=5e-3)
    np.testing.assert_allclose(out[:, dims - 1], 1.0)


def test_a_motion_takes_the_floor_until_the_law_asks_for_more():
    law = TimingLaw(scale=3.0, floor_s=0.4, dwell_s=0.3)
    v = np.array([1.0, 2.0])
    assert law.motion_s(np.array([0.0, 0.0]), v) == 0.4
    assert law.motion_s(np.array([0.4 / 3.0, 0.0]), v) == pytest.approx(0.4)  # exactly on the floor
    assert law.motion_s(np.array([0.0, 1.0]), v) == pytest.approx(1.5)  # the slowest joint decides: 3 * 1 / 2
    assert law.motion_s(np.array([-0.5, 0.2]), v) == pytest.approx(1.5)  # either direction


def test_the_gripper_path_starts_from_the_command_in_force():
    hist = History(np.zeros(2), np.zeros(3), 0.2, 0.0)
    law = TimingLaw(3.0, 0.4, 0.3)
    q, g = joint_path(np.zeros(2), hist, [np.zeros(2)], [np.zeros(3)], [1.0], law, np.ones(2), 10.0, 6, 1.0)
    assert 0.2 < g[0] < g[1] < 1.0 and g[2] == pytest.approx(1.0)  # a pause of 0.3 s opens it in 3 ticks
    assert np.allclose(q, 0.0)


def test_a_far_keypose_late_in_a_motion_is_reached_within_the_velocity_limits(kinematic_data):
    """The motion under way has almost used its time when the keypose is predicted far away: the path is
    sampled slower until no joint moves faster than VELOCITY_HEADROOM of its limit."""
    from assets.core.feature_keys import ACTION, EE_POSE, OBS_STATE
    from assets.windows.prepare import normalizer
    from models.ravla.tool_space import VELOCITY_HEADROOM
    from sim_eval.robots.descriptor import descriptor_for

    e = next(x for x in kinematic_data["episodes"] if x.robot == "panda")
    stats, d = kinematic_data["stats"], descriptor_for("panda")
    q, pose = e.features[OBS_STATE][5, : d.dof], e.features[EE_POSE][5]
    q_rest, tool_rest = e.features[OBS_STATE][20, : d.dof], e.features[EE_POSE][20, :3]
    # the last rest was at tick 20's pose 0.39 s ago, and the keypose is predicted right there: the law gives
    # that motion its floor, 0.4 s, so 0.01 s would be left to cover the way from where the arm is now
    hist = History(q_rest, tool_rest, 1.0, elapsed_s=0.39)
    far = np.array([[*(tool_rest - pose[:3]), 1.0]] * 3)
    assert np.abs(q_rest - q).max() > 0.3
    rate = d.control_rate_hz
    out = decode_keyposes("panda", "joint_position", q, pose, 1.0, rate, np.arange(d.dof + 1), hist, far,
                          TimingLaw(3.0, 0.4, 0.3), stats, 12, 16)  # fmt: skip
    path = normalizer(stats, "panda", "joint_position", ACTION).unnormalize(out[:, : d.dof + 1], clip=False)
    steps = np.abs(np.diff(np.vstack([q, path[:, : d.dof]]), axis=0)) * rate / np.asarray(d.joint_velocity)
    assert steps.max() <= VELOCITY_HEADROOM * 1.05  # three rounds of re-timing: within 5 % of the headroom
    assert np.abs(path[-1, : d.dof] - q).max() > 0.05  # and it still moves toward the keypose
