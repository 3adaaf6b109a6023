"""The embodiment registry: which robots exist, where their models live, how they are driven.

Robots are data. The built-in seven are defined in ``sim_eval/robots/builtin.yaml``; more come
from robots files (``sim_eval.robots.robots_file`` reads them): the files listed in
``XEMBODY_ROBOTS`` (separated by ``os.pathsep``), ``--robots FILE`` on the command line and the
``robots`` field of the Dagster ``DatasetResource`` call ``register_robots_file``.
``sim_eval.robots.plant`` turns a spec into a Drake plant and ``sim_eval.robots.descriptor``
turns a loaded robot into the embodiment descriptor.
"""

from __future__ import annotations

import contextlib
import os
import threading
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


BUILTIN_FILE = Path(__file__).with_name("builtin.yaml")
BUILTIN_PACKAGE = "example-robot-data"  # package:// name of the installed example-robot-data share folder
ROBOTS_ENV = "XEMBODY_ROBOTS"


class RobotsFileError(ValueError):
    """A robots file is malformed or names things its model does not have; names the file and the key."""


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
    source: Literal["urdf", "dh"]
    arm_joints: tuple[str, ...]
    ee_body: str
    ee_offset: tuple[float, float, float]  # tool centre point in the ee body frame [m]
    approach_axis: tuple[float, float, float]  # gripper approach direction, ee body frame
    gripper: GripperSpec
    control_rate_hz: float
    action_convention: ActionConvention
    camera: CameraSpec
    home_q: tuple[float, ...]  # empty: chosen when loaded (zero, moved inside the joint limits)
    rgba: tuple[float, float, float, float]
    urdf: str = ""  # absolute path of the URDF file
    packages: tuple[tuple[str, str], ...] = ()  # package:// name -> folder, for the URDF's mesh URIs
    dh_rows: tuple[DHRow, ...] = ()
    dh_base: Pose = Pose()  # pose of D–H frame 0 in the robot base frame
    dh_torso_offset: tuple[float, float] = (0.0, 0.0)  # where a torso pillar is drawn beside the arm (x, y)
    # Largest angle between the approach axis and straight down that IK may use [deg].
    approach_tolerance_deg: float = 20.0
    # For ee_delta control: the action that maps to +1 after scaling (m and rad per tick).
    ee_delta_scale: tuple[float, float] = (0.02, 0.1)
    notes: str = ""
    defined_in: str = ""  # the robots file
    builtin: bool = False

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


ROBOTS: dict[str, RobotSpec] = {}
_FILES: dict[str, tuple[str, ...]] = {}  # robots file (resolved) -> the names it registered
_READ: dict[str, tuple[int, int]] = {}  # robots file -> (size, mtime_ns) when it was last read and registered
_LOCK = threading.RLock()
_ENV_LOADED: set[str] = set()


def _ensure_loaded() -> dict[str, RobotSpec]:
    """The registry, with the built-in robots and the files of ``XEMBODY_ROBOTS`` loaded on first use."""
    with _LOCK:
        if not ROBOTS:
            _add(_read(BUILTIN_FILE, builtin=True), str(BUILTIN_FILE))
        for f in filter(None, os.environ.get(ROBOTS_ENV, "").split(os.pathsep)):
            if f not in _ENV_LOADED:
                _ENV_LOADED.add(f)  # once, even when it fails: the error is raised here, not on every lookup
                _register_file(f)
    return ROBOTS


def _read(path: Path, builtin: bool = False) -> list[RobotSpec]:
    from sim_eval.robots.robots_file import read_robots_file

    return read_robots_file(path, builtin=builtin)


def _add(specs: list[RobotSpec], key: str) -> list[str]:
    for s in specs:
        old = ROBOTS.get(s.name)
        if old is not None and old != s:
            where = "built in" if old.builtin else f"defined in {old.defined_in}"
            raise RobotsFileError(
                f"{s.defined_in}: robot '{s.name}', key 'name': a robot of that name is already {where}"
            )
    for s in specs:
        ROBOTS[s.name] = s
    _FILES[key] = tuple(s.name for s in specs)
    return [s.name for s in specs]


def register_robots_file(path: str | Path) -> list[str]:
    """Add every robot of a robots YAML file to the registry; returns their names.

    Loading the same file again is a no-op; a name that is already taken by a different robot
    is a ``RobotsFileError`` naming both files.
    """
    with _LOCK:
        _ensure_loaded()
        return _register_file(path)


def _register_file(path: str | Path) -> list[str]:
    """Register a robots file; one already registered and unchanged since is not read again (the
    Dagster resources register their files at every stage)."""
    p = Path(path).expanduser().resolve()
    key = str(p)
    sig = (p.stat().st_size, p.stat().st_mtime_ns) if p.is_file() else None
    if sig is not None and key in _FILES and _READ.get(key) == sig and all(n in ROBOTS for n in _FILES[key]):
        return list(_FILES[key])
    names = _add(_read(p), key)
    if sig is not None:
        _READ[key] = sig
    return names


@contextlib.contextmanager
def extra_robots(path: str | Path):
    """The robots of ``path`` registered for the duration of the block (tests, one-off checks)."""
    with _LOCK:
        before = dict(_ensure_loaded())
        files = dict(_FILES)
    try:
        yield register_robots_file(path)
    finally:
        with _LOCK:
            ROBOTS.clear()
            ROBOTS.update(before)
            _FILES.clear()
            _FILES.update(files)


def get_spec(name: str) -> RobotSpec:
    robots = _ensure_loaded()
    try:
        return robots[name]
    except KeyError:
        raise UnknownRobotError(f"unknown robot '{name}'; known robots: {', '.join(sorted(robots))}") from None


def robot_names() -> list[str]:
    """Every registered robot: the built-in ones, then those of robots files in the order they were added."""
    return list(_ensure_loaded())


def builtin_robot_names() -> list[str]:
    """The seven robots of ``builtin.yaml``, which the built-in dataset profiles are made of."""
    return [n for n, s in _ensure_loaded().items() if s.builtin]


def home_array(spec: RobotSpec) -> np.ndarray:
    return np.asarray(spec.home_q, dtype=float)


__all__ = [
    "ROBOTS",
    "CameraSpec",
    "GripperSpec",
    "RobotSpec",
    "RobotsFileError",
    "UnknownRobotError",
    "builtin_robot_names",
    "field",
    "get_spec",
    "register_robots_file",
    "robot_names",
    "extra_robots",
]
