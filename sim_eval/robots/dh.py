"""A serial arm from a Denavit–Hartenberg table, emitted as URDF for Drake.

Convention (standard D–H): the transform from frame i-1 to frame i is
``Rz(theta_i) · Tz(d_i) · Tx(a_i) · Rx(alpha_i)`` with ``theta_i = q_i + offset_i``.
In URDF terms, joint i rotates about z of frame i-1; the constant part of the previous row
(``Tz Tx Rx``) becomes the origin of the next joint.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from sim_eval.robots.registry import DHRow, Pose


def pose_transform(pose: Pose | RigidTransform) -> RigidTransform:
    """The Drake transform of a registry ``Pose`` (a ``RigidTransform`` passes through)."""
    if isinstance(pose, RigidTransform):
        return pose
    return RigidTransform(RollPitchYaw(*pose.rpy), list(pose.xyz))


def _row_constant(row: DHRow) -> RigidTransform:
    return (
        RigidTransform([0.0, 0.0, row.d])
        @ RigidTransform([row.a, 0.0, 0.0])
        @ RigidTransform(RotationMatrix.MakeXRotation(row.alpha))
    )


def _origin(X_PC: RigidTransform) -> str:
    """URDF ``<origin>`` of a child frame C (joint or geometry) posed at X_PC in its parent P."""
    xyz = " ".join(f"{v:.6f}" for v in X_PC.translation())
    rpy = " ".join(f"{v:.6f}" for v in RollPitchYaw(X_PC.rotation()).vector())
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


def _cylinder_between(p: np.ndarray, radius: float, rgba: str, start: np.ndarray | None = None) -> str:
    """A cylinder from ``start`` (default the frame origin) along the vector ``p``."""
    start = np.zeros(3) if start is None else np.asarray(start, float)
    length = float(np.linalg.norm(p))
    if length < 1e-6:
        return ""
    z = p / length
    # Rotation taking +z to the segment direction.
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    X_LS = RigidTransform(RotationMatrix(np.column_stack([x, y, z])), start + p / 2.0)  # shape S in link L
    geom = f'<geometry><cylinder radius="{radius}" length="{length:.6f}"/></geometry>'
    return (
        f'<visual>{_origin(X_LS)}{geom}<material name="dh"><color rgba="{rgba}"/></material></visual>'
        f"<collision>{_origin(X_LS)}{geom}</collision>"
    )


def dh_to_urdf(
    name: str,
    rows: list[DHRow],
    base_to_frame0: Pose | RigidTransform,
    link_radius: float = 0.03,
    rgba: str = "0.85 0.85 0.9 1",
    torso_offset: tuple[float, float] = (0.0, 0.0),
) -> str:
    """Build a URDF string whose link ``link{i}`` carries D–H frame i; ``tool`` sits at frame n."""
    inertial = (
        '<inertial><mass value="0.5"/><inertia ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"/></inertial>'
    )
    parts = [f'<robot name="{name}">']
    # The torso: a pillar at ``torso_offset`` (x, y) up to shoulder height, and a bar to the shoulder.
    base_to_frame0 = pose_transform(base_to_frame0)
    h = base_to_frame0.translation()[2]
    torso = np.array([torso_offset[0], torso_offset[1], 0.0])
    base_geom = _cylinder_between(np.array([0.0, 0.0, h]), 0.05, rgba, start=torso)
    base_geom += _cylinder_between(
        np.array([-torso[0], -torso[1], 0.0]), link_radius, rgba, start=torso + np.array([0.0, 0.0, h])
    )
    parts.append(f'<link name="base_link">{inertial}{base_geom}</link>')
    # X_PF: D–H frame F_{i-1} in the parent link P; joint i's frame J is F_{i-1} turned by offset_i,
    # and link i's frame L moves with the joint, so X_LF (row i's constant part) places F_i.
    X_PF = base_to_frame0
    parent = "base_link"
    for i, row in enumerate(rows, start=1):
        X_PJ = X_PF @ RigidTransform(RotationMatrix.MakeZRotation(row.offset))
        X_LF = _row_constant(row)
        seg = _cylinder_between(X_LF.translation(), link_radius, rgba)
        parts.append(f'<link name="link{i}">{inertial}{seg}</link>')
        parts.append(
            f'<joint name="{row.name}" type="revolute"><parent link="{parent}"/><child link="link{i}"/>'
            f'{_origin(X_PJ)}<axis xyz="0 0 1"/>'
            f'<limit lower="{row.lower}" upper="{row.upper}" velocity="{row.velocity}" effort="10"/></joint>'
        )
        parent, X_PF = f"link{i}", X_LF
    hand = '<geometry><box size="0.05 0.05 0.03"/></geometry>'
    parts.append(
        f'<link name="tool">{inertial}<visual>{hand}<material name="hand"><color rgba="0.3 0.3 0.3 1"/>'
        f"</material></visual><collision>{hand}</collision></link>"
    )
    parts.append(
        f'<joint name="tool_fixed" type="fixed"><parent link="{parent}"/><child link="tool"/>{_origin(X_PF)}</joint>'
    )
    parts.append("</robot>")
    return "".join(parts)


def dh_forward(rows: list[DHRow], q: np.ndarray, base_to_frame0: Pose | RigidTransform) -> RigidTransform:
    """Closed-form D–H forward kinematics (used to cross-check Drake's FK)."""
    X_BF = pose_transform(base_to_frame0)  # D–H frame F_i in the base B, from i = 0
    for row, qi in zip(rows, q, strict=True):
        X_BF = X_BF @ RigidTransform(RotationMatrix.MakeZRotation(qi + row.offset)) @ _row_constant(row)
    return X_BF
