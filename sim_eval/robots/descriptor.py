"""The embodiment descriptor: what a policy may know about a body, as JSON, vector and text."""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from sim_eval.robots.plant import Robot, load_robot
from sim_eval.robots.registry import CameraSpec, RobotSpec, get_spec
from sim_eval.robots.workspace import estimate_workspace

MAX_DOF = 7
GRIPPER_TYPES = ("parallel", "jaw", "hand")
CONVENTIONS = ("joint_position", "ee_delta")
WORKSPACE_SAMPLES = 10_000
DESCRIPTOR_VERSION = 1


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> RigidTransform:
    """Camera pose X_BC in Drake's camera convention (+z forward, +x right, +y down); ``up`` default +z."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), eye)


def intrinsics(cam: CameraSpec) -> dict[str, float]:
    fy = cam.height / (2.0 * math.tan(math.radians(cam.fov_y_deg) / 2.0))
    return {
        "width": cam.width,
        "height": cam.height,
        "fx": fy,
        "fy": fy,
        "cx": cam.width / 2.0 - 0.5,
        "cy": cam.height / 2.0 - 0.5,
    }


def intrinsic_matrix(cam: CameraSpec) -> np.ndarray:
    k = intrinsics(cam)
    return np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])


def pose_to_list(X: RigidTransform) -> list[float]:
    """[x, y, z, qw, qx, qy, qz]."""
    q = X.rotation().ToQuaternion()
    return [*map(float, X.translation()), float(q.w()), float(q.x()), float(q.y()), float(q.z())]


def pose_from_list(v) -> RigidTransform:
    from pydrake.common.eigen_geometry import Quaternion

    w, x, y, z = v[3:7]
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return RigidTransform(Quaternion(w / n, x / n, y / n, z / n), np.asarray(v[:3], float))


@dataclass(frozen=True)
class EmbodimentDescriptor:
    robot: str
    display: str
    dof: int
    joint_names: list[str]
    joint_lower: list[float]
    joint_upper: list[float]
    joint_velocity: list[float]
    gripper_type: str
    gripper_max_opening_m: float
    action_convention: str
    action_dim: int
    control_rate_hz: float
    camera_rate_hz: float
    camera_intrinsics: dict[str, float]
    camera_extrinsics: list[float]  # X_BC, base frame, [x y z qw qx qy qz]
    workspace: dict
    version: int = DESCRIPTOR_VERSION

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> EmbodimentDescriptor:
        return cls(**json.loads(text))

    def to_vector(self) -> np.ndarray:
        """Fixed-length numeric form (length ``VECTOR_DIM``), joints padded to ``MAX_DOF``."""
        pad = MAX_DOF - self.dof
        lower = np.pad(np.asarray(self.joint_lower) / math.pi, (0, pad))
        upper = np.pad(np.asarray(self.joint_upper) / math.pi, (0, pad))
        vel = np.pad(np.asarray(self.joint_velocity) / 10.0, (0, pad))
        mask = np.pad(np.ones(self.dof), (0, pad))
        grip = np.array([t == self.gripper_type for t in GRIPPER_TYPES], float)
        conv = np.array([c == self.action_convention for c in CONVENTIONS], float)
        k = self.camera_intrinsics
        cam = np.array(self.camera_extrinsics, float)
        ws = self.workspace
        scalars = np.array(
            [
                self.dof / MAX_DOF,
                self.gripper_max_opening_m * 10.0,
                self.action_dim / (MAX_DOF + 1),
                self.control_rate_hz / 30.0,
                self.camera_rate_hz / 30.0,
                k["fy"] / k["height"],
                ws["reach"],
                ws["p95_reach"],
            ]
        )
        return np.concatenate([scalars, lower, upper, vel, mask, grip, conv, cam, ws["lower"], ws["upper"]]).astype(
            np.float32
        )

    def to_prompt(self) -> str:
        conv = "joint-position" if self.action_convention == "joint_position" else "end-effector-delta"
        grip = {"parallel": "parallel gripper", "jaw": "single-jaw gripper", "hand": "hand"}[self.gripper_type]
        return f"single {self.dof}-DoF arm, {grip}, {self.control_rate_hz:g} Hz, {conv} control, reach {self.workspace['reach']:.2f} m"


VECTOR_DIM = 8 + 4 * MAX_DOF + len(GRIPPER_TYPES) + len(CONVENTIONS) + 7 + 6


def build_descriptor(robot: Robot, samples: int = WORKSPACE_SAMPLES, seed: int = 0) -> EmbodimentDescriptor:
    spec: RobotSpec = robot.spec
    ws = estimate_workspace(robot, n=samples, seed=seed)
    X_BC = look_at(np.array(spec.camera.eye), np.array(spec.camera.target))
    return EmbodimentDescriptor(
        robot=spec.name,
        display=spec.display,
        dof=spec.dof,
        joint_names=list(spec.arm_joints),
        joint_lower=[round(float(v), 6) for v in robot.limits.lower],
        joint_upper=[round(float(v), 6) for v in robot.limits.upper],
        joint_velocity=[round(float(v), 6) for v in robot.limits.velocity],
        gripper_type=spec.gripper.type,
        gripper_max_opening_m=spec.gripper.max_opening_m,
        action_convention=spec.action_convention,
        action_dim=spec.action_dim,
        control_rate_hz=spec.control_rate_hz,
        camera_rate_hz=spec.camera.rate_hz,
        camera_intrinsics={k: round(float(v), 6) for k, v in intrinsics(spec.camera).items()},
        camera_extrinsics=[round(v, 6) for v in pose_to_list(X_BC)],
        workspace=ws.to_dict(),
    )


def descriptor_for(name: str) -> EmbodimentDescriptor:
    """Descriptor of a registry robot (workspace from 10,000 seeded FK samples), cached per process."""
    return _descriptor(get_spec(name))


@functools.cache
def _descriptor(spec: RobotSpec) -> EmbodimentDescriptor:
    return build_descriptor(load_robot(spec.name))
