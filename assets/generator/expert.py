"""Scripted experts: IK waypoints joined by quintic joint-space segments, sampled at the control rate."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim_eval.robots.plant import Robot

VELOCITY_MARGIN = 0.6  # experts use at most this share of each joint's velocity limit
MIN_SEGMENT_S = 0.4
QUINTIC_PEAK = 1.875  # max of d/dtau (10 tau^3 - 15 tau^4 + 6 tau^5)


class UnreachableTargetError(ValueError):
    """The robot cannot reach an end-effector target; names the robot and the target."""

    def __init__(self, robot: str, target: np.ndarray, what: str = "target"):
        self.robot, self.target = robot, np.asarray(target)
        super().__init__(f"robot '{robot}' cannot reach {what} at {np.round(self.target, 3).tolist()} m (base frame)")


def quintic(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk time scaling s(tau) and ds/dtau for tau in [0, 1]."""
    tau = np.clip(tau, 0.0, 1.0)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = 30 * tau**2 - 60 * tau**3 + 30 * tau**4
    return s, ds


@dataclass
class Waypoint:
    position: np.ndarray  # tool point target, base frame [m]
    gripper: float  # opening at (and after) this waypoint: 1 open, 0 closed
    label: str
    dwell_s: float = 0.0  # hold here after arriving (e.g. to close the gripper)
    attach: str | None = None  # object that starts moving with the tool from here on
    detach: bool = False  # release whatever is attached
    push: str | None = None  # object pushed (moves with the tool, stays on the table)


@dataclass
class Segment:
    q0: np.ndarray
    q1: np.ndarray
    g0: float
    g1: float
    duration: float
    waypoint: Waypoint


@dataclass
class Plan:
    segments: list[Segment]
    q_start: np.ndarray
    waypoint_q: list[np.ndarray] = field(default_factory=list)

    @property
    def duration(self) -> float:
        return float(sum(s.duration for s in self.segments))


def segment_duration(q0: np.ndarray, q1: np.ndarray, vmax: np.ndarray) -> float:
    """Shortest quintic duration that keeps every joint under VELOCITY_MARGIN of its limit."""
    need = QUINTIC_PEAK * np.abs(q1 - q0) / (VELOCITY_MARGIN * vmax)
    return max(MIN_SEGMENT_S, float(need.max(initial=0.0)))


def plan_waypoints(robot: Robot, waypoints: list[Waypoint], q_start: np.ndarray) -> Plan:
    """Solve IK for each waypoint (warm-started from the previous one) and time the segments."""
    q_prev, g_prev = np.asarray(q_start, float), 1.0
    segments, qs = [], []
    for wp in waypoints:
        q = robot.ik(wp.position, seed=q_prev)
        if q is None:
            raise UnreachableTargetError(robot.name, wp.position, what=f"waypoint '{wp.label}'")
        segments.append(Segment(q_prev, q, g_prev, g_prev, segment_duration(q_prev, q, robot.limits.velocity), wp))
        if wp.dwell_s > 0 or wp.gripper != g_prev:
            segments.append(Segment(q, q, g_prev, wp.gripper, max(wp.dwell_s, 0.3), wp))
        q_prev, g_prev = q, wp.gripper
        qs.append(q)
    return Plan(segments, np.asarray(q_start, float), qs)


@dataclass
class Rollout:
    """The plan sampled at the control rate: one row per tick."""

    t: np.ndarray  # (T,) seconds
    q: np.ndarray  # (T, dof)
    qd: np.ndarray  # (T, dof)
    gripper: np.ndarray  # (T,)
    segment: np.ndarray  # (T,) index of the segment each tick lies in (len(segments): after the end)


def evaluate_plan(plan: Plan, times: np.ndarray) -> Rollout:
    """The plan's joint positions, velocities and gripper opening at arbitrary times."""
    t = np.asarray(times, dtype=float)
    n = t.size
    starts = np.cumsum([0.0] + [s.duration for s in plan.segments])
    dof = plan.q_start.size
    q, qd = np.zeros((n, dof)), np.zeros((n, dof))
    g, seg_idx = np.zeros(n), np.zeros(n, dtype=int)
    for k, tk in enumerate(t):
        i = int(np.searchsorted(starts, tk, side="right") - 1)
        if i >= len(plan.segments):
            last = plan.segments[-1]
            q[k], g[k], seg_idx[k] = last.q1, last.g1, len(plan.segments)
            continue
        s = plan.segments[i]
        sv, dsv = quintic(np.array((tk - starts[i]) / s.duration))
        q[k] = s.q0 + sv * (s.q1 - s.q0)
        qd[k] = dsv * (s.q1 - s.q0) / s.duration
        g[k] = s.g0 + sv * (s.g1 - s.g0)
        seg_idx[k] = i
    return Rollout(t, q, qd, g, seg_idx)


def tick_times(plan: Plan, rate_hz: float, hold_s: float = 0.3) -> np.ndarray:
    """Control ticks covering the plan plus a short hold at the end."""
    n = int(np.floor((plan.duration + hold_s) * rate_hz)) + 1
    return np.arange(n) / rate_hz
