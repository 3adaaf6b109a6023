"""Retarget an action chunk from robot A to robot B through end-effector space.

Mapping (``retarget``):

1. **A's executed path.** ``validate_chunk(A, actions_A, q_start_A)`` gives the joint path A
   would execute (joint targets clipped and rate-limited, ee targets projected through IK).
   FK gives its tool poses ``(p_A,k, R_A,k)``; ``(p_A,s, R_A,s)`` is the tool pose of A's start
   (``q_start_A``; home for ee_delta robots, the first row for joint_position ones when None).
2. **Anchors.** The motion is expressed relative to A's start tool point and re-applied at B's
   start tool point, the *task-space anchor*: ``anchor_B = FK_B(q_start_B)``, by default B's
   home pose, i.e. B's nominal working point.
3. **Positions**, base frame, metres: ``p_B,k = anchor_B + s * (p_A,k - anchor_A)``. ``s = 1``
   by default, so the motion keeps its size in metres; ``scale="reach"`` uses the ratio of the
   two descriptors' 95th-percentile horizontal reach. With ``fit_workspace`` (default) ``s`` is
   then lowered, never raised, to the largest value that keeps every ``p_B,k`` inside B's
   descriptor workspace box shrunk by ``fit_margin``: a uniform scaling about the anchor, so the
   shape and direction of the motion are kept. (The box is an axis-aligned bound of B's
   reachable points: inside it is necessary, not sufficient; IK decides.)
4. **Orientation.** World-frame rotation deltas are carried over:
   ``R_B,k = (R_A,k R_A,s^T) R_B,s``, when B has at least 6 arm joints (``orientation="auto"``).
   Arms with fewer joints (pepper_arm) track the positions only; their orientation is whatever
   IK gives, warm-started along the chunk.
5. **IK on B**, per tick, warm-started from the previous tick's solution (from ``q_start_B``).
   Steps where IK misses the target are ``ik_failures``.
6. **B's convention.** joint_position: the IK joint path. ee_delta: the deltas between the mapped
   targets (rotation deltas from B's IK path when orientation is not tracked). The gripper
   channel (opening 0..1) is copied from A.
7. ``validate_chunk(B, actions_B, q_start_B)``; the result is compatible (``RetargetResult.ok``)
   when IK reached every tick and the validation is clean.

Where both robots reach the motion with ``s = 1``, A -> B -> A (with the start states swapped
on the way back) returns A's tool path within the IK tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from sim_eval.kinematics import (
    DEFAULT_POSITION_TOLERANCE_M,
    DEFAULT_ROTATION_TOLERANCE_RAD,
    RobotKinematics,
    ee_deltas_from_poses,
    kinematics_for,
    solve_ik_chain,
)
from sim_eval.robots.registry import RobotSpec, get_spec
from sim_eval.validation import ValidationResult, check_q_start, validate_chunk

DEFAULT_FIT_MARGIN_M = 0.02


@dataclass
class RetargetResult:
    robot_a: str
    robot_b: str
    actions: np.ndarray  # (T, action_dim of B), B's convention
    validation: ValidationResult  # of ``actions`` on B
    source: ValidationResult  # of the input chunk on A (its q_path is what was mapped)
    scale: float  # s of the position map
    anchor_a: np.ndarray  # A's start tool point [m]
    anchor_b: np.ndarray  # B's start tool point [m]
    targets_b: np.ndarray  # (T, 3) mapped tool points on B [m]
    orientation: bool  # rotation deltas were tracked on B
    ik_failures: list[int] = field(default_factory=list)  # ticks where IK on B missed the target
    q_path_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # B's IK joint path
    q_start_b: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def ok(self) -> bool:
        """B can execute the retargeted motion: IK reached every tick and validation is clean."""
        return not self.ik_failures and self.validation.executable


def task_family(task: str) -> str:
    """Normalised task family name (case and surrounding whitespace are ignored)."""
    if not isinstance(task, str) or not task.strip():
        raise ValueError(f"task family must be a non-empty string, got {task!r}")
    return task.strip().lower()


def fit_scale(anchor: np.ndarray, deltas: np.ndarray, lower: np.ndarray, upper: np.ndarray, scale: float) -> float:
    """Largest s' <= ``scale`` (and >= 0) with ``anchor + s' * deltas`` inside [lower, upper] for
    every row. Axes where the anchor itself lies outside the box do not constrain s'."""
    s = float(scale)
    for axis in range(3):
        d = deltas[:, axis]
        a = float(anchor[axis])
        if not (lower[axis] <= a <= upper[axis]):
            continue
        pos, neg = d[d > 1e-12], d[d < -1e-12]
        if pos.size:
            s = min(s, (float(upper[axis]) - a) / float(pos.max()))
        if neg.size:
            s = min(s, (float(lower[axis]) - a) / float(neg.min()))
    return max(s, 0.0)


