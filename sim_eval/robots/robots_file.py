"""Robots as data: a YAML file of robot definitions → ``RobotSpec`` records.

The seven built-in robots are defined in ``sim_eval/robots/builtin.yaml`` in exactly the form a
user's file takes (``docs/robots.md`` documents every key). Everything that can be checked
without Drake is checked here, so a mistake is reported with the file, the robot and the key:
unknown or missing keys, wrong types and lengths, a URDF that is not there or not XML, joints
and links that the URDF does not have. Whether Drake can parse the model is checked when the
robot is loaded (``sim_eval.robots.plant``), with the same kind of message.
"""

from __future__ import annotations

import difflib
import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import yaml

from sim_eval.robots.registry import (
    BUILTIN_PACKAGE,
    CameraSpec,
    DHRow,
    GripperSpec,
    Pose,
    RobotsFileError,
    RobotSpec,
    example_robot_data_dir,
)

REQUIRED = ("name", "arm_joints", "ee_link", "gripper", "control_rate_hz", "action_convention")
OPTIONAL = (
    "urdf",
    "dh",
    "packages",
    "display",
    "ee_offset",
    "approach_axis",
    "camera",
    "home_q",
    "rgba",
    "approach_tolerance_deg",
    "ee_delta_scale",
    "notes",
)
GRIPPER_KEYS = ("type", "max_opening_m", "joints", "closed", "opened")
CAMERA_KEYS = ("width", "height", "fov_y_deg", "rate_hz", "eye", "target")
DH_KEYS = ("rows", "base", "torso_offset")
DH_ROW_KEYS = ("name", "d", "a", "alpha", "offset", "lower", "upper", "velocity")
CONVENTIONS = ("joint_position", "ee_delta")
GRIPPER_TYPES = ("parallel", "jaw", "hand")
NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
# A camera for robots whose file gives none: looking at the front of the table from the front right.
DEFAULT_CAMERA = {"width": 128, "height": 96, "fov_y_deg": 60.0, "eye": (1.0, -0.7, 0.7), "target": (0.3, 0.0, 0.05)}
_PI_RE = re.compile(r"^\s*([+-])?\s*(\d+(?:\.\d*)?)?\s*\*?\s*pi\s*(?:/\s*(\d+(?:\.\d*)?))?\s*$")


class _Where:
    """The file and the robot a value belongs to, for error messages."""

    def __init__(self, path: Path, robot: str | None = None):
        self.path, self.robot = path, robot

    def error(self, key: str, problem: str) -> RobotsFileError:
        who = f"robot '{self.robot}', " if self.robot else ""
        return RobotsFileError(f"{self.path}: {who}key '{key}': {problem}")


def _number(where: _Where, key: str, v: Any) -> float:
    """A finite number; strings like "pi/2", "-pi", "2*pi" are accepted for angles."""
    if isinstance(v, bool):
        raise where.error(key, f"expected a number, got {v!r}")
    if isinstance(v, int | float):
        out = float(v)
    elif isinstance(v, str) and (m := _PI_RE.match(v)):
        sign = -1.0 if m.group(1) == "-" else 1.0
        out = sign * float(m.group(2) or 1.0) * math.pi / float(m.group(3) or 1.0)
    else:
        raise where.error(key, f"expected a number, got {v!r}")
    if not math.isfinite(out):
        raise where.error(key, f"expected a finite number, got {v!r}")
    return out


def _vector(where: _Where, key: str, v: Any, n: int | None = None) -> tuple[float, ...]:
    if not isinstance(v, list | tuple):
        raise where.error(key, f"expected a list of numbers, got {v!r}")
    if n is not None and len(v) != n:
        raise where.error(key, f"expected {n} numbers, got {len(v)}")
    return tuple(_number(where, key, x) for x in v)


def _names(where: _Where, key: str, v: Any) -> tuple[str, ...]:
    if not isinstance(v, list | tuple) or not all(isinstance(x, str) and x for x in v):
        raise where.error(key, f"expected a list of names, got {v!r}")
    if len(set(v)) != len(v):
        raise where.error(key, "names repeat")
    return tuple(v)


