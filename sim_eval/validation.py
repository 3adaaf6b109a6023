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
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import CollisionFilterDeclaration, GeometrySet
from pydrake.math import RotationMatrix
from pydrake.multibody.tree import BodyIndex, JacobianWrtVariable

from sim_eval.robots.plant import Robot, load_robot
from sim_eval.robots.registry import RobotSpec, get_spec

KINDS = ("joint_position", "joint_velocity", "unreachable", "self_collision", "min_distance", "workspace")
EE_DELTA_COLUMNS = ("dx", "dy", "dz", "rx", "ry", "rz", "gripper")

DEFAULT_CLEARANCE_M = 0.005
# The descriptor's box comes from 10,000 random configurations and so falls short of the true
# extremes of reach, by up to 4.6 cm (UR5, measured by maximising each axis with IK).
DEFAULT_WORKSPACE_MARGIN_M = 0.05
DEFAULT_POSITION_TOLERANCE_M = 1e-3
DEFAULT_ROTATION_TOLERANCE_RAD = 1e-2
VELOCITY_SAFETY = 0.95  # repaired paths move at most this fraction of the velocity limit
LIMIT_TOLERANCE = 1e-6  # [rad] / [rad/s] slack on joint position and velocity checks
Q_START_TOLERANCE = 1e-3  # a start state this far past a limit is clipped, further raises


class InvalidActionError(ValueError):
    """An action chunk cannot be validated: non-finite values, wrong shape or width."""


class ActionWidthError(InvalidActionError):
    """The chunk's width does not match the robot's action_dim; names both."""


# --- small rotation helpers (numpy, no allocation of Drake objects in the inner loops) ------
def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation matrix exp([r])."""
    r = np.asarray(r, dtype=float)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * K + (1.0 - math.cos(theta)) * (K @ K)


def _rotvec_of(R) -> tuple[float, float, float]:
    """log(R) of a 3x3 rotation given as nested lists, robust up to and including pi."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    tr = r00 + r11 + r22
    # Shepperd's method: quaternion (w, x, y, z) from the largest diagonal term.
    if tr > r00 and tr > r11 and tr > r22:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 0.0))
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 0.0))
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-15:
        return 0.0, 0.0, 0.0
    f = 2.0 * math.atan2(n, w) / n
    return x * f, y * f, z * f


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """log(R) as a rotation vector (the inverse of ``rotvec_to_matrix``), angles up to pi."""
    return np.array(_rotvec_of(np.asarray(R, dtype=float).tolist()))


# --- results ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Violation:
    kind: str  # one of KINDS
    step: int  # row of the chunk (0-based)
    joint: int | None  # arm joint index for joint_position / joint_velocity, else None
    value: float  # the offending quantity (rad, rad/s, m)
    limit: float  # the bound it crossed
    detail: str = ""  # joint name, link pair or axis


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray  # best configuration found (within joint limits), even when not successful
    success: bool
    position_error: float  # [m]
    rotation_error: float  # [rad]; 0 for position-only solves
    iterations: int
    used_fallback: bool  # Drake's nonlinear InverseKinematics was needed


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
    tool_path: np.ndarray  # (T, 3): tool point of q_path, base frame [m]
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