def _position_scale(scale: float | Literal["reach"], robot_a: str, robot_b: str) -> float:
    """s of the position map before the workspace fit: a positive number, or the ratio of the
    two descriptors' 95th-percentile horizontal reach for ``"reach"``."""
    if scale == "reach":
        from sim_eval.robots.descriptor import descriptor_for

        return descriptor_for(robot_b).workspace["p95_reach"] / descriptor_for(robot_a).workspace["p95_reach"]
    if isinstance(scale, (int, float)) and np.isfinite(scale) and scale > 0:
        return float(scale)
    raise ValueError(f"scale must be a positive number or 'reach', got {scale!r}")


def _tracks_orientation(orientation: bool | Literal["auto"], spec_b: RobotSpec) -> bool:
    if orientation == "auto":
        return spec_b.dof >= 6
    if isinstance(orientation, bool):
        return orientation
    raise ValueError(f"orientation must be True, False or 'auto', got {orientation!r}")


def _actions_in_b_convention(
    kin_b: RobotKinematics,
    q_b: np.ndarray,
    gripper: np.ndarray,
    p_WG_b0: np.ndarray,
    R_WG_b0: np.ndarray,
    p_WG_b: np.ndarray,
    R_WG_b: np.ndarray | None,
) -> np.ndarray:
    """Step 6: B's IK joint path, or the ee deltas between the mapped targets (rotations from the
    IK path when orientation is not tracked), with A's gripper channel."""
    if kin_b.spec.action_convention == "joint_position":
        return np.column_stack([q_b, gripper])
    if R_WG_b is None:
        R_WG_b = np.empty((len(q_b), 3, 3))
        for k, q in enumerate(q_b):
            R_WG_b[k] = kin_b.pose(q)[1]
    return np.column_stack([ee_deltas_from_poses(p_WG_b0, R_WG_b0, p_WG_b, R_WG_b), gripper])


