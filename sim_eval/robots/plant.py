"""Load a registry robot into Drake: a kinematic plant (with SceneGraph) plus FK and IK.

The robot base is welded at the world origin, so "world" and "robot base" coincide in every
kinematic query; scenes put the table surface at z = 0 of that frame.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.solvers import Solve
from pydrake.systems.framework import Context, Diagram, DiagramBuilder

from sim_eval.robots.dh import dh_to_urdf
from sim_eval.robots.registry import RobotSpec, get_spec
from sim_eval.robots.urdf import URDFError, prepare_urdf

UNBOUNDED_JOINT_LIMIT = 2.0 * math.pi  # continuous joints are sampled and described within ±2π


class RobotModelError(RuntimeError):
    """A robot model is inconsistent with its registry entry; names the robots file, the robot and the key."""


def _where(spec: RobotSpec, key: str) -> str:
    return f"{spec.defined_in or '<registry>'}: robot '{spec.name}', key '{key}'"


def robot_urdf(spec: RobotSpec) -> str:
    """Self-contained URDF text for a registry robot."""
    if spec.source == "dh":
        return dh_to_urdf(spec.name, list(spec.dh_rows), spec.dh_base, torso_offset=spec.dh_torso_offset)
    packages = {k: Path(v) for k, v in spec.packages}
    try:
        return prepare_urdf(Path(spec.urdf), packages, link_color=spec.rgba)
    except (URDFError, OSError, ValueError) as exc:
        raise RobotModelError(f"{_where(spec, 'urdf')}: {exc}") from None


def add_robot(plant: MultibodyPlant, spec: RobotSpec, X_WB: RigidTransform | None = None) -> ModelInstanceIndex:
    """Parse the robot into ``plant`` and weld its root link at ``X_WB`` (default: origin)."""
    parser = Parser(plant)
    parser.SetAutoRenaming(True)
    urdf = robot_urdf(spec)
    drake_log = logging.getLogger("drake")
    level = drake_log.level
    drake_log.setLevel(logging.ERROR)  # unsupported ROS tags (gazebo, friction) are expected noise
    try:
        (model,) = parser.AddModelsFromString(urdf, "urdf")
    except (RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RobotModelError(
            f"{_where(spec, 'urdf')}: Drake cannot parse {spec.urdf or 'the D–H model'}: {first}"
        ) from None
    finally:
        drake_log.setLevel(level)
    # The root body is the one body that no joint of this model has as its child.
    bodies = plant.GetBodyIndices(model)
    children = {plant.get_joint(j).child_body().index() for j in plant.GetJointIndices(model)}
    roots = [b for b in bodies if b not in children]
    if len(roots) != 1:
        raise RobotModelError(f"{_where(spec, 'urdf')}: expected one root link, found {len(roots)}")
    plant.WeldFrames(plant.world_frame(), plant.get_body(roots[0]).body_frame(), X_WB or RigidTransform())
    return model


@dataclass
class JointLimits:
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray


class Robot:
    """A registry robot loaded into Drake for kinematics (FK, IK, limits, collision queries)."""

    def __init__(self, spec: RobotSpec):
        self.spec = spec
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.0)
        self.model = add_robot(plant, spec)
        plant.Finalize()
        self.plant: MultibodyPlant = plant
        self.scene_graph = scene_graph
        self.diagram: Diagram = builder.Build()
        self.diagram_context: Context = self.diagram.CreateDefaultContext()
        self.context: Context = plant.GetMyMutableContextFromRoot(self.diagram_context)

        self.arm_joints = self._joints(spec.arm_joints, "arm_joints")
        self.gripper_joints = self._joints(spec.gripper.joints, "gripper.joints")
        self.arm_idx = np.array([j.position_start() for j in self.arm_joints], dtype=int)
        self.gripper_idx = np.array([j.position_start() for j in self.gripper_joints], dtype=int)
        lower = plant.GetPositionLowerLimits()[self.arm_idx]
        upper = plant.GetPositionUpperLimits()[self.arm_idx]
        vel = plant.GetVelocityUpperLimits()[[j.velocity_start() for j in self.arm_joints]]
        self.limits = JointLimits(
            lower=np.where(np.isfinite(lower), lower, -UNBOUNDED_JOINT_LIMIT),
            upper=np.where(np.isfinite(upper), upper, UNBOUNDED_JOINT_LIMIT),
            velocity=np.where(np.isfinite(vel), vel, 3.0),
        )
        if not plant.HasBodyNamed(spec.ee_body, self.model):
            raise RobotModelError(f"{_where(spec, 'ee_link')}: the model has no link '{spec.ee_body}'")
        self.ee_frame = plant.GetBodyByName(spec.ee_body, self.model).body_frame()
        self.ee_offset = np.asarray(spec.ee_offset, dtype=float)
        self.approach_axis = np.asarray(spec.approach_axis, dtype=float)
        if spec.home_q:
            self.home = np.asarray(spec.home_q, dtype=float)
        else:  # zero, moved inside the joint limits
            self.home = np.clip(np.zeros(spec.dof), self.limits.lower, self.limits.upper)
        if self.home.shape != (spec.dof,):
            raise RobotModelError(f"{_where(spec, 'home_q')}: {self.home.size} values for {spec.dof} joints")
        self._q_nominal = plant.GetDefaultPositions().copy()
        self.set_gripper(self._q_nominal, 1.0)

    def _joints(self, names: tuple[str, ...], key: str) -> list:
        out = []
        for n in names:
            if not self.plant.HasJointNamed(n, self.model):
                raise RobotModelError(f"{_where(self.spec, key)}: the model has no joint '{n}'")
            j = self.plant.GetJointByName(n, self.model)
            if j.num_positions() != 1:
                raise RobotModelError(f"{_where(self.spec, key)}: joint '{n}' has {j.num_positions()} positions, not 1")
            out.append(j)
        return out

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def dof(self) -> int:
        return self.spec.dof

    # --- configuration helpers ------------------------------------------------------------
    def set_gripper(self, q_full: np.ndarray, opening: float) -> None:
        """Write a gripper opening in [0, 1] (0 closed, 1 open) into a full position vector."""
        g = self.spec.gripper
        for idx, c, o in zip(self.gripper_idx, g.closed, g.opened, strict=True):
            q_full[idx] = c + float(opening) * (o - c)

    def full_q(self, q_arm: np.ndarray, gripper: float = 1.0) -> np.ndarray:
        q = self._q_nominal.copy()
        q[self.arm_idx] = q_arm
        self.set_gripper(q, gripper)
        return q

    def within_limits(self, q_arm: np.ndarray, tol: float = 1e-6) -> bool:
        return bool(np.all(q_arm >= self.limits.lower - tol) and np.all(q_arm <= self.limits.upper + tol))

    # --- kinematics ------------------------------------------------------------------------
    def fk(self, q_arm: np.ndarray) -> RigidTransform:
        """X_WG: pose of the tool centre point G in the robot base frame W (E shifted by ``ee_offset``)."""
        self.plant.SetPositions(self.context, self.model, self._model_q(q_arm))
        X_WE = self.plant.CalcRelativeTransform(self.context, self.plant.world_frame(), self.ee_frame)
        return X_WE @ RigidTransform(self.ee_offset)

    def fk_position(self, q_arm: np.ndarray) -> np.ndarray:
        return self.fk(q_arm).translation()

    def _model_q(self, q_arm: np.ndarray) -> np.ndarray:
        q = self.full_q(np.asarray(q_arm, dtype=float))
        return self.plant.GetPositionsFromArray(self.model, q)

    def ik(
        self,
        target: np.ndarray,
        seed: np.ndarray | None = None,
        position_tolerance: float = 0.004,
        approach_tolerance_deg: float | None = None,
        target_rotation=None,
        rotation_tolerance_rad: float = 0.05,
    ) -> np.ndarray | None:
        """Arm configuration whose tool point reaches ``target`` (base frame), or None.

        By default the approach axis must point down within the robot's approach tolerance
        (top-down grasps); ``target_rotation`` pins the full tool orientation instead.
        """
        plant = self.plant
        ik = InverseKinematics(plant, self.context, with_joint_limits=True)
        q = ik.q()
        target = np.asarray(target, dtype=float)
        tol = np.full(3, position_tolerance)
        ik.AddPositionConstraint(self.ee_frame, self.ee_offset, plant.world_frame(), target - tol, target + tol)
        if target_rotation is not None:
            ik.AddOrientationConstraint(
                plant.world_frame(), target_rotation, self.ee_frame, RotationMatrix(), rotation_tolerance_rad
            )
        else:
            tol_deg = self.spec.approach_tolerance_deg if approach_tolerance_deg is None else approach_tolerance_deg
            if tol_deg < 179.0:
                ik.AddAngleBetweenVectorsConstraint(
                    plant.world_frame(),
                    np.array([0.0, 0.0, -1.0]),
                    self.ee_frame,
                    self.approach_axis,
                    0.0,
                    math.radians(tol_deg),
                )
        seed_arm = self.home if seed is None else np.asarray(seed, dtype=float)
        nominal = self.full_q(seed_arm)
        prog = ik.get_mutable_prog()
        # Non-arm joints (gripper fingers) stay where they are.
        others = np.setdiff1d(np.arange(plant.num_positions()), self.arm_idx)
        for i in others:
            prog.AddBoundingBoxConstraint(nominal[i], nominal[i], q[i])
        prog.AddQuadraticErrorCost(np.eye(len(self.arm_idx)) * 0.1, seed_arm, q[self.arm_idx])
        result = Solve(prog, nominal)
        if not result.is_success():
            return None
        sol = result.GetSolution(q)[self.arm_idx]
        if (
            not self.within_limits(sol, tol=1e-4)
            or np.linalg.norm(self.fk_position(sol) - target) > 2 * position_tolerance
        ):
            return None
        return np.clip(sol, self.limits.lower, self.limits.upper)


def load_robot(name: str) -> Robot:
    """The kinematic model of a registry robot, built once per process (and per definition)."""
    return _load(get_spec(name))


@functools.cache
def _load(spec: RobotSpec) -> Robot:
    return Robot(spec)
