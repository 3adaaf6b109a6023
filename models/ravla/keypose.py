"""Keyposes: where the tool comes to rest next (what bodies share), and how one body gets there (its own).

A demonstration is a sequence of motions between *events*, the ticks where the arm comes to rest:
the dips of its joint speed between two motions, and the first and last tick of a pause (a grasp,
a release). Where the tool rests is laid out by the task (above the cube, at the plate) in units of
each robot's reach, so the next events' tool positions mean the same on every body. How the arm
moves between them does not: each body interpolates in its own joint space, at a pace set by its own
velocity limits. A keypose policy predicts the next ``KEYPOSES`` events' tool positions (relative to
the tool, in reach units) and gripper commands; ``decode_keyposes`` solves each with the body's own
inverse kinematics (its robot file's approach constraint included) and joins them with
minimum-jerk joint-space motions timed by a ``TimingLaw`` fitted on the source demonstrations: a
motion takes ``max(floor, c * max_j |dq_j| / v_max_j)`` seconds and a pause ``dwell`` seconds.

Everything a decoder reads of the past is causal: the last event *confirmed* by the joint states up to
the window's start (a dip needs the tick after it), its joint state and the time since it
(``history_at``), which a robot knows from its own joint log.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KEYPOSES = 3  # events ahead a keypose policy predicts
KEYPOSE_DIM = 4  # per event: tool displacement from the window's start [reach] (3), gripper command (1)
REST_SHARE = 0.003  # joint speed (share of the velocity limit) under which the arm is at rest (recorded pauses: 0)
DIP_SHARE = 0.35  # a dip between motions: a local minimum under this share of the nearby peak speed
DIP_SPAN_S = 0.4  # how far either side of a dip its nearby peak is looked for
STILL_REACH = 0.01  # two events closer than this [reach] bound a pause, not a motion
JOINT_LOG_TICKS = 256  # the joint states a robot sends with a request: seconds at any rate, enough to see a rest
LAW_KEY = "keypose_timing"  # the normalization statistics' entry that carries the fitted ``TimingLaw``


@dataclass(frozen=True)
class Event:
    tick: int  # where the arm is at rest
    known: int  # the first window start whose joint states up to it confirm the event
    kind: str  # "dip" (between two motions), "arrive" / "leave" (the ends of a pause)


def joint_speed(q: np.ndarray, rate_hz: float, v_max: np.ndarray) -> np.ndarray:
    """(T - 1,) the largest |dq_j| * rate / v_max_j of each tick's motion to the next."""
    q = np.asarray(q, float)
    return (np.abs(np.diff(q, axis=0)) * rate_hz / np.asarray(v_max, float)).max(axis=1)


def find_events(q: np.ndarray, rate_hz: float, v_max: np.ndarray) -> list[Event]:
    """The events of one recording's (T, dof) joint states, in tick order; the first is tick 0."""
    sp = joint_speed(q, rate_hz, v_max)
    n = len(sp)  # sp[t]: the motion from tick t to t + 1
    rest = sp < REST_SHARE
    span = max(1, int(round(DIP_SPAN_S * rate_hz)))
    events = [Event(0, 0, "start")]
    t = 0
    while t < n:
        if not rest[t]:
            if 0 < t < n - 1 and sp[t] <= sp[t - 1] and sp[t] < sp[t + 1]:
                if sp[t] < DIP_SHARE * sp[max(0, t - span) : t + span + 1].max():
                    events.append(Event(t, t + 2, "dip"))  # confirmed once the motion after it is seen
            t += 1
            continue
        end = t
        while end + 1 < n and rest[end + 1]:
            end += 1
        # at rest from tick t to tick end + 1 (a rest the recording starts in is its start event)
        if t == 0:
            pass
        elif end + 1 >= n:  # to the recording's end
            events.append(Event(t, t + 1, "arrive"))
        elif t == end:  # one tick at rest: a dip between two motions, seen as soon as it rests
            events.append(Event(t, t + 1, "dip"))
        else:
            events.append(Event(t, t + 1, "arrive"))
            events.append(Event(end + 1, end + 2, "leave"))
        t = end + 1
    return events