def _check_keys(where: _Where, key: str, d: Any, allowed: tuple[str, ...], required: tuple[str, ...]) -> dict:
    if not isinstance(d, dict):
        raise where.error(key, f"expected a mapping, got {type(d).__name__}")
    for k in d:
        if k not in allowed:
            close = difflib.get_close_matches(str(k), allowed, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else f" (allowed: {', '.join(allowed)})"
            raise where.error(f"{key}.{k}" if key else str(k), f"unknown key{hint}")
    for k in required:
        if k not in d:
            raise where.error(f"{key}.{k}" if key else k, "missing")
    return d


def _resolve(where: _Where, key: str, ref: str, base: Path, packages: dict[str, Path]) -> Path:
    """A ``package://NAME/...`` URI or a path relative to the YAML file."""
    if ref.startswith("package://"):
        pkg, _, rest = ref[len("package://") :].partition("/")
        if pkg not in packages:
            raise where.error(key, f"unknown package '{pkg}' (known: {', '.join(sorted(packages))})")
        return packages[pkg] / rest
    p = Path(ref).expanduser()
    return p if p.is_absolute() else (base / p)


def _packages(where: _Where, raw: Any, base: Path) -> dict[str, Path]:
    out: dict[str, Path] = {}
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise where.error("packages", "expected a mapping of package name to folder")
    for name, folder in raw.items():
        if not isinstance(folder, str):
            raise where.error(f"packages.{name}", f"expected a folder, got {folder!r}")
        p = Path(folder).expanduser()
        p = p if p.is_absolute() else base / p
        if not p.is_dir():
            raise where.error(f"packages.{name}", f"folder {p} does not exist")
        out[str(name)] = p.resolve()
    return out


def _builtin_packages() -> dict[str, Path]:
    """``example-robot-data``, the package of the built-in robots, for every file (when installed)."""
    try:
        return {BUILTIN_PACKAGE: example_robot_data_dir()}
    except FileNotFoundError:
        return {}


def _urdf_names(where: _Where, path: Path) -> tuple[dict[str, str], set[str]]:
    """The URDF's joints (name → type) and links, read as XML."""
    if not path.is_file():
        raise where.error("urdf", f"file {path} does not exist")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise where.error("urdf", f"{path} is not valid XML ({exc})") from None
    if root.tag != "robot":
        raise where.error("urdf", f"{path}: the root element is <{root.tag}>, not <robot>")
    joints = {j.get("name", ""): j.get("type", "") for j in root.findall("joint")}
    links = {lk.get("name", "") for lk in root.findall("link")}
    return joints, links


def _gripper(where: _Where, raw: Any) -> GripperSpec:
    g = _check_keys(where, "gripper", raw, GRIPPER_KEYS, ("type", "max_opening_m"))
    if g["type"] not in GRIPPER_TYPES:
        raise where.error("gripper.type", f"'{g['type']}' is not one of {', '.join(GRIPPER_TYPES)}")
    opening = _number(where, "gripper.max_opening_m", g["max_opening_m"])
    if opening <= 0:
        raise where.error("gripper.max_opening_m", f"must be > 0, got {opening}")
    joints = _names(where, "gripper.joints", g.get("joints", []))
    closed = _vector(where, "gripper.closed", g.get("closed", [0.0] * len(joints)), len(joints))
    opened = _vector(where, "gripper.opened", g.get("opened", [0.0] * len(joints)), len(joints))
    if joints and "opened" not in g:
        raise where.error("gripper.opened", "missing: the joint positions of the open gripper")
    return GripperSpec(g["type"], opening, joints, closed, opened)


def _camera(where: _Where, raw: Any, control_rate_hz: float) -> CameraSpec:
    c = _check_keys(where, "camera", raw if raw is not None else {}, CAMERA_KEYS, ())
    c = {**DEFAULT_CAMERA, "rate_hz": control_rate_hz, **c}
    w, h = (int(_number(where, f"camera.{k}", c[k])) for k in ("width", "height"))
    if w < 8 or h < 8:
        raise where.error("camera", f"image size {w}x{h} is too small")
    fov = _number(where, "camera.fov_y_deg", c["fov_y_deg"])
    if not 1.0 <= fov <= 170.0:
        raise where.error("camera.fov_y_deg", f"must be within 1 … 170 degrees, got {fov}")
    rate = _number(where, "camera.rate_hz", c["rate_hz"])
    if rate <= 0:
        raise where.error("camera.rate_hz", f"must be > 0, got {rate}")
    eye, target = _vector(where, "camera.eye", c["eye"], 3), _vector(where, "camera.target", c["target"], 3)
    if math.dist(eye, target) < 1e-6:
        raise where.error("camera", "eye and target coincide")
    return CameraSpec(w, h, fov, rate, eye, target)  # type: ignore[arg-type]


def _dh(where: _Where, raw: Any) -> tuple[tuple[DHRow, ...], Pose, tuple[float, float]]:
    d = _check_keys(where, "dh", raw, DH_KEYS, ("rows",))
    rows_raw = d["rows"]
    if not isinstance(rows_raw, list) or not rows_raw:
        raise where.error("dh.rows", "expected a non-empty list of rows")
    rows = []
    for i, r in enumerate(rows_raw):
        key = f"dh.rows[{i}]"
        r = _check_keys(where, key, r, DH_ROW_KEYS, DH_ROW_KEYS)
        vals = {k: _number(where, f"{key}.{k}", r[k]) for k in DH_ROW_KEYS[1:]}
        if vals["lower"] >= vals["upper"]:
            raise where.error(f"{key}.lower", f"lower {vals['lower']} is not below upper {vals['upper']}")
        if vals["velocity"] <= 0:
            raise where.error(f"{key}.velocity", f"must be > 0, got {vals['velocity']}")
        rows.append(DHRow(str(r["name"]), **vals))
    base = _check_keys(where, "dh.base", d.get("base", {}), ("rpy", "xyz"), ())
    rpy = _vector(where, "dh.base.rpy", base.get("rpy", [0, 0, 0]), 3)
    xyz = _vector(where, "dh.base.xyz", base.get("xyz", [0, 0, 0]), 3)
    pose = Pose(rpy, xyz)  # type: ignore[arg-type]
    torso = _vector(where, "dh.torso_offset", d.get("torso_offset", [0.0, 0.0]), 2)
    return tuple(rows), pose, torso  # type: ignore[return-value]


def parse_robot(raw: Any, path: Path, builtin: bool = False) -> RobotSpec:
    """One robot entry of a robots file as a ``RobotSpec`` (``path`` is the file, for messages and paths)."""
    where = _Where(path)
    name = raw.get("name") if isinstance(raw, dict) else None
    if isinstance(name, str):
        where.robot = name
    r = _check_keys(where, "", raw, REQUIRED + OPTIONAL, REQUIRED)
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise where.error("name", f"expected a name of letters, digits and '_' starting with a letter, got {name!r}")
    if ("urdf" in r) == ("dh" in r):
        raise where.error("urdf", "give exactly one of 'urdf' (a URDF file) and 'dh' (a D–H table)")
    base = path.parent
    packages = {**_builtin_packages(), **_packages(where, r.get("packages"), base)}
    arm_joints = _names(where, "arm_joints", r["arm_joints"])
    if not 1 <= len(arm_joints) <= 7:
        raise where.error("arm_joints", f"xembody handles arms of 1 to 7 joints, got {len(arm_joints)}")
    ee_link = r["ee_link"]
    if not isinstance(ee_link, str) or not ee_link:
        raise where.error("ee_link", f"expected a link name, got {ee_link!r}")
    gripper = _gripper(where, r["gripper"])
    rate = _number(where, "control_rate_hz", r["control_rate_hz"])
    if rate <= 0:
        raise where.error("control_rate_hz", f"must be > 0, got {rate}")
    convention = r["action_convention"]
    if convention not in CONVENTIONS:
        raise where.error("action_convention", f"'{convention}' is not one of {', '.join(CONVENTIONS)}")

    urdf, dh_rows, dh_base, torso = "", (), Pose(), (0.0, 0.0)
    if "urdf" in r:
        if not isinstance(r["urdf"], str):
            raise where.error("urdf", f"expected a path, got {r['urdf']!r}")
        urdf_file = _resolve(where, "urdf", r["urdf"], base, packages)
        joints, links = _urdf_names(where, urdf_file)
        for key, names in (("arm_joints", arm_joints), ("gripper.joints", gripper.joints)):
            for j in names:
                if j not in joints:
                    raise where.error(key, f"joint '{j}' is not in {urdf_file}")
                if joints[j] in ("fixed", "floating", "planar"):
                    raise where.error(key, f"joint '{j}' in {urdf_file} is {joints[j]}, not a 1-DoF joint")
        if ee_link not in links:
            close = difflib.get_close_matches(ee_link, sorted(links), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise where.error("ee_link", f"link '{ee_link}' is not in {urdf_file}{hint}")
        urdf = str(urdf_file.resolve())
    else:
        dh_rows, dh_base, torso = _dh(where, r["dh"])
        if tuple(row.name for row in dh_rows) != arm_joints:
            raise where.error("arm_joints", "must list the D–H rows' names in order")
        if ee_link != "tool":
            raise where.error("ee_link", "a D–H arm's tool link is called 'tool'")
    home = _vector(where, "home_q", r["home_q"], len(arm_joints)) if "home_q" in r else ()
    ee_scale = _vector(where, "ee_delta_scale", r.get("ee_delta_scale", [0.02, 0.1]), 2)
    if min(ee_scale) <= 0:
        raise where.error("ee_delta_scale", f"both scales must be > 0, got {list(ee_scale)}")
    approach = _vector(where, "approach_axis", r.get("approach_axis", [0.0, 0.0, 1.0]), 3)
    if math.hypot(*approach) < 1e-9:
        raise where.error("approach_axis", "must not be the zero vector")
    rgba = _vector(where, "rgba", r.get("rgba", [0.8, 0.8, 0.82, 1.0]), 4)
    if not all(0.0 <= c <= 1.0 for c in rgba):
        raise where.error("rgba", f"colour components must be within 0 … 1, got {list(rgba)}")
    tol = _number(where, "approach_tolerance_deg", r.get("approach_tolerance_deg", 20.0))
    if not 0.0 < tol <= 180.0:
        raise where.error("approach_tolerance_deg", f"must be within (0, 180], got {tol}")
    for key in ("display", "notes"):
        if key in r and not isinstance(r[key], str):
            raise where.error(key, f"expected text, got {r[key]!r}")
    return RobotSpec(
        name=name,
        display=r.get("display", name),
        source="urdf" if urdf else "dh",
        arm_joints=arm_joints,
        ee_body=ee_link,
        ee_offset=_vector(where, "ee_offset", r.get("ee_offset", [0.0, 0.0, 0.0]), 3),  # type: ignore[arg-type]
        approach_axis=approach,  # type: ignore[arg-type]
        gripper=gripper,
        control_rate_hz=rate,
        action_convention=convention,
        camera=_camera(where, r.get("camera"), rate),
        home_q=home,
        rgba=rgba,  # type: ignore[arg-type]
        urdf=urdf,
        packages=tuple(sorted((k, str(v)) for k, v in packages.items())),
        dh_rows=dh_rows,
        dh_base=dh_base,
        dh_torso_offset=torso,  # type: ignore[arg-type]
        approach_tolerance_deg=tol,
        ee_delta_scale=ee_scale,  # type: ignore[arg-type]
        notes=r.get("notes", ""),
        defined_in=str(path),
        builtin=builtin,
    )


def read_robots_file(path: str | Path, builtin: bool = False) -> list[RobotSpec]:
    """Every robot of a robots YAML file (``robots:`` list); raises ``RobotsFileError`` naming the problem."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise RobotsFileError(f"{path}: robots file does not exist")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise RobotsFileError(f"{path}: not valid YAML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotsFileError(f"{path}: cannot read ({exc})") from None
    where = _Where(path.resolve())
    doc = _check_keys(where, "", doc, ("robots",), ("robots",))
    if not isinstance(doc["robots"], list) or not doc["robots"]:
        raise where.error("robots", "expected a non-empty list of robots")
    specs = [parse_robot(r, path.resolve(), builtin) for r in doc["robots"]]
    seen: set[str] = set()
    for s in specs:
        if s.name in seen:
            raise _Where(path.resolve(), s.name).error("name", "defined twice in this file")
        seen.add(s.name)
    return specs
