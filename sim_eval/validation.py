"""Kinematic validation of action chunks with Drake: is a chunk executable on a given robot?

``validate_chunk(robot, actions, q_start)`` replays a chunk of actions on the robot's Drake
plant and reports every way it breaks the robot's kinematics, plus a repaired chunk that does
not (except for collisions, which clipping cannot remove).

Action layouts (one row per control tick, as the recordings write them):

* ``joint_position``: ``[q_target (dof), gripper]``: row k is the arm configuration after tick k.
* ``ee_delta``: ``[dx, dy, dz, rx, ry, rz, gripper]``: row k moves the commanded tool pose
  ``X_k = (R_k, p_k)`` by ``p_k = p_{k-1} + d`` and ``R_k = exp([r]) R_{k-1}`` (a world-frame
  rotation delta), metres and radians per tick; ``X_{-1}`` is the tool pose of ``q_start``.
  Each ``X_k`` is solved by inverse kinematics (position and orientation), warm-started from
  the solution of the previous tick; that is what "reachable" means.

Gripper values are openings, 0 closed .. 1 open; they are carried through, never flagged.

Violation kinds (``KINDS``):

``joint_position``
    a joint target outside ``[lower, upper]`` (``value`` the target, ``limit`` the bound).
``joint_velocity``
    ``|q_k - q_{k-1}| * control_rate_hz`` above the joint's velocity limit, ``q_{-1} = q_start``.
    For joint_position chunks with ``q_start=None`` tick 0 has no predecessor and is not checked.
``unreachable``
    IK finds no configuration within the joint limits for an ee_delta target (``value`` the
    remaining position error [m], ``limit`` the position tolerance).
``self_collision`` / ``min_distance``
    two links of the executed configuration penetrate (signed distance < 0) or come closer
    than ``clearance`` [m]. Pairs that are adjacent in the kinematic tree are filtered (see
    ``collision_filter_pairs``), so every robot's home configuration is collision-free.
``workspace``
    the commanded tool point (FK of the joint target, or the integrated ee target) lies
    outside the embodiment descriptor's workspace box widened by ``workspace_margin`` (5 cm
    by default: the box is a Monte Carlo estimate that falls a few cm short of the true reach).

Repair: joint targets are clipped to the joint limits; ee targets are clamped into the
workspace box (widened by the margin) and projected through IK (the closest configuration IK
reaches, within limits); then the joint path is rate-limited to ``VELOCITY_SAFETY`` (95 %) of
the velocity limits at the control rate, by scaling each tick's joint step uniformly (the
direction of motion is kept). ``q_path`` is that repaired, executed path;
collision, clearance and the repaired ee deltas are computed along it. Collisions, and tool
points of joint targets outside the workspace, are reported but not repaired.

This module holds the checks, the repair and ``validate_chunk``; the kinematics they query
(FK, IK, the collision filter, distance queries; Drake's monogram notation, ``p_WG`` for the
tool point) live in ``sim_eval.kinematics`` and are re-exported here under their old names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim_eval.kinematics import (
    DEFAULT_POSITION_TOLERANCE_M,
    DEFAULT_ROTATION_TOLERANCE_RAD,
    IKResult,
    RobotKinematics,
    collision_filter_pairs,
    ee_deltas_from_poses,
    integrate_ee_deltas,
    kinematics_for,
    matrix_to_rotvec,
    rotvec_to_matrix,
    solve_ik_chain,
)
from sim_eval.robots.registry import RobotSpec, get_spec

KINDS = ("joint_position", "joint_velocity", "unreachable", "self_collision", "min_distance", "workspace")
EE_DELTA_COLUMNS = ("dx", "dy", "dz", "rx", "ry", "rz", "gripper")

DEFAULT_CLEARANCE_M = 0.005
# The descriptor's box comes from 10,000 random configurations and so falls short of the true
# extremes of reach, by up to 4.6 cm (UR5, measured by maximising each axis with IK).
DEFAULT_WORKSPACE_MARGIN_M = 0.05
VELOCITY_SAFETY = 0.95  # repaired paths move at most this fraction of the velocity limit
LIMIT_TOLERANCE = 1e-6  # [rad] / [rad/s] slack on joint position and velocity checks
Q_START_TOLERANCE = 1e-3  # a start state this far past a limit is clipped, further raises


class InvalidActionError(ValueError):
    """An action chunk cannot be validated: non-finite values, wrong shape or width."""


class ActionWidthError(InvalidActionError):
    """The chunk's width does not match the robot's action_dim; names both."""


class StartOutsideLimitsError(ValueError):
    """A chunk's start state lies outside the URDF's joint limits (real robots sit slightly past them):
    that chunk gets the verdict ``start_outside_limits``; it is not an error of the whole file."""

    def __init__(self, message: str, joint: int):
        super().__init__(message)
        self.joint = joint


START_OUTSIDE_LIMITS = "start_outside_limits"


# --- results ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Violation:
    kind: str  # one of KINDS
    step: int  # row of the chunk (0-based)
    joint: int | None  # arm joint index for joint_position / joint_velocity, else None
    value: float  # the offending quantity (rad, rad/s, m)
    limit: float  # the bound it crossed
    detail: str = ""  # joint name, link pair or axis


@dataclass
class ValidationResult:
    robot: str
    convention: str
    executable: bool
    violations: list[Violation]
    counts: dict[str, int]  # every kind in KINDS, zero when absent
    repaired: np.ndarray  # (T, action_dim), same convention as the input
    repair_size: float  # RMS of repaired - original over all entries
    q_path: np.ndarray  # (T, dof): the executed (repaired) joint path
    tool_path: np.ndarray  # (T, 3): tool point p_WG of q_path, base frame [m]
    targets: np.ndarray  # (T, 3): commanded tool point of each row [m]
    reachable: np.ndarray  # (T,) bool: IK reached the ee target (all True for joint_position)
    min_clearance: float  # smallest signed distance seen within the query range [m] (inf: none)
    q_start: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    def of_kind(self, kind: str) -> list[Violation]:
        _check_kind(kind)
        return [v for v in self.violations if v.kind == kind]

    def steps(self, kind: str) -> list[int]:
        """Sorted distinct rows with a violation of ``kind``."""
        return sorted({v.step for v in self.of_kind(kind)})

    def summary(self) -> str:
        bad = ", ".join(f"{k}={n}" for k, n in self.counts.items() if n)
        return f"{self.robot}: {'executable' if self.executable else 'not executable'}" + (f" ({bad})" if bad else "")


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown violation kind '{kind}'; known: {', '.join(KINDS)}")


# --- input checks -------------------------------------------------------------------------
def column_names(spec: RobotSpec) -> tuple[str, ...]:
    if spec.action_convention == "joint_position":
        return (*spec.arm_joints, "gripper")
    return EE_DELTA_COLUMNS


def check_actions(spec: RobotSpec, actions) -> np.ndarray:
    """The chunk as a float (T, action_dim) array, or InvalidActionError naming what is wrong."""
    try:
        a = np.asarray(actions, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidActionError(f"robot '{spec.name}': actions are not a numeric array ({exc})") from exc
    if a.ndim != 2:
        raise InvalidActionError(
            f"robot '{spec.name}': actions must be a 2-D (T, {spec.action_dim}) array, got shape {a.shape}"
        )
    if a.shape[1] != spec.action_dim:
        raise ActionWidthError(
            f"robot '{spec.name}' ({spec.action_convention}) expects action width {spec.action_dim}, got {a.shape[1]}"
        )
    if a.shape[0] == 0:
        raise InvalidActionError(f"robot '{spec.name}': empty action chunk")
    bad = np.argwhere(~np.isfinite(a))
    if len(bad):
        step, col = (int(v) for v in bad[0])
        raise InvalidActionError(
            f"robot '{spec.name}': non-finite action value {a[step, col]} at step {step}, column {col} "
            f"({column_names(spec)[col]}); {len(bad)} non-finite value(s) in total"
        )
    return a


def check_q_start(kin: RobotKinematics, q_start) -> np.ndarray:
    q = np.asarray(q_start, dtype=float).reshape(-1)
    names = kin.spec.arm_joints
    if q.shape != (kin.dof,):
        raise ValueError(f"robot '{kin.spec.name}': q_start needs {kin.dof} joint values, got {q.size}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"robot '{kin.spec.name}': q_start has non-finite values: {q.tolist()}")
    out = (q < kin.lower - Q_START_TOLERANCE) | (q > kin.upper + Q_START_TOLERANCE)
    if out.any():
        j = int(np.argmax(out))
        raise StartOutsideLimitsError(
            f"robot '{kin.spec.name}': q_start joint {j} ({names[j]}) = {q[j]:.4f} is outside its limits "
            f"[{kin.lower[j]:.4f}, {kin.upper[j]:.4f}]",
            j,
        )
    return np.clip(q, kin.lower, kin.upper)


# --- pure checks ----------------------------------------------------------------------------
def check_joint_positions(
    q: np.ndarray, lower: np.ndarray, upper: np.ndarray, names=None, tol: float = LIMIT_TOLERANCE
) -> list[Violation]:
    """One violation per (step, joint) whose target lies outside [lower, upper]."""
    out = []
    for k, j in np.argwhere((q < lower - tol) | (q > upper + tol)):
        v = float(q[k, j])
        lim = float(lower[j] if v < lower[j] else upper[j])
        out.append(Violation("joint_position", int(k), int(j), v, lim, names[j] if names else ""))
    return out


def joint_speeds(q: np.ndarray, q_start: np.ndarray | None, rate_hz: float) -> np.ndarray:
    """(T, dof) |Δq| * rate; row 0 is NaN when there is no start state."""
    prev = np.vstack([q_start[None, :] if q_start is not None else np.full((1, q.shape[1]), np.nan), q[:-1]])
    return np.abs(q - prev) * rate_hz


def check_joint_velocities(
    q: np.ndarray,
    q_start: np.ndarray | None,
    velocity: np.ndarray,
    rate_hz: float,
    names=None,
    tol: float = LIMIT_TOLERANCE,
) -> list[Violation]:
    """One violation per (step, joint) moving faster than its velocity limit at ``rate_hz``."""
    speed = joint_speeds(q, q_start, rate_hz)
    with np.errstate(invalid="ignore"):
        bad = np.argwhere(speed > velocity + tol)
    return [
        Violation("joint_velocity", int(k), int(j), float(speed[k, j]), float(velocity[j]), names[j] if names else "")
        for k, j in bad
    ]


def check_workspace(points: np.ndarray, lower: np.ndarray, upper: np.ndarray, margin: float) -> list[Violation]:
    """One violation per step whose point lies outside the box; reports the worst axis."""
    out = []
    lo, hi = lower - margin, upper + margin
    for k, p in enumerate(points):
        excess = np.maximum(lo - p, p - hi)
        axis = int(np.argmax(excess))
        if excess[axis] > 0:
            lim = float(lo[axis] if p[axis] < lo[axis] else hi[axis])
            out.append(Violation("workspace", k, None, float(p[axis]), lim, "xyz"[axis]))
    return out


def check_collisions(
    kin: RobotKinematics, q_path: np.ndarray, gripper: np.ndarray, clearance: float
) -> tuple[list[Violation], float]:
    """Self-collision (distance < 0) and clearance (0 <= distance < ``clearance``) per step."""
    out, closest = [], math.inf
    for k, q in enumerate(q_path):
        hit = kin.closest_pair(q, gripper[k], max_distance=clearance)
        if hit is None:
            continue
        d, a, b = hit
        closest = min(closest, d)
        if d < 0.0:
            out.append(Violation("self_collision", k, None, d, 0.0, f"{a}/{b}"))
        elif d < clearance:
            out.append(Violation("min_distance", k, None, d, clearance, f"{a}/{b}"))
    return out, closest


def rate_limit(
    q_ideal: np.ndarray,
    q_start: np.ndarray | None,
    velocity: np.ndarray,
    rate_hz: float,
    safety: float = VELOCITY_SAFETY,
) -> np.ndarray:
    """Track a joint path with per-tick steps bounded by ``safety * velocity / rate``, scaling each
    step uniformly so that its direction is kept."""
    max_step = safety * velocity / rate_hz
    out = np.empty_like(q_ideal)
    prev = q_ideal[0] if q_start is None else q_start
    for k, target in enumerate(q_ideal):
        dq = target - prev
        ratio = float(np.max(np.abs(dq) / max_step))
        if ratio > 1.0:
            dq = dq / ratio
        prev = prev + dq
        out[k] = prev
    return out


# --- the steps of validate_chunk ----------------------------------------------------------------
@dataclass
class _Commanded:
    """What a chunk commands before repair: the ideal joint path and the commanded tool points."""

    q_start: np.ndarray | None  # the arm configuration before row 0 (None: joint_position, unknown)
    q_ideal: np.ndarray  # (T, dof) joint path, joint targets clipped to the limits / IK solutions
    p_WG: np.ndarray  # (T, 3) commanded tool points
    R_WG: np.ndarray | None  # (T, 3, 3) commanded tool rotations (ee_delta only)
    reachable: np.ndarray  # (T,) bool
    violations: list[Violation]


def _command_joint_targets(kin: RobotKinematics, a: np.ndarray, q0: np.ndarray | None) -> _Commanded:
    """joint_position rows: limit and velocity checks of the targets, tool points of the clipped ones."""
    spec = kin.spec
    q_cmd = a[:, : spec.dof]
    violations = check_joint_positions(q_cmd, kin.lower, kin.upper, spec.arm_joints)
    violations += check_joint_velocities(q_cmd, q0, kin.velocity, spec.control_rate_hz, spec.arm_joints)
    q_ideal = np.clip(q_cmd, kin.lower, kin.upper)
    return _Commanded(q0, q_ideal, kin.tool_points(q_ideal), None, np.ones(len(a), dtype=bool), violations)


def _command_ee_targets(
    kin: RobotKinematics, a: np.ndarray, q0: np.ndarray | None, position_tolerance: float, rotation_tolerance: float
) -> _Commanded:
    """ee_delta rows: integrated tool poses, solved by warm-started IK; unreachable and velocity checks."""
    spec = kin.spec
    if q0 is None:
        q0 = kin.home.copy()
    p_WG0, R_WG0 = kin.pose(q0)
    p_WG, R_WG = integrate_ee_deltas(p_WG0, R_WG0, a[:, :6])
    q_ideal, results = solve_ik_chain(kin, p_WG, R_WG, q0, True, position_tolerance, rotation_tolerance)
    reachable = np.array([r.success for r in results], dtype=bool)
    violations = [
        Violation(
            "unreachable",
            k,
            None,
            r.position_error,
            position_tolerance,
            f"position error {r.position_error:.4f} m, rotation error {r.rotation_error:.4f} rad",
        )
        for k, r in enumerate(results)
        if not r.success
    ]
    violations += check_joint_velocities(q_ideal, q0, kin.velocity, spec.control_rate_hz, spec.arm_joints)
    return _Commanded(q0, q_ideal, p_WG, R_WG, reachable, violations)


def _workspace_box(kin: RobotKinematics, workspace: dict | None) -> tuple[np.ndarray, np.ndarray]:
    if workspace is None:
        return kin.workspace
    return np.asarray(workspace["lower"], float), np.asarray(workspace["upper"], float)


def _repaired_actions(
    kin: RobotKinematics,
    cmd: _Commanded,
    q_path: np.ndarray,
    gripper: np.ndarray,
    p_WG_path: np.ndarray,
    R_WG_path: np.ndarray,
) -> np.ndarray:
    """The executed path in the chunk's own convention: joint targets, or ee deltas between its tool poses."""
    if kin.spec.action_convention == "joint_position":
        return np.column_stack([q_path, gripper])
    p_WG0, R_WG0 = kin.pose(cmd.q_start)
    return np.column_stack([ee_deltas_from_poses(p_WG0, R_WG0, p_WG_path, R_WG_path), gripper])