def last_known(events: list[Event], start: int) -> int:
    """Index of the last event confirmed at window start ``start``."""
    known = np.array([e.known for e in events])
    return int(np.searchsorted(known, start, side="right") - 1)


@dataclass(frozen=True)
class TimingLaw:
    """How long the demonstrations take: a motion ``max(floor_s, scale * max_j |dq_j| / v_max_j)`` seconds,
    a pause ``dwell_s`` seconds (fitted on the sources' events, ``fit``)."""

    scale: float
    floor_s: float
    dwell_s: float

    def motion_s(self, dq: np.ndarray, v_max: np.ndarray) -> float:
        return max(self.floor_s, self.scale * float((np.abs(dq) / np.asarray(v_max, float)).max(initial=0.0)))

    @classmethod
    def fit(cls, segments: list[tuple[float, float]], pauses: list[float]) -> TimingLaw:
        """Least absolute error over a grid of (scale, floor) for motions given as (seconds at full speed,
        seconds taken): a stalled or cut-short motion does not pull it; the pause is the median pause."""
        if not segments:
            raise ValueError("no motion between two events to fit a timing law on")
        x, d = np.array(segments, float).T
        best = (np.inf, 1.0, 0.0)
        for floor in np.quantile(d, np.linspace(0.0, 0.5, 26)):
            ratio = d[d > floor] / np.maximum(x[d > floor], 1e-9)
            for scale in np.quantile(ratio, np.linspace(0.05, 0.95, 37)) if ratio.size else [1.0]:
                err = float(np.abs(d - np.maximum(floor, scale * x)).sum())
                if err < best[0]:
                    best = (err, float(scale), float(floor))
        return cls(best[1], best[2], float(np.median(pauses)) if pauses else best[2])


def timing_samples(
    q: np.ndarray, tool: np.ndarray, reach: float, rate_hz: float, v_max: np.ndarray
) -> tuple[list[tuple[float, float]], list[float]]:
    """(motions as (seconds at full speed, seconds taken), pauses [s]) between one recording's events."""
    ev = find_events(q, rate_hz, v_max)
    moves, pauses = [], []
    for a, b in zip(ev[:-1], ev[1:]):
        secs = (b.tick - a.tick) / rate_hz
        if np.linalg.norm(tool[b.tick] - tool[a.tick]) / reach < STILL_REACH:
            if a.kind == "arrive" and b.kind == "leave":
                pauses.append(secs)
            continue
        moves.append((float((np.abs(q[b.tick] - q[a.tick]) / v_max).max()), secs))
    return moves, pauses


def keypose_targets(
    events: list[Event], start: int, tool: np.ndarray, grip: np.ndarray, reach: float, k: int = KEYPOSES
) -> np.ndarray:
    """(k, 4) the next ``k`` events after the last one known at ``start``: tool displacement from the
    tool at ``start`` [reach] and the gripper command there. Past the last event, the recording's last tick
    repeats: where a recording ends at rest, the gripper may still close or open after the arm stopped (a
    stalled grasp), and that command, not the one at the arrival, is where the demonstration ends."""
    a = last_known(events, start)
    out = np.zeros((k, KEYPOSE_DIM), np.float32)
    for i in range(k):
        t = events[a + 1 + i].tick if a + 1 + i < len(events) else len(tool) - 1
        out[i, :3] = (tool[t] - tool[start]) / reach
        out[i, 3] = grip[t]
    return out


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


@dataclass(frozen=True)
class History:
    """What a robot's own joint log says at a window's start: the last confirmed event's joint state and tool
    position, the seconds since it, and the gripper command in force now (the gripper's path starts there)."""

    q: np.ndarray
    tool: np.ndarray
    grip: float
    elapsed_s: float


def history_at(events: list[Event], start: int, q: np.ndarray, tool: np.ndarray, grip: np.ndarray, rate_hz: float):
    e = events[last_known(events, start)]
    return History(np.asarray(q[e.tick], float), np.asarray(tool[e.tick], float), float(grip[e.tick]),
                   (start - e.tick) / rate_hz)  # fmt: skip