def retarget(
    actions_a: np.ndarray,
    robot_a: str,
    robot_b: str,
    q_start_a: np.ndarray | None = None,
    q_start_b: np.ndarray | None = None,
    *,
    scale: float | Literal["reach"] = 1.0,
    fit_workspace: bool = True,
    fit_margin: float = DEFAULT_FIT_MARGIN_M,
    orientation: bool | Literal["auto"] = "auto",
    position_tolerance: float = DEFAULT_POSITION_TOLERANCE_M,
    rotation_tolerance: float = DEFAULT_ROTATION_TOLERANCE_RAD,
    **validate_kwargs,
) -> RetargetResult:
    """Map ``actions_a`` (robot_a's convention) onto ``robot_b`` through end-effector space (see
    the module docstring for the mapping). ``validate_kwargs`` go to ``validate_chunk`` on B.

    Names: ``p_WG_a`` / ``R_WG_a`` are A's executed tool poses per tick, ``p_WG_a0`` / ``R_WG_a0``
    the tool pose of A's start (the anchor), likewise ``_b`` for B (base frames W of each robot)."""
    spec_a, spec_b = get_spec(robot_a), get_spec(robot_b)
    kin_a, kin_b = kinematics_for(robot_a), kinematics_for(robot_b)
    source = validate_chunk(robot_a, actions_a, q_start_a, check_collision=False)
    gripper = np.asarray(actions_a, dtype=float)[:, -1]

    # 1-2. A's executed tool poses and both anchors.
    p_WG_a0, R_WG_a0 = kin_a.pose(source.q_start)
    p_WG_a, R_WG_a = kin_a.tool_poses(source.q_path)
    q_b0 = kin_b.home.copy() if q_start_b is None else check_q_start(kin_b, q_start_b)
    p_WG_b0, R_WG_b0 = kin_b.pose(q_b0)

    # 3. Positions: uniform scaling about the anchors.
    s = _position_scale(scale, robot_a, robot_b)
    deltas = p_WG_a - p_WG_a0
    if fit_workspace:
        lo, hi = kin_b.workspace
        s = fit_scale(p_WG_b0, deltas, lo + fit_margin, hi - fit_margin, s)
    p_WG_b = p_WG_b0 + s * deltas

    # 4. Orientation: R_WG_b,k = (R_WG_a,k R_WG_a0^T) R_WG_b0.
    track = _tracks_orientation(orientation, spec_b)
    R_WG_b = np.einsum("kij,lj,lm->kim", R_WG_a, R_WG_a0, R_WG_b0) if track else None

    # 5. IK on B, warm-started along the chunk.
    q_b, results = solve_ik_chain(kin_b, p_WG_b, R_WG_b, q_b0, True, position_tolerance, rotation_tolerance)
    failures = [k for k, r in enumerate(results) if not r.success]

    # 6. B's action convention; 7. validate on B.
    actions_b = _actions_in_b_convention(kin_b, q_b, gripper, p_WG_b0, R_WG_b0, p_WG_b, R_WG_b)
    validation = validate_chunk(
        robot_b,
        actions_b,
        q_b0,
        position_tolerance=position_tolerance,
        rotation_tolerance=rotation_tolerance,
        **validate_kwargs,
    )
    return RetargetResult(
        robot_a=spec_a.name,
        robot_b=spec_b.name,
        actions=actions_b,
        validation=validation,
        source=source,
        scale=float(s),
        anchor_a=p_WG_a0,
        anchor_b=p_WG_b0,
        targets_b=p_WG_b,
        orientation=track,
        ik_failures=failures,
        q_path_b=q_b,
        q_start_b=q_b0,
    )


def retarget_chunk(
    actions_a: np.ndarray,
    robot_a: str,
    robot_b: str,
    q_start_a: np.ndarray | None = None,
    q_start_b: np.ndarray | None = None,
    **kwargs,
) -> np.ndarray:
    """``retarget(...).actions``: the chunk in robot_b's action convention."""
    return retarget(actions_a, robot_a, robot_b, q_start_a, q_start_b, **kwargs).actions


def is_compatible(
    actions_a: np.ndarray,
    robot_a: str,
    task_a: str,
    robot_b: str,
    task_b: str,
    q_start_a: np.ndarray | None = None,
    q_start_b: np.ndarray | None = None,
    **kwargs,
) -> bool:
    """Cross-embodiment compatibility (the RCS criterion): the two chunks belong to the same task
    family and A's motion, retargeted to B, is executable on B (``RetargetResult.ok``)."""
    get_spec(robot_a)
    get_spec(robot_b)
    if task_family(task_a) != task_family(task_b):
        return False
    return retarget(actions_a, robot_a, robot_b, q_start_a, q_start_b, **kwargs).ok


__all__ = ["RetargetResult", "fit_scale", "is_compatible", "retarget", "retarget_chunk", "task_family"]
