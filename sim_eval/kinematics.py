"""Drake kinematics for validation: plant queries, FK, IK, collision filters and distance queries.

``kinematics_for(robot)`` builds one ``RobotKinematics`` per robot and process. It answers the
questions the checks of ``sim_eval.validation`` ask: where is the tool for a configuration
(FK), which configuration reaches a tool pose (IK, warm-started along a chunk), and how close
do two links of a configuration come (signed distance, adjacent links filtered).

Notation (Drake's monogram notation): ``X_WE`` is the pose of frame E in frame W, ``p_WE`` the
position of E's origin in W and ``R_WE`` its rotation; ``q`` are joint positions, ``v``
velocities. Frames: W the world, which is the robot base (the base is welded at the origin);
E the end-effector body frame (``Robot.ee_frame``); G the tool point, E shifted by
``p_EG = Robot.ee_offset`` with E's orientation, so ``R_WG = R_WE``. Sequences over the
ticks of a chunk carry the same names with a ``(T, ...)`` leading axis.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import CollisionFilterDeclaration, GeometrySet
from pydrake.math import RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import BodyIndex, JacobianWrtVariable

from sim_eval.robots.plant import Robot, load_robot
from sim_eval.robots.registry import RobotSpec, get_spec

DEFAULT_POSITION_TOLERANCE_M = 1e-3
DEFAULT_ROTATION_TOLERANCE_RAD = 1e-2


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


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray  # best configuration found (within joint limits), even when not successful
    success: bool
    position_error: float  # [m]
    rotation_error: float  # [rad]; 0 for position-only solves
    iterations: int
    used_fallback: bool  # Drake's nonlinear InverseKinematics was needed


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
        self.ee_offset = robot.ee_offset.copy()  # p_EG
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
        """(p_WG, R_WG): tool point and rotation (base frame) of an arm configuration."""
        self.set_q(q_arm)
        return self._pose_at_current()

    def _pose_at_current(self) -> tuple[np.ndarray, np.ndarray]:
        X_WE = self.plant.CalcRelativeTransform(self.context, self.world, self.ee_frame)
        R_WE = X_WE.rotation().matrix()
        return X_WE.translation() + R_WE @ self.ee_offset, R_WE

    def tool_points(self, q_path: np.ndarray) -> np.ndarray:
        """(T, 3) p_WG of every configuration of a joint path."""
        return np.array([self.pose(q)[0] for q in q_path]).reshape(len(q_path), 3)

    def tool_poses(self, q_path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) p_WG and (T, 3, 3) R_WG of every configuration of a joint path."""
        p_WG = np.empty((len(q_path), 3))
        R_WG = np.empty((len(q_path), 3, 3))
        for k, q in enumerate(q_path):
            p_WG[k], R_WG[k] = self.pose(q)
        return p_WG, R_WG

    def jacobian(self, q_arm: np.ndarray) -> np.ndarray:
        """(6, n_arm) spatial Jacobian of the tool point in the base frame: angular rows, then translational."""
        self.set_q(q_arm)
        return self._jacobian_at_current()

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
        """Configuration (within joint limits) whose tool pose reaches the target p_WG, R_WG.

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

    def _residual(self, p_WG_target, R_WG_target, rot_weight):
        """Weighted error [w * rotvec(R_WG_target R_WG^T), p_WG_target - p_WG] at the current
        positions (position only when ``R_WG_target`` is None), with the position and rotation
        error norms."""
        X_WE = self.plant.CalcRelativeTransform(self.context, self.world, self.ee_frame).GetAsMatrix4()
        R_WE = X_WE[:3, :3]
        ex, ey, ez = (p_WG_target - X_WE[:3, 3] - R_WE @ self.ee_offset).tolist()
        ep = math.sqrt(ex * ex + ey * ey + ez * ez)
        if R_WG_target is None:
            return np.array([ex, ey, ez]), ep, 0.0
        rx, ry, rz = _rotvec_of((R_WG_target @ R_WE.T).tolist())
        er = math.sqrt(rx * rx + ry * ry + rz * rz)
        return np.array([rot_weight * rx, rot_weight * ry, rot_weight * rz, ex, ey, ez]), ep, er

    def _dls(self, p_WG_target, R_WG_target, seed, pos_tol, rot_tol, max_iterations, rot_weight: float = 0.2):
        """Levenberg–Marquardt IK. Returns (q, success, position error, rotation error, iterations)."""
        lo, hi = self.lower, self.upper
        q = np.clip(np.asarray(seed, dtype=float), lo, hi)
        p_WG_target = np.asarray(p_WG_target, dtype=float)
        self.set_q(q)
        e, ep, er = self._residual(p_WG_target, R_WG_target, rot_weight)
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
            if R_WG_target is None:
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
                e_new, ep_new, er_new = self._residual(p_WG_target, R_WG_target, rot_weight)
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


# --- the collision filter -------------------------------------------------------------------
def _joint_edges(plant: MultibodyPlant) -> tuple[list, list[tuple[int, int]]]:
    """Every joint of the plant and its (parent body, child body) BodyIndex values."""
    joints = [plant.get_joint(j) for j in plant.GetJointIndices()]
    return joints, [(int(j.parent_body().index()), int(j.child_body().index())) for j in joints]


def _rigid_group_roots(robot: Robot, joints: list, edges: list[tuple[int, int]]) -> list[int]:
    """The group of every body (a representative BodyIndex value): bodies welded together, and
    every body of the end effector subtree, share one group."""
    n = robot.plant.num_bodies()
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def union(a: int, b: int) -> None:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[rb] = ra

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
    return [find(b) for b in range(n)]


def _adjacent_group_pairs(
    plant: MultibodyPlant, group: list[int], edges: list[tuple[int, int]]
) -> set[tuple[int, int]]:
    """(g, h), g < h: groups with collision geometry joined directly or only through groups
    without collision geometry."""
    has_geom: dict[int, bool] = {}
    for b, g in enumerate(group):
        has_geom[g] = has_geom.get(g, False) or bool(plant.GetCollisionGeometriesForBody(plant.get_body(BodyIndex(b))))
    adj: dict[int, set[int]] = {}
    for a, b in edges:
        ga, gb = group[a], group[b]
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
    return group_pairs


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
    joints, edges = _joint_edges(robot.plant)
    group = _rigid_group_roots(robot, joints, edges)
    group_pairs = _adjacent_group_pairs(robot.plant, group, edges)
    members: dict[int, list[int]] = {}
    for b, g in enumerate(group):
        members.setdefault(g, []).append(b)
    pairs: list[tuple[int, int]] = []
    for grp in members.values():
        pairs += [(a, b) for i, a in enumerate(grp) for b in grp[i + 1 :]]
    for ga, gb in sorted(group_pairs):
        pairs += [(a, b) for a in members[ga] for b in members[gb]]
    return pairs


def kinematics_for(robot_name: str) -> RobotKinematics:
    """The validation kinematics of a registry robot, built once per process (and per definition)."""
    return _kinematics(get_spec(robot_name))  # UnknownRobotError for names outside the registry


@functools.cache
def _kinematics(spec: RobotSpec) -> RobotKinematics:
    return RobotKinematics(load_robot(spec.name))


# --- tool pose sequences and IK along a chunk -------------------------------------------------
def pose_vector(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """[x y z qw qx qy qz] of a tool pose, the quaternion as Drake (and so the recordings) writes it."""
    quat = RotationMatrix(np.asarray(R, float)).ToQuaternion()
    return np.array([*np.asarray(p, float), quat.w(), quat.x(), quat.y(), quat.z()])


def integrate_ee_deltas(p0: np.ndarray, R0: np.ndarray, deltas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Commanded tool poses p_WG (T,3) and R_WG (T,3,3) from a start pose and (T, 6) ee deltas."""
    T = len(deltas)
    p_WG_path, R_WG_path = np.empty((T, 3)), np.empty((T, 3, 3))
    p_WG, R_WG = np.asarray(p0, float).copy(), np.asarray(R0, float).copy()
    for k in range(T):
        p_WG = p_WG + deltas[k, :3]
        R_WG = rotvec_to_matrix(deltas[k, 3:6]) @ R_WG
        p_WG_path[k], R_WG_path[k] = p_WG, R_WG
    return p_WG_path, R_WG_path