def joint_path(
    q_now: np.ndarray,
    history: History,
    keyposes_q: list[np.ndarray],
    keyposes_tool: list[np.ndarray],
    grips: list[float],
    law: TimingLaw,
    v_max: np.ndarray,
    rate_hz: float,
    chunk_size: int,
    reach: float,
) -> tuple[np.ndarray, np.ndarray]:
    """((C, dof) joint positions, (C,) gripper commands) at ticks 1..C after the window's start: the
    motion under way (from the last event, ``history``) continued from the current joint state to the
    first keypose, then each next keypose in turn; after the last, it rests there."""
    segs = []  # (q from, q to, grip from, grip to, duration, progress at the start)
    q_from, tool_from, g_from = history.q, history.tool, history.grip
    for i, (qk, pk, gk) in enumerate(zip(keyposes_q, keyposes_tool, grips)):
        still = np.linalg.norm(np.asarray(pk) - tool_from) / reach < STILL_REACH
        dur = max(1e-3, law.dwell_s if still else law.motion_s(qk - q_from, v_max))
        segs.append([q_from, qk, g_from, gk, dur, history.elapsed_s / dur if i == 0 else 0.0])
        q_from, tool_from, g_from = qk, np.asarray(pk), gk
    segs[0][0] = np.asarray(q_now, float)  # under way: anchored at where the arm is now
    out_q = np.zeros((chunk_size, len(q_now)))
    out_g = np.zeros(chunk_size)
    seg, t_in = 0, 0.0  # time into the current segment beyond its starting progress
    times = np.arange(1, chunk_size + 1) / rate_hz
    prev_t = 0.0
    for c, t in enumerate(times):
        t_in += t - prev_t
        prev_t = t
        while seg < len(segs):
            qa, qb, ga, gb, dur, tau0 = segs[seg]
            left = (1.0 - min(tau0, 1.0)) * dur
            if t_in <= left or seg == len(segs) - 1:
                break
            t_in -= left
            seg += 1
        qa, qb, ga, gb, dur, tau0 = segs[seg]
        tau0 = min(tau0, 1.0)
        s0, s1 = _min_jerk(np.array(tau0)), _min_jerk(np.array(tau0 + t_in / dur))
        frac = 1.0 if s0 >= 1.0 else float((s1 - s0) / (1.0 - s0))
        out_q[c] = qa + frac * (qb - qa)
        out_g[c] = ga + frac * (gb - ga)
    return out_q, out_g