# --- per-robot kinematics: own contexts, collision filters, fast FK / Jacobian / IK ---------
class RobotKinematics:
    """Validation-side view of a loaded robot, built once per robot (``kinematics_for``).

    It owns a diagram context separate from ``Robot.context`` so that its collision filters and
    positions never leak into other users of the shared ``Robot``. Not thread-safe: the context
    is mutated by every query (use one process per worker, as Dagster's multiprocess executor does).
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        self.spec: RobotSpec = robot.spec
        self.plant = robot.plant
        self.scene_graph = robot.scene_graph
        self.diagram_context = robot.diagram.CreateDefaultContext()
        self.context = self.plant.GetMyMutableContextFromRoot(self.diagram_context)
        self.sg_context = self.scene_graph.GetMyMutableContextFromRoot(self.diagram_context)
        self.world = self.plant.world_frame()
        self.ee_frame = robot.ee_frame
        self.ee_offset = robot.ee_offset.copy()
        self.arm_idx = robot.arm_idx
        self.arm_v_idx = np.array([j.velocity_start() for j in robot.arm_joints], dtype=int)
        self.lower = robot.limits.lower.copy()
        self.upper = robot.limits.upper.copy()
        self.velocity = robot.limits.velocity.copy()
        self.home = robot.home.copy()
        self.dof = robot.dof
        self._q_full = robot.full_q(robot.home, 1.0)
        self._gripper = 1.0
        self.plant.SetPositions(self.context, self._q_full)
        self.filtered_pairs = collision_filter_pairs(robot)
        self._apply_filters(self.filtered_pairs)
        self._workspace: tuple[np.ndarray, np.ndarray] | None = None

    # configuration and poses
    def set_q(self, q_arm: np.ndarray, gripper: float = 1.0) -> None:
        """Write an arm configuration and gripper opening into this object's plant context.
        Unchanged positions are not rewritten, so Drake's cached kinematics stay valid."""
        g = min(max(float(gripper), 0.0), 1.0)
        q_arm = np.asarray(q_arm, dtype=float)
        if g == self._gripper and np.array_equal(q_arm, self._q_full[self.arm_idx]):
            return
        if g != self._gripper:
            self.robot.set_gripper(self._q_full, g)
            self._gripper = g
        self._q_full[self.arm_idx] = q_arm
        self.plant.SetPositions(self.context, self._q_full)

    def pose(self, q_arm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool point and rotation (base frame) of an arm configuration."""
        self.set_q(q_arm)
        return self._pose_at_current()

    def _pose_at_current(self) -> tuple[np.ndarray, np.ndarray]:
        X = self.plant.CalcRelativeTransform(self.context, self.world, self.ee_frame)
        R = X.rotation().matrix()
        return X.translation() + R @ self.ee_offset, R

    def tool_points(self, q_path: np.ndarray) -> np.ndarray:
        return np.array([self.pose(q)[0] for q in q_path]).reshape(len(q_path), 3)

    def _jacobian_at_current(self) -> np.ndarray:
        J = self.plant.CalcJacobianSpatialVelocity(
            self.context, JacobianWrtVariable.kV, self.ee_frame, self.ee_offset, self.world, self.world
        )
        return J[:, self.arm_v_idx]  # rows: angular (3), translational (3)

    # workspace
    @property
    def workspace(self) -> tuple[np.ndarray, np.ndarray]:
        if self._workspace is None:
            from sim_eval.robots.descriptor import descriptor_for

            ws = descriptor_for(self.spec.name).workspace
            self._workspace = (np.asarray(ws["lower"], float), np.asarray(ws["upper"], float))
        return self._workspace

    # collisions
    def _apply_filters(self, pairs: list[tuple[int, int]]) -> None:
        plant = self.plant
        decl = CollisionFilterDeclaration()
        for a, b in pairs:
            ga = plant.GetCollisionGeometriesForBody(plant.get_body(BodyIndex(a)))
            gb = plant.GetCollisionGeometriesForBody(plant.get_body(BodyIndex(b)))
            if ga and gb:
                decl.ExcludeBetween(GeometrySet(ga), GeometrySet(gb))
        self.scene_graph.collision_filter_manager(self.sg_context).Apply(decl)

    def closest_pair(self, q_arm: np.ndarray, gripper: float = 1.0, max_distance: float = 0.0):
        """(signed distance, body A, body B) of the closest unfiltered pair within ``max_distance``
        [m] of touching, or None when every pair is farther apart."""
        self.set_q(q_arm, gripper)
        qo = self.scene_graph.get_query_output_port().Eval(self.sg_context)
        pairs = qo.ComputeSignedDistancePairwiseClosestPoints(max(max_distance, 0.0))
        if not pairs:
            return None
        p = min(pairs, key=lambda s: s.distance)
        insp = qo.inspector()
        name = lambda gid: self.plant.GetBodyFromFrameId(insp.GetFrameId(gid)).name()  # noqa: E731
        return float(p.distance), name(p.id_A), name(p.id_B)

    # inverse kinematics
    def ik(
        self,
        p_target: np.ndarray,
        R_target: np.ndarray | None,
        seed: np.ndarray,
        position_tolerance: float = DEFAULT_POSITION_TOLERANCE_M,
        rotation_tolerance: float = DEFAULT_ROTATION_TOLERANCE_RAD,
        max_iterations: int = 60,
        fallback: bool = True,
    ) -> IKResult:
        """Configuration (within joint limits) whose tool pose reaches the target.

        Damped least squares (Levenberg–Marquardt on Drake's spatial Jacobian, joint limits as
        an active set) from ``seed``; when that stalls, Drake's nonlinear ``InverseKinematics``
        (position and orientation constraints, joint limits) seeded the same way decides.
        ``R_target=None`` solves for the position only.
        """
        q, ok, ep, er, it = self._dls(p_target, R_target, seed, position_tolerance, rotation_tolerance, max_iterations)
        if ok or not fallback:
            return IKResult(q, ok, ep, er, it, False)
        q_nlp = self.robot.ik(
            p_target,
            seed=seed,
            position_tolerance=position_tolerance / 2.0,
            approach_tolerance_deg=180.0,
            target_rotation=None if R_target is None else RotationMatrix(R_target),
            rotation_tolerance_rad=rotation_tolerance / 2.0,
        )
        if q_nlp is not None:
            q2, ok2, ep2, er2, it2 = self._dls(p_target, R_target, q_nlp, position_tolerance, rotation_tolerance, 10)
            if ok2:
                return IKResult(q2, True, ep2, er2, it + it2, True)
        return IKResult(q, False, ep, er, it, True)

    def _residual(self, p_t, R_t, rot_weight):
        """Weighted error [w * rotvec(R_t R^T), p_t - p] at the current positions (position
        only when ``R_t`` is None), with the position and rotation error norms."""
        M = self.plant.CalcRelativeTransform(self.context, self.world, self.ee_frame).GetAsMatrix4()
        R = M[:3, :3]
        ex, ey, ez = (p_t - M[:3, 3] - R @ self.ee_offset).tolist()
        ep = math.sqrt(ex * ex + ey * ey + ez * ez)
        if R_t is None:
            return np.array([ex, ey, ez]), ep, 0.0
        rx, ry, rz = _rotvec_of((R_t @ R.T).tolist())
        er = math.sqrt(rx * rx + ry * ry + rz * rz)
        return np.array([rot_weight * rx, rot_weight * ry, rot_weight * rz, ex, ey, ez]), ep, er

    def _dls(self, p_t, R_t, seed, pos_tol, rot_tol, max_iterations, rot_weight: float = 0.2):
        """Levenberg–Marquardt IK. Returns (q, success, position error, rotation error, iterations)."""
        lo, hi = self.lower, self.upper
        q = np.clip(np.asarray(seed, dtype=float), lo, hi)
        p_t = np.asarray(p_t, dtype=float)
        self.set_q(q)
        e, ep, er = self._residual(p_t, R_t, rot_weight)
        cost = float(e @ e)
        m = e.shape[0]
        eye = np.eye(m)
        # Iterate to a fifth of the tolerance. Every tick's target is an absolute pose, so the
        # small residual of one tick does not accumulate along a warm-started chunk.
        tight_p, tight_r = pos_tol * 0.2, rot_tol * 0.2
        lam = 1e-4
        it = 0
        while it < max_iterations and not (ep < tight_p and er < tight_r):
            it += 1
            J = self._jacobian_at_current()
            if R_t is None:
                J = J[3:]
            else:
                J[:3] *= rot_weight
            at_limit = (q <= lo + 1e-12) | (q >= hi - 1e-12)
            accepted = False
            while lam < 1e3:
                dq = J.T @ np.linalg.solve(J @ J.T + lam * eye, e)
                if at_limit.any():
                    # Joints pinned at a limit and pushed outward leave the problem (active set).
                    pinned = at_limit & (((q <= lo + 1e-12) & (dq < 0)) | ((q >= hi - 1e-12) & (dq > 0)))
                    if pinned.any():
                        Ja = J.copy()
                        Ja[:, pinned] = 0.0
                        dq = Ja.T @ np.linalg.solve(Ja @ Ja.T + lam * eye, e)
                        dq[pinned] = 0.0
                step = float(np.abs(dq).max())
                if step > 0.5:  # trust region on the largest joint step [rad]
                    dq *= 0.5 / step
                q_new = np.clip(q + dq, lo, hi)
                self.set_q(q_new)
                e_new, ep_new, er_new = self._residual(p_t, R_t, rot_weight)
                cost_new = float(e_new @ e_new)
                if cost_new < cost:
                    q, e, ep, er, cost = q_new, e_new, ep_new, er_new, cost_new
                    lam = max(lam * 0.3, 1e-7)
                    accepted = True
                    break
                lam *= 10.0
            if not accepted:
                self.set_q(q)
                break  # stalled: a local minimum of the error (target out of reach)
        ok = ep <= pos_tol and er <= rot_tol
        return q, ok, ep, er, it


def collision_filter_pairs(robot: Robot) -> list[tuple[int, int]]:
    """Body pairs (BodyIndex values) whose collisions are ignored by the self-collision check.

    1. Bodies welded together, and every body of the end effector (the subtree below the last
       arm joint: hand, fingers, jaws) form one rigid group; no pair inside a group is checked.
       Finger-on-finger or jaw-on-hand contact is grasping, not self-collision.
    2. Two groups that carry collision geometry are *adjacent* when the joints connect them
       directly or only through groups without collision geometry (e.g. the zero-length links
       of a D–H chain). Adjacent groups touch at their joint by construction and are filtered,
       as MoveIt does for adjacent links.
    Every other pair is checked.
    """
    plant = robot.plant
    n = plant.num_bodies()
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def union(a, b):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[rb] = ra

    joints = [plant.get_joint(j) for j in plant.GetJointIndices()]
    edges = [(int(j.parent_body().index()), int(j.child_body().index())) for j in joints]
    for j, (a, b) in zip(joints, edges, strict=True):
        if j.num_positions() == 0:  # weld
            union(a, b)
    # End effector subtree: everything below the child body of the last arm joint.
    children: dict[int, list[int]] = {}
    for a, b in edges:
        children.setdefault(a, []).append(b)
    ee_root = int(robot.arm_joints[-1].child_body().index())
    stack = [ee_root]
    while stack:
        b = stack.pop()
        union(ee_root, b)
        stack.extend(children.get(b, []))

    has_geom = {}
    for b in range(n):
        g = find(b)
        has_geom[g] = has_geom.get(g, False) or bool(plant.GetCollisionGeometriesForBody(plant.get_body(BodyIndex(b))))
    adj: dict[int, set[int]] = {}
    for a, b in edges:
        ga, gb = find(a), find(b)
        if ga != gb:
            adj.setdefault(ga, set()).add(gb)
            adj.setdefault(gb, set()).add(ga)
    group_pairs: set[tuple[int, int]] = set()
    for g in adj:
        if not has_geom[g]:
            continue
        # Breadth-first through geometry-free groups only.
        seen, queue = {g}, deque(adj[g])
        while queue:
            h = queue.popleft()
            if h in seen:
                continue
            seen.add(h)
            if has_geom[h]:
                group_pairs.add((min(g, h), max(g, h)))
            else:
                queue.extend(adj.get(h, ()))
    members: dict[int, list[int]] = {}
    for b in range(n):
        members.setdefault(find(b), []).append(b)
    pairs: list[tuple[int, int]] = []
    for grp in members.values():
        pairs += [(a, b) for i, a in enumerate(grp) for b in grp[i + 1 :]]
    for ga, gb in sorted(group_pairs):
        pairs += [(a, b) for a in members[ga] for b in members[gb]]
    return pairs


@functools.lru_cache(maxsize=None)
def kinematics_for(robot_name: str) -> RobotKinematics:
    """The validation kinematics of a registry robot, built once per process."""
    get_spec(robot_name)  # UnknownRobotError for names outside the registry
    return RobotKinematics(load_robot(robot_name))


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
            f"robot '{spec.name}' ({spec.action_convention}) expects action width {spec.action_dim}, "
            f"got {a.shape[1]}"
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
        raise ValueError(
            f"robot '{kin.spec.name}': q_start joint {j} ({names[j]}) = {q[j]:.4f} is outside its limits "
            f"[{kin.lower[j]:.4f}, {kin.upper[j]:.4f}]"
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
    q: np.ndarray, q_start: np.ndarray | None, velocity: np.ndarray, rate_hz: float, names=None,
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


def integrate_ee_deltas(p0: np.ndarray, R0: np.ndarray, deltas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Commanded tool poses (T,3) and (T,3,3) from a start pose and (T, 6) ee deltas."""
    T = len(deltas)
    P, Rs = np.empty((T, 3)), np.empty((T, 3, 3))
    p, R = np.asarray(p0, float).copy(), np.asarray(R0, float).copy()
    for k in range(T):
        p = p + deltas[k, :3]
        R = rotvec_to_matrix(deltas[k, 3:6]) @ R
        P[k], Rs[k] = p, R
    return P, Rs


def ee_deltas_from_poses(p0, R0, P: np.ndarray, Rs: np.ndarray) -> np.ndarray:
    """Inverse of ``integrate_ee_deltas``: (T, 6) rows [dp, rotvec(R_k R_{k-1}^T)]."""
    out = np.empty((len(P), 6))
    p_prev, R_prev = np.asarray(p0, float), np.asarray(R0, float)
    for k in range(len(P)):
        out[k, :3] = P[k] - p_prev
        out[k, 3:] = matrix_to_rotvec(Rs[k] @ R_prev.T)
        p_prev, R_prev = P[k], Rs[k]
    return out


def solve_ik_chain(
    kin: RobotKinematics,
    P: np.ndarray,
    Rs: np.ndarray | None,
    q_seed: np.ndarray,
    warm_start: bool = True,
    position_tolerance: float = DEFAULT_POSITION_TOLERANCE_M,
    rotation_tolerance: float = DEFAULT_ROTATION_TOLERANCE_RAD,
) -> tuple[np.ndarray, list[IKResult]]:
    """IK for each target pose of a chunk: warm-started from the previous tick's solution
    (``warm_start=True``), or cold from ``q_seed`` at every tick."""
    qs, results = np.empty((len(P), kin.dof)), []
    seed = np.asarray(q_seed, float)
    for k in range(len(P)):
        r = kin.ik(P[k], None if Rs is None else Rs[k], seed, position_tolerance, rotation_tolerance)
        qs[k] = r.q
        results.append(r)
        if warm_start:
            seed = r.q
    return qs, results


def rate_limit(q_ideal: np.ndarray, q_start: np.ndarray | None, velocity: np.ndarray, rate_hz: float,
               safety: float = VELOCITY_SAFETY) -> np.ndarray:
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
    dof, rate, names = spec.dof, spec.control_rate_hz, spec.arm_joints
    gripper = a[:, -1]
    violations: list[Violation] = []
    q0 = check_q_start(kin, q_start) if q_start is not None else None

    if spec.action_convention == "joint_position":
        q_cmd = a[:, :dof]
        violations += check_joint_positions(q_cmd, kin.lower, kin.upper, names)
        violations += check_joint_velocities(q_cmd, q0, kin.velocity, rate, names)
        q_ideal = np.clip(q_cmd, kin.lower, kin.upper)
        targets = kin.tool_points(q_ideal)
        reachable = np.ones(len(a), dtype=bool)
    else:
        if q0 is None:
            q0 = kin.home.copy()
        p0, R0 = kin.pose(q0)
        P, Rs = integrate_ee_deltas(p0, R0, a[:, :6])
        q_ideal, results = solve_ik_chain(kin, P, Rs, q0, True, position_tolerance, rotation_tolerance)
        reachable = np.array([r.success for r in results], dtype=bool)
        for k, r in enumerate(results):
            if not r.success:
                violations.append(Violation(
                    "unreachable", k, None, r.position_error, position_tolerance,
                    f"position error {r.position_error:.4f} m, rotation error {r.rotation_error:.4f} rad",
                ))
        violations += check_joint_velocities(q_ideal, q0, kin.velocity, rate, names)
        targets = P

    lo_ws, hi_ws = kin.workspace if workspace is None else (
        np.asarray(workspace["lower"], float), np.asarray(workspace["upper"], float))
    ws_violations = check_workspace(targets, lo_ws, hi_ws, workspace_margin)
    violations += ws_violations
    if ws_violations and spec.action_convention == "ee_delta":
        # Repair: ee targets outside the box are clamped into it and solved again.
        P_in = np.clip(P, lo_ws - workspace_margin, hi_ws + workspace_margin)
        q_ideal, _ = solve_ik_chain(kin, P_in, Rs, q0, True, position_tolerance, rotation_tolerance)

    q_path = rate_limit(q_ideal, q0, kin.velocity, rate)
    closest = math.inf
    if check_collision:
        coll, closest = check_collisions(kin, q_path, gripper, clearance)
        violations += coll
    tool_path = np.empty((len(a), 3))
    rot_path = np.empty((len(a), 3, 3))
    for k, q in enumerate(q_path):
        tool_path[k], rot_path[k] = kin.pose(q)

    if spec.action_convention == "joint_position":
        repaired = np.column_stack([q_path, gripper])
    else:
        p0, R0 = kin.pose(q0)
        repaired = np.column_stack([ee_deltas_from_poses(p0, R0, tool_path, rot_path), gripper])

    order = {k: i for i, k in enumerate(KINDS)}
    violations.sort(key=lambda v: (v.step, order[v.kind], -1 if v.joint is None else v.joint))
    counts = {k: 0 for k in KINDS}
    for v in violations:
        counts[v.kind] += 1
    return ValidationResult(
        robot=spec.name,
        convention=spec.action_convention,
        executable=not violations,
        violations=violations,
        counts=counts,
        repaired=repaired,
        repair_size=float(np.sqrt(np.mean((repaired - a) ** 2))),
        q_path=q_path,
        tool_path=tool_path,
        targets=np.asarray(targets, float),
        reachable=reachable,
        min_clearance=closest,
        q_start=(q0 if q0 is not None else q_path[0]).copy(),
    )


__all__ = [
    "KINDS",
    "ActionWidthError",
    "IKResult",
    "InvalidActionError",
    "RobotKinematics",
    "ValidationResult",
    "Violation",
    "check_actions",
    "check_collisions",
    "check_joint_positions",
    "check_joint_velocities",
    "check_workspace",
    "collision_filter_pairs",
    "ee_deltas_from_poses",
    "integrate_ee_deltas",
    "kinematics_for",
    "matrix_to_rotvec",
    "rate_limit",
    "rotvec_to_matrix",
    "solve_ik_chain",
    "validate_chunk",
]