def _in_report_order(violations: list[Violation]) -> tuple[list[Violation], dict[str, int]]:
    """Violations sorted by (step, kind in KINDS order, joint) and the count of every kind."""
    order = {k: i for i, k in enumerate(KINDS)}
    violations = sorted(violations, key=lambda v: (v.step, order[v.kind], -1 if v.joint is None else v.joint))
    counts = {k: 0 for k in KINDS}
    for v in violations:
        counts[v.kind] += 1
    return violations, counts


# --- the entry point --------------------------------------------------------------------------
def validate_chunk(
    robot_name: str,
    actions: np.ndarray,
    q_start: np.ndarray | None = None,
    *,
    clearance: float = DEFAULT_CLEARANCE_M,
    workspace_margin: float = DEFAULT_WORKSPACE_MARGIN_M,
    workspace: dict | None = None,
    position_tolerance: float = DEFAULT_POSITION_TOLERANCE_M,
    rotation_tolerance: float = DEFAULT_ROTATION_TOLERANCE_RAD,
    check_collision: bool = True,
) -> ValidationResult:
    """Check a chunk of actions against ``robot_name``'s kinematics and repair what clipping can.

    ``q_start`` is the arm configuration before the first row (default: for ee_delta the robot's
    home configuration; for joint_position none, so row 0's velocity is not checked).
    ``workspace`` overrides the descriptor's box with a ``{"lower": [...], "upper": [...]}`` dict
    (e.g. a task's reachable region). ``clearance=0`` checks penetration only.
    """
    spec = get_spec(robot_name)
    a = check_actions(spec, actions)
    kin = kinematics_for(robot_name)
    gripper = a[:, -1]
    q0 = check_q_start(kin, q_start) if q_start is not None else None
    if spec.action_convention == "joint_position":
        cmd = _command_joint_targets(kin, a, q0)
    else:
        cmd = _command_ee_targets(kin, a, q0, position_tolerance, rotation_tolerance)
    violations = cmd.violations

    lower, upper = _workspace_box(kin, workspace)
    ws_violations = check_workspace(cmd.p_WG, lower, upper, workspace_margin)
    violations += ws_violations
    q_ideal = cmd.q_ideal
    if ws_violations and spec.action_convention == "ee_delta":
        # Repair: ee targets outside the box are clamped into it and solved again.
        p_WG_in = np.clip(cmd.p_WG, lower - workspace_margin, upper + workspace_margin)
        q_ideal, _ = solve_ik_chain(kin, p_WG_in, cmd.R_WG, cmd.q_start, True, position_tolerance, rotation_tolerance)

    q_path = rate_limit(q_ideal, cmd.q_start, kin.velocity, spec.control_rate_hz)
    closest = math.inf
    if check_collision:
        collisions, closest = check_collisions(kin, q_path, gripper, clearance)
        violations += collisions
    p_WG_path, R_WG_path = kin.tool_poses(q_path)
    repaired = _repaired_actions(kin, cmd, q_path, gripper, p_WG_path, R_WG_path)
    violations, counts = _in_report_order(violations)
    return ValidationResult(
        robot=spec.name,
        convention=spec.action_convention,
        executable=not violations,
        violations=violations,
        counts=counts,
        repaired=repaired,
        repair_size=float(np.sqrt(np.mean((repaired - a) ** 2))),
        q_path=q_path,
        tool_path=p_WG_path,
        targets=np.asarray(cmd.p_WG, float),
        reachable=cmd.reachable,
        min_clearance=closest,
        q_start=(cmd.q_start if cmd.q_start is not None else q_path[0]).copy(),
    )