def ee_deltas_from_poses(p0, R0, P: np.ndarray, Rs: np.ndarray) -> np.ndarray:
    """Inverse of ``integrate_ee_deltas``: (T, 6) rows [dp, rotvec(R_k R_{k-1}^T)]."""
    out = np.empty((len(P), 6))
    p_WG_prev, R_WG_prev = np.asarray(p0, float), np.asarray(R0, float)
    for k in range(len(P)):
        out[k, :3] = P[k] - p_WG_prev
        out[k, 3:] = matrix_to_rotvec(Rs[k] @ R_WG_prev.T)
        p_WG_prev, R_WG_prev = P[k], Rs[k]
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
    """IK for each target pose (``P`` the p_WG, ``Rs`` the R_WG or None) of a chunk:
    warm-started from the previous tick's solution (``warm_start=True``), or cold from
    ``q_seed`` at every tick."""
    qs, results = np.empty((len(P), kin.dof)), []
    seed = np.asarray(q_seed, float)
    for k in range(len(P)):
        r = kin.ik(P[k], None if Rs is None else Rs[k], seed, position_tolerance, rotation_tolerance)
        qs[k] = r.q
        results.append(r)
        if warm_start:
            seed = r.q
    return qs, results


__all__ = [
    "DEFAULT_POSITION_TOLERANCE_M",
    "DEFAULT_ROTATION_TOLERANCE_RAD",
    "IKResult",
    "RobotKinematics",
    "collision_filter_pairs",
    "ee_deltas_from_poses",
    "integrate_ee_deltas",
    "kinematics_for",
    "matrix_to_rotvec",
    "rotvec_to_matrix",
    "solve_ik_chain",
]