def decode_keyposes(
    robot: str,
    convention: str,
    state: np.ndarray,
    pose: np.ndarray,
    reach: float,
    rate_hz: float,
    action_cols: np.ndarray,
    history: History,
    keyposes: np.ndarray,
    law: TimingLaw,
    stats: dict,
    width: int,
    chunk_size: int,
) -> np.ndarray:
    """(C, W) a body's normalized actions for a (K, 4) keypose prediction from the window whose raw joint
    state is ``state`` and tool pose ``pose`` (p_WG, wxyz): each keypose solved by the body's own IK
    (``Robot.ik``, its approach constraint; damped least squares on the position where that fails),
    warm-started from the one before, joined by ``joint_path``; a joint-position robot is commanded the
    joint positions, an end-effector-delta robot the tool's per-tick deltas along them; no joint moves faster
    than ``VELOCITY_HEADROOM`` of its limit (the path is sampled slower where it would)."""
    from assets.core.feature_keys import ACTION
    from assets.windows.prepare import normalizer
    from models.ravla.tool_space import TIME_SCALING_ROUNDS, VELOCITY_HEADROOM
    from sim_eval.kinematics import ee_deltas_from_poses, kinematics_for
    from sim_eval.rotations import quat_to_matrix

    kin = kinematics_for(robot)
    q_now = np.asarray(state, float)[: kin.dof]
    p0 = np.asarray(pose[:3], float)
    seed, qs, tools = q_now, [], []
    for k in np.asarray(keyposes, float):
        target = p0 + k[:3] * reach
        q = kin.robot.ik(target, seed=seed)
        if q is None:
            q = kin.ik(target, None, seed).q
        qs.append(np.asarray(q, float))
        tools.append(target)
        seed = q
    grips = [float(k[3]) for k in keyposes]
    path, grip = joint_path(q_now, history, qs, tools, grips, law, kin.velocity, rate_hz, chunk_size, reach)

    # The motion under way ends where its keypose is predicted, in the time the law left it: a keypose far
    # from where the arm is heading would be reached at any speed. Where a joint would move faster than
    # VELOCITY_HEADROOM of its limit, the motion is planned again from rest at the current state (the law's
    # own pace), and if that is still too fast, sampled slower (as the tool-space decoder does).
    def speed(p: np.ndarray) -> float:
        steps = np.abs(np.diff(np.vstack([q_now, p]), axis=0)) * rate_hz / np.asarray(kin.velocity, float)
        return float(steps.max(initial=0.0)) / VELOCITY_HEADROOM

    if speed(path) > 1.0:
        history = History(q_now, p0, history.grip, 0.0)
        path, grip = joint_path(q_now, history, qs, tools, grips, law, kin.velocity, rate_hz, chunk_size, reach)
    slow = 1.0
    for _ in range(TIME_SCALING_ROUNDS):
        ratio = speed(path)
        if ratio <= 1.0:
            break
        slow *= ratio
        path, grip = joint_path(q_now, history, qs, tools, grips, law, kin.velocity, rate_hz * slow, chunk_size,
                                reach)  # fmt: skip
    dims = len(action_cols)
    native = np.zeros((chunk_size, dims))
    if convention == "joint_position":
        native[:, : dims - 1] = path[:, : dims - 1]
    else:
        poses = [kin.pose(q) for q in path]
        P, Rs = np.stack([p for p, _ in poses]), np.stack([R for _, R in poses])
        native[:, : dims - 1] = ee_deltas_from_poses(p0, quat_to_matrix(pose[3:7]), P, Rs)[:, : dims - 1]
    out = np.zeros((chunk_size, width), np.float32)
    out[:, action_cols] = normalizer(stats, robot, convention, ACTION).normalize(native, clip=False)
    out[:, action_cols[-1]] = grip
    return out


def gripper_commands(actions: np.ndarray, grip_col: int) -> np.ndarray:
    """(T,) the normalized gripper command reaching each tick (row t - 1 of the actions commands tick t)."""
    g = np.asarray(actions)[:, grip_col]
    return np.concatenate([g[:1], g[:-1]])


def rest_inputs(
    events: list[Event], start: int, tool: np.ndarray, grip: np.ndarray, reach: float, rate_hz: float
) -> tuple[np.ndarray, int]:
    """((PHASE_DIM,) what the policy reads of the last rest known at ``start``: its tool offset from the tool,
    the seconds since it and the gripper command in force now (where the gripper's path starts, as the
    joints' starts from the joint state now); that rest's tick)."""
    t = events[last_known(events, start)].tick
    return np.array([*((tool[t] - tool[start]) / reach), (start - t) / rate_hz, grip[start]], np.float32), t