def validate_chunks(robot: str, chunks: np.ndarray, q_start: np.ndarray | None = None) -> list[dict]:
    """Every chunk of ``chunks`` ((N, T, action_dim) or one (T, action_dim)) validated, with its start state
    from ``q_start`` ((N, dof), one (dof,) for all, or None: home). A chunk whose start state lies outside
    the joint limits gets ``verdict`` ``start_outside_limits`` (not executable, the joint and the reason)
    and the others are validated; other bad input still raises."""
    chunks = np.asarray(chunks, float)
    chunks = chunks if chunks.ndim == 3 else chunks[None]
    qs_all = None if q_start is None else np.asarray(q_start, float)
    out = []
    for i, chunk in enumerate(chunks):
        qs = qs_all[i] if qs_all is not None and qs_all.ndim == 2 else qs_all
        try:
            r = validate_chunk(robot, chunk, qs)
        except StartOutsideLimitsError as e:
            out.append(
                {
                    "chunk": i,
                    "verdict": START_OUTSIDE_LIMITS,
                    "executable": False,
                    "joint": e.joint,
                    "detail": str(e),
                }
            )
            continue
        out.append(
            {
                "chunk": i,
                "verdict": "executable" if r.executable else "violations",
                "executable": r.executable,
                "counts": r.counts,
                "repair_size": r.repair_size,
                "violations": [
                    {"kind": v.kind, "step": v.step, "joint": v.joint, "detail": v.detail} for v in r.violations[:50]
                ],
            }
        )
    return out


__all__ = [
    "DEFAULT_CLEARANCE_M",
    "DEFAULT_POSITION_TOLERANCE_M",
    "DEFAULT_ROTATION_TOLERANCE_RAD",
    "DEFAULT_WORKSPACE_MARGIN_M",
    "EE_DELTA_COLUMNS",
    "KINDS",
    "ActionWidthError",
    "IKResult",
    "InvalidActionError",
    "START_OUTSIDE_LIMITS",
    "StartOutsideLimitsError",
    "validate_chunks",
    "RobotKinematics",
    "ValidationResult",
    "Violation",
    "check_actions",
    "check_collisions",
    "check_joint_positions",
    "check_joint_velocities",
    "check_q_start",
    "check_workspace",
    "collision_filter_pairs",
    "column_names",
    "ee_deltas_from_poses",
    "integrate_ee_deltas",
    "joint_speeds",
    "kinematics_for",
    "matrix_to_rotvec",
    "rate_limit",
    "rotvec_to_matrix",
    "solve_ik_chain",
    "validate_chunk",
]
