"""The embodiment registry: which robots exist, where their models live, how they are driven.

Specs are plain data. ``sim_eval.robots.plant`` turns a spec into a Drake plant and
``sim_eval.robots.descriptor`` turns a loaded robot into the embodiment descriptor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

ActionConvention = Literal["joint_position", "ee_delta"]
GripperType = Literal["parallel", "jaw", "hand"]


@dataclass(frozen=True)
class DHRow:
    """One row of a standard Denavit–Hartenberg table (``sim_eval.robots.dh`` builds the arm)."""

    name: str
    d: float  # joint offset along z_{i-1} [m]
    a: float  # link length along x_i [m]
    alpha: float  # link twist about x_i [rad]
    offset: float  # theta_i = q_i + offset [rad]
    lower: float
    upper: float
    velocity: float  # [rad/s]


@dataclass(frozen=True)
class Pose:
    """A rigid pose as plain numbers: roll-pitch-yaw [rad] then translation [m]."""

    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)


class UnknownRobotError(KeyError):
    """Raised for a robot name that is not in the registry; lists the known ones."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


@dataclass(frozen=True)
class GripperSpec:
    type: GripperType
    max_opening_m: float
    # Joints of the gripper in the model (driven from the scalar opening), with their
    # positions when fully closed and fully open. Empty: the gripper is not modelled as joints.
    joints: tuple[str, ...] = ()
    closed: tuple[float, ...] = ()
    opened: tuple[float, ...] = ()


@dataclass(frozen=True)
class CameraSpec:
    width: int
    height: int
    fov_y_deg: float
    rate_hz: float
    eye: tuple[float, float, float]  # camera position in the robot base frame [m]
    target: tuple[float, float, float]  # point it looks at, robot base frame [m]


@dataclass(frozen=True)
class RobotSpec:
    name: str
    display: str
    source: Literal["example-robot-data", "dh"]
    arm_joints: tuple[str, ...]
    ee_body: str
    ee_offset: tuple[float, float, float]  # tool centre point in the ee body frame [m]
    approach_axis: tuple[float, float, float]  # gripper approach direction, ee body frame
    gripper: GripperSpec
    control_rate_hz: float
    action_convention: ActionConvention
    camera: CameraSpec
    home_q: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    urdf: str = ""  # path inside example-robot-data's share folder
    dh_rows: tuple[DHRow, ...] = ()
    # Largest angle between the approach axis and straight down that IK may use [deg].
    approach_tolerance_deg: float = 20.0
    # For ee_delta control: the action that maps to +1 after scaling (m and rad per tick).
    ee_delta_scale: tuple[float, float] = (0.02, 0.1)
    notes: str = ""

    @property
    def dof(self) -> int:
        return len(self.arm_joints)

    @property
    def action_dim(self) -> int:
        return (self.dof if self.action_convention == "joint_position" else 6) + 1