def pack(keyposes: np.ndarray, chunk_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, 4) keyposes in the (C, 7) layout of a tool-space chunk, which the model's decoder and memory items
    share: row i holds keypose i's displacement (columns 0-2) and gripper command (column 6); and the mask
    of those entries."""
    k = len(keyposes)
    if k > chunk_size:
        raise ValueError(f"{k} keyposes do not fit a chunk of {chunk_size} rows")
    out = np.zeros((chunk_size, 7), np.float32)
    mask = np.zeros((chunk_size, 7), bool)
    out[:k, :3], out[:k, 6] = keyposes[:, :3], keyposes[:, 3]
    mask[:k, :3] = mask[:k, 6] = True
    return out, mask


def unpack(chunk: np.ndarray, k: int = KEYPOSES) -> np.ndarray:
    """(K, 4) the keyposes of a (C, 7) packed chunk (``pack``)."""
    chunk = np.asarray(chunk)
    return np.concatenate([chunk[:k, :3], chunk[:k, 6:7]], 1)


def fit_law(episodes) -> TimingLaw:
    """The ``TimingLaw`` of recorded episodes (``EpisodeArrays``: their joint states and tool positions)."""
    from assets.core.feature_keys import EE_POSE, OBS_STATE
    from sim_eval.robots.descriptor import descriptor_for

    moves, pauses = [], []
    for e in episodes:
        d = descriptor_for(e.robot)
        q, tool = e.features[OBS_STATE][:, : d.dof], e.features[EE_POSE][:, :3]
        m, p = timing_samples(q, tool, float(d.workspace["p95_reach"]), d.control_rate_hz, np.asarray(d.joint_velocity))
        moves += m
        pauses += p
    return TimingLaw.fit(moves, pauses)


def with_timing_law(stats: dict, source_train) -> dict:
    """``stats`` with the timing law of the source training episodes under ``LAW_KEY`` (a new dict; ``stats``
    itself where they hold no motion between two rests)."""
    try:
        law = fit_law(source_train)
    except ValueError:
        return stats
    return {**stats, LAW_KEY: {"scale": law.scale, "floor_s": law.floor_s, "dwell_s": law.dwell_s}}


def law_of(stats: dict) -> TimingLaw:
    if LAW_KEY not in stats:
        raise KeyError(f"the normalization statistics carry no '{LAW_KEY}': a keypose policy needs the timing law")
    return TimingLaw(**stats[LAW_KEY])


def episode_events(e) -> list[Event]:
    """The events of an ``EpisodeTensors``' recorded joint states."""
    from assets.core.feature_keys import OBS_STATE
    from sim_eval.robots.descriptor import descriptor_for

    d = descriptor_for(e.robot)
    return find_events(e.raw.features[OBS_STATE][:, : d.dof], e.rate_hz, np.asarray(d.joint_velocity))


def decode_keypose_windows(ws, pred: np.ndarray, stats: dict) -> np.ndarray:
    """(N, C, W) each window's normalized actions for a keypose policy's (N, C, 7) packed output, from the
    window's joint state and its last rest (``ws.arrays['rest_tick']``)."""
    from assets.core.feature_keys import EE_POSE, OBS_STATE
    from models.ravla.tool_space import episode_args
    from sim_eval.robots.descriptor import descriptor_for

    law = law_of(stats)
    C, W = ws.arrays["actions"].shape[1:]
    out = np.zeros((len(ws), C, W), np.float32)
    for r in range(len(ws)):
        e = ws.episodes[ws.episode[r]]
        s, t = int(ws.start[r]), int(ws.arrays["rest_tick"][r])
        robot, conv, state, pose, reach = episode_args(e, s)
        raw_q = e.raw.features[OBS_STATE]
        grip = gripper_commands(e.actions, int(e.action_cols[-1]))
        dof = descriptor_for(robot).dof
        hist = History(raw_q[t, :dof], e.raw.features[EE_POSE][t, :3], float(grip[s]), (s - t) / e.rate_hz)
        out[r] = decode_keyposes(robot, conv, state, pose, reach, e.rate_hz, e.action_cols, hist,
                                 unpack(pred[r]), law, stats, W, C)  # fmt: skip
    # not masked: a zero past the episode's end would be a jump to the middle of every joint range (APE masks it)
    return out


__all__ = [
    "DIP_SHARE",
    "JOINT_LOG_TICKS",
    "LAW_KEY",
    "KEYPOSES",
    "KEYPOSE_DIM",
    "REST_SHARE",
    "STILL_REACH",
    "Event",
    "decode_keypose_windows",
    "decode_keyposes",
    "episode_events",
    "fit_law",
    "gripper_commands",
    "law_of",
    "pack",
    "rest_inputs",
    "unpack",
    "with_timing_law",
    "History",
    "TimingLaw",
    "find_events",
    "history_at",
    "joint_path",
    "joint_speed",
    "keypose_targets",
    "last_known",
    "timing_samples",
]