def example_robot_data_dir() -> Path:
    """The ``share/example-robot-data`` folder of the installed ``example-robot-data`` wheel."""
    import importlib.util

    spec = importlib.util.find_spec("cmeel")
    candidates = []
    if spec is not None and spec.submodule_search_locations:
        for loc in spec.submodule_search_locations:
            candidates.append(Path(loc).parent / "cmeel.prefix" / "share" / "example-robot-data")
    import sysconfig

    candidates.append(Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix" / "share" / "example-robot-data")
    for c in candidates:
        if (c / "robots").is_dir():
            return c
    raise FileNotFoundError(
        "example-robot-data is not installed (expected cmeel.prefix/share/example-robot-data in site-packages);"
        " run `uv sync`"
    )


# --- the 5-DoF arm from a D–H table (Pepper right arm, ../shared/papers/004_…) -------------
# Paper 004 gives the two link lengths (d3 = 181.2 mm upper arm, d5 = 219.5 mm forearm) and the
# joint order (shoulder pitch, shoulder roll, elbow yaw, elbow roll, wrist yaw). The twists,
# offsets, limits and speeds below are our choices, documented in docs/robots.md.
PEPPER_DH: tuple[DHRow, ...] = (
    DHRow("RShoulderPitch", d=0.0, a=0.0, alpha=math.pi / 2, offset=0.0, lower=-2.0857, upper=2.0857, velocity=2.0),
    DHRow(
        "RShoulderRoll", d=0.0, a=0.0, alpha=math.pi / 2, offset=math.pi / 2, lower=-1.5620, upper=0.0087, velocity=2.0
    ),
    DHRow("RElbowYaw", d=0.1812, a=0.0, alpha=-math.pi / 2, offset=0.0, lower=-2.0857, upper=2.0857, velocity=2.0),
    DHRow("RElbowRoll", d=0.0, a=0.0, alpha=math.pi / 2, offset=0.0, lower=0.0087, upper=1.5620, velocity=2.0),
    DHRow("RWristYaw", d=0.2195, a=0.0, alpha=0.0, offset=0.0, lower=-1.8239, upper=1.8239, velocity=2.0),
)
# Shoulder 0.35 m above the table; frame 0 has z0 (shoulder pitch axis) along the base y axis.
PEPPER_BASE_TO_FRAME0 = Pose(rpy=(-math.pi / 2, 0.0, 0.0), xyz=(0.0, 0.0, 0.35))
# Pepper's right shoulder sits about 0.15 m right of the torso's axis: the torso pillar is drawn
# there (+y, the robot's left) so the arm can work in front of and beside it.
PEPPER_TORSO_OFFSET = (0.0, 0.15)


def _cam(w: int, h: int, fov: float, rate: float, eye, target) -> CameraSpec:
    return CameraSpec(w, h, fov, rate, tuple(map(float, eye)), tuple(map(float, target)))


ROBOTS: dict[str, RobotSpec] = {}


def _register(spec: RobotSpec) -> None:
    ROBOTS[spec.name] = spec


_register(
    RobotSpec(
        name="panda",
        display="Franka Emika Panda",
        source="example-robot-data",
        urdf="robots/panda_description/urdf/panda.urdf",
        arm_joints=tuple(f"panda_joint{i}" for i in range(1, 8)),
        ee_body="panda_hand",
        ee_offset=(0.0, 0.0, 0.1034),
        approach_axis=(0.0, 0.0, 1.0),
        gripper=GripperSpec("parallel", 0.08, ("panda_finger_joint1", "panda_finger_joint2"), (0.0, 0.0), (0.04, 0.04)),
        control_rate_hz=15.0,
        action_convention="joint_position",
        camera=_cam(128, 96, 55.0, 10.0, (1.05, 0.45, 0.65), (0.45, 0.0, 0.05)),
        home_q=(0.0, -0.5, 0.0, -2.3, 0.0, 1.9, 0.785),
        rgba=(0.92, 0.92, 0.92, 1.0),
    )
)
_register(
    RobotSpec(
        name="ur5",
        display="Universal Robots UR5",
        source="example-robot-data",
        urdf="robots/ur_description/urdf/ur5_robot.urdf",
        arm_joints=(
            "shoulder_pan_joint",
            "shoulder_lift_joint",
            "elbow_joint",
            "wrist_1_joint",
            "wrist_2_joint",
            "wrist_3_joint",
        ),
        ee_body="tool0",
        ee_offset=(0.0, 0.0, 0.15),
        approach_axis=(0.0, 0.0, 1.0),
        gripper=GripperSpec("parallel", 0.085),
        control_rate_hz=10.0,
        action_convention="ee_delta",
        camera=_cam(128, 96, 60.0, 10.0, (0.5, -0.85, 0.7), (0.45, 0.0, 0.05)),
        home_q=(0.0, -1.9, 1.9, -1.57, -1.57, 0.0),
        rgba=(0.45, 0.6, 0.8, 1.0),
        ee_delta_scale=(0.03, 0.12),
    )
)
_register(
    RobotSpec(
        name="xarm7",
        display="UFACTORY xArm7",
        source="example-robot-data",
        urdf="robots/xarm_description/urdf/xarm7.urdf",
        arm_joints=tuple(f"joint{i}" for i in range(1, 8)),
        ee_body="link7",
        ee_offset=(0.0, 0.0, 0.17),
        approach_axis=(0.0, 0.0, 1.0),
        gripper=GripperSpec("parallel", 0.085),
        control_rate_hz=20.0,
        action_convention="joint_position",
        camera=_cam(128, 96, 50.0, 15.0, (1.05, -0.45, 0.6), (0.42, 0.0, 0.05)),
        home_q=(0.0, -0.3, 0.0, 0.9, 0.0, 1.2, 0.0),
        rgba=(0.8, 0.8, 0.85, 1.0),
    )
)
_register(
    RobotSpec(
        name="kinova",
        display="Kinova Jaco2 6-DoF (j2s6s200)",
        source="example-robot-data",
        urdf="robots/kinova_description/robots/kinova.urdf",
        arm_joints=tuple(f"j2s6s200_joint_{i}" for i in range(1, 7)),
        ee_body="j2s6s200_end_effector",
        ee_offset=(0.0, 0.0, 0.0),
        approach_axis=(1.0, 0.0, 0.0),
        gripper=GripperSpec("parallel", 0.10),
        control_rate_hz=10.0,
        action_convention="ee_delta",
        camera=_cam(128, 96, 60.0, 5.0, (0.85, 0.65, 0.7), (0.42, 0.0, 0.05)),
        home_q=(4.7, 2.9, 1.0, 4.2, 1.45, 1.3),
        rgba=(0.25, 0.25, 0.3, 1.0),
        ee_delta_scale=(0.02, 0.1),
    )
)
_register(
    RobotSpec(
        name="so101",
        display="SO-101 (LeRobot)",
        source="example-robot-data",
        urdf="robots/so_arm_description/urdf/so101.urdf",
        arm_joints=("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll"),
        ee_body="gripper_frame_link",
        ee_offset=(0.0, 0.0, 0.0),
        approach_axis=(0.0, 0.0, 1.0),
        gripper=GripperSpec("jaw", 0.06, ("gripper",), (0.0,), (1.2,)),
        control_rate_hz=30.0,
        action_convention="joint_position",
        camera=_cam(96, 96, 60.0, 15.0, (0.42, 0.3, 0.32), (0.2, 0.0, 0.02)),
        home_q=(0.0, 0.0, 0.0, 0.0, 0.0),
        rgba=(0.95, 0.75, 0.2, 1.0),
        approach_tolerance_deg=60.0,
    )
)
_register(
    RobotSpec(
        name="z1",
        display="Unitree Z1",
        source="example-robot-data",
        urdf="robots/z1_description/urdf/z1.urdf",
        arm_joints=tuple(f"joint{i}" for i in range(1, 7)),
        ee_body="gripperStator",
        ee_offset=(0.08, 0.0, 0.0),
        approach_axis=(1.0, 0.0, 0.0),
        gripper=GripperSpec("jaw", 0.07, ("jointGripper",), (0.0,), (-1.2,)),
        control_rate_hz=25.0,
        action_convention="ee_delta",
        camera=_cam(128, 96, 55.0, 12.5, (0.75, -0.55, 0.55), (0.36, 0.0, 0.05)),
        home_q=(0.0, 1.0, -1.0, 0.0, 0.0, 0.0),
        rgba=(0.2, 0.2, 0.2, 1.0),
        ee_delta_scale=(0.015, 0.08),
    )
)
_register(
    RobotSpec(
        name="pepper_arm",
        display="Pepper right arm (5-DoF, from D–H table)",
        source="dh",
        dh_rows=PEPPER_DH,
        arm_joints=tuple(r.name for r in PEPPER_DH),
        ee_body="tool",
        ee_offset=(0.0, 0.0, 0.0),
        approach_axis=(0.0, 0.0, 1.0),
        gripper=GripperSpec("hand", 0.07),
        control_rate_hz=12.0,
        action_convention="joint_position",
        camera=_cam(96, 96, 60.0, 6.0, (0.6, -0.45, 0.5), (0.22, -0.05, 0.05)),
        home_q=(0.5, -0.3, 0.0, 0.5, 0.0),
        rgba=(0.95, 0.95, 0.97, 1.0),
        approach_tolerance_deg=180.0,
        notes="D–H table: paper 004 Table 1 link lengths; other entries chosen (docs/robots.md)",
    )
)


def get_spec(name: str) -> RobotSpec:
    try:
        return ROBOTS[name]
    except KeyError:
        raise UnknownRobotError(f"unknown robot '{name}'; known robots: {', '.join(sorted(ROBOTS))}") from None


def robot_names() -> list[str]:
    return list(ROBOTS)


def home_array(spec: RobotSpec) -> np.ndarray:
    return np.asarray(spec.home_q, dtype=float)


__all__ = [
    "ROBOTS",
    "CameraSpec",
    "GripperSpec",
    "RobotSpec",
    "UnknownRobotError",
    "field",
    "get_spec",
    "robot_names",
]
