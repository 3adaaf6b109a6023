"""The YAML topic mapping of the ROS 2 MCAP reader (``ros2_mcap.read_ros2_mcap``): parsing and validation.

ROS 2 bags carry no notion of "state" or "action": a mapping says which topic is which::

    robot: panda                 # the robot the bag records: a registry name (`xembody robots`) or
                                 #   the robot's own name (ingested and flagged unregistered_robot)
    control_rate_hz: 15          # optional
    instruction: "pick up the red cube"   # optional; a topic mapped to `instruction` wins
    action_convention: joint_position     # optional: joint_position | ee_delta
    action_from: next_state      # optional, for bags without a command topic: the action of tick t
                                 #   is the state of tick t+1 (joint positions, then the gripper if
                                 #   mapped); the last tick has no next state and is dropped
    topics:
      /joint_states:
        feature: observation.state   # observation.state | action | observation.images.<cam>
        fields: [position]           #   | ee_pose | gripper | instruction | extras.<name>
        joints: [j1, j2, j3]         # optional (JointState): pick and order columns by joint name
      /arm/command:
        feature: action
        fields: [position]
      /wrist/image/compressed:
        feature: observation.images.wrist
        camera_info: /wrist/camera_info  # optional (images): sensor_msgs/msg/CameraInfo -> intrinsics
        extrinsics:                  # optional, needs camera_info: X_BC, the camera pose in the robot
          xyz: [0.5, 0.0, 0.6]       #   base frame, camera axes +z forward, +x right, +y down
          quat_wxyz: [0.0, 0.7071, -0.7071, 0.0]
        # or: extrinsics: {tf: /tf_static, base_frame: base_link, camera_frame: cam_optical_frame}
        #     (camera_frame defaults to the CameraInfo header's frame_id)
      /tf:
        feature: ee_pose
        child_frame: tool0           # required for tf2_msgs/msg/TFMessage
      /gripper/state:
        feature: gripper
        fields: [position[0]]        # field paths: a.b.c, list[i], list[a:b]
        stamp: log_time              # auto (header.stamp when set, else log time) | header | log_time
Feature names are LeRobot's feature keys (``feature_keys``) plus ``ee_pose``, ``gripper``,
``instruction`` and ``extras.<name>``. Every problem raises ``MappingError`` naming the file (or
origin) and the key. ``robot`` is required where the mapping is used to ingest
(``load_mapping(path, require_robot=True)``, as ``ingest`` does before reading any bag); the
readers also accept a mapping without it (to inspect a bag).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from assets.core.feature_keys import ACTION, OBS_IMAGES_PREFIX, OBS_STATE

FEATURES = (OBS_STATE, ACTION, "ee_pose", "gripper", "instruction")
FEATURE_PREFIXES = (OBS_IMAGES_PREFIX, "extras.")
STAMP_MODES = ("auto", "header", "log_time")
ACTION_CONVENTIONS = ("joint_position", "ee_delta")
ACTION_FROM = ("next_state",)  # derived actions: the next tick's observation.state (LeRobot's convention)
_PATH_RE = re.compile(r"^[A-Za-z_]\w*(\[-?\d*(:-?\d*)?\])*(\.[A-Za-z_]\w*(\[-?\d*(:-?\d*)?\])*)*$")


class MappingError(ValueError):
    """A topic mapping is malformed; names the file (or origin), the key and the problem."""

    reason = "bad_mapping"

    def __init__(self, origin: Path | str, problem: str):
        self.origin, self.problem = origin, problem
        super().__init__(f"{origin}: {problem}")


@dataclass(frozen=True)
class CameraExtrinsics:
    """A camera's pose X_BC in the robot base frame (camera axes +z forward, +x right, +y down):
    a fixed pose from the mapping, or the chain of transforms from ``base_frame`` to
    ``camera_frame`` in a TF topic (``tf2_msgs/msg/TFMessage``, e.g. /tf_static)."""

    pose: tuple[float, ...] | None = None  # [x y z qw qx qy qz], quaternion normalized
    tf_topic: str | None = None
    base_frame: str | None = None
    camera_frame: str | None = None  # None: the CameraInfo header's frame_id


@dataclass(frozen=True)
class TopicMapping:
    topic: str
    feature: str
    fields: tuple[str, ...] = ()
    names: tuple[str, ...] | None = None  # column names (override)
    joints: tuple[str, ...] | None = None  # JointState: select / order columns by joint name
    child_frame: str | None = None  # TFMessage: the transform to take
    parent_frame: str | None = None
    stamp: str = "auto"
    camera_info: str | None = None  # images: the sensor_msgs/msg/CameraInfo topic of this camera
    extrinsics: CameraExtrinsics | None = None  # images: where X_BC comes from


@dataclass(frozen=True)
class Ros2Mapping:
    topics: tuple[TopicMapping, ...] = ()
    robot: str | None = None
    control_rate_hz: float | None = None
    instruction: str | None = None
    action_convention: str | None = None
    action_from: str | None = None  # "next_state": the action is derived from the state (ACTION_FROM)

    def for_feature(self, feature: str) -> list[TopicMapping]:
        return [t for t in self.topics if t.feature == feature]

    def wanted_topics(self) -> set[str]:
        """Every topic whose messages the reader keeps: mapped ones, camera info and TF topics."""
        out = {t.topic for t in self.topics}
        for t in self.topics:
            if t.camera_info:
                out.add(t.camera_info)
            if t.extrinsics is not None and t.extrinsics.tf_topic:
                out.add(t.extrinsics.tf_topic)
        return out


EMPTY_MAPPING = Ros2Mapping()
_ROBOT_NEEDED = (
    "name the robot the bag records, e.g. 'robot: panda' (a registry name, see `xembody robots`; "
    "another name is ingested and flagged unregistered_robot)"
)
_TOP_KEYS = {"topics", "robot", "control_rate_hz", "instruction", "action_convention", "action_from"}
_TOPIC_KEYS = {
    "feature",
    "fields",
    "names",
    "joints",
    "child_frame",
    "parent_frame",
    "stamp",
    "camera_info",
    "extrinsics",
}
_POSE_KEYS = {"xyz", "quat_wxyz"}
_TF_KEYS = {"tf", "base_frame", "camera_frame"}


def load_mapping(path: str | Path, require_robot: bool = False) -> Ros2Mapping:
    """Load a YAML topic mapping; raises ``MappingError`` naming the file and the bad key
    (``require_robot``: a mapping without ``robot`` is one, as ingest needs it)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise MappingError(path, "mapping file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise MappingError(path, f"not valid YAML{where} ({getattr(exc, 'problem', exc)})") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise MappingError(path, f"cannot read the mapping ({exc})") from exc
    return parse_mapping(data, origin=path, require_robot=require_robot)


def parse_mapping(data, origin: Path | str = "<mapping>", require_robot: bool = False) -> Ros2Mapping:
    """Validate a mapping given as a dict (the YAML document); see the module docstring.
    ``require_robot``: a missing ``robot`` key is a ``MappingError`` too."""
    if data is None:
        if require_robot:
            raise MappingError(origin, f"the mapping is empty; it needs at least {_ROBOT_NEEDED}")
        return EMPTY_MAPPING
    if not isinstance(data, dict):
        raise MappingError(origin, f"the mapping must be a YAML mapping (key: value), got {type(data).__name__}")
    _reject_unknown_keys(origin, "", data, _TOP_KEYS, "top-level ")
    robot = data.get("robot")
    if robot is not None and not (isinstance(robot, str) and robot.strip()):
        raise MappingError(origin, f"'robot' must be a non-empty string, got {robot!r}")
    if robot is None and require_robot:
        raise MappingError(origin, f"key 'robot' is missing: {_ROBOT_NEEDED}")
    rate = data.get("control_rate_hz")
    if rate is not None:
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not rate > 0:
            raise MappingError(origin, f"'control_rate_hz' must be a positive number, got {rate!r}")
        rate = float(rate)
    instruction = data.get("instruction")
    if instruction is not None and not isinstance(instruction, str):
        raise MappingError(origin, f"'instruction' must be a string, got {instruction!r}")
    conv = data.get("action_convention")
    if conv is not None and conv not in ACTION_CONVENTIONS:
        raise MappingError(origin, f"'action_convention' must be one of {list(ACTION_CONVENTIONS)}, got {conv!r}")
    action_from = data.get("action_from")
    if action_from is not None and action_from not in ACTION_FROM:
        raise MappingError(
            origin,
            f"'action_from' must be one of {list(ACTION_FROM)} (the next tick's {OBS_STATE}), got {action_from!r}; "
            f"leave it out to map the action from a topic",
        )
    if action_from is not None and conv not in (None, "joint_position"):
        raise MappingError(
            origin, f"'action_from: {action_from}' gives joint-position actions; 'action_convention' is {conv!r}"
        )
    topics_raw = data.get("topics") or {}
    if not isinstance(topics_raw, dict):
        raise MappingError(origin, f"'topics' must map topic names to settings, got {type(topics_raw).__name__}")
    topics = []
    for topic, spec in topics_raw.items():
        topics.append(_parse_topic(origin, str(topic), spec))
    for feat in FEATURES:
        claimed = [t.topic for t in topics if t.feature == feat]
        if len(claimed) > 1:
            raise MappingError(origin, f"feature '{feat}' is mapped from several topics {claimed}; map it from one")
    cams = [t.feature for t in topics if t.feature.startswith(OBS_IMAGES_PREFIX)]
    if len(cams) != len(set(cams)):
        raise MappingError(origin, f"a camera feature is mapped from several topics: {sorted(cams)}")
    if action_from is not None:
        commanded = [t.topic for t in topics if t.feature == ACTION]
        if commanded:
            raise MappingError(
                origin,
                f"'action_from: {action_from}' derives the action, but topic '{commanded[0]}' is mapped to "
                f"{ACTION} too; keep one of them",
            )
        if not any(t.feature == OBS_STATE for t in topics):
            raise MappingError(origin, f"'action_from: {action_from}' needs a topic mapped to {OBS_STATE}")
        conv = "joint_position"
    return Ros2Mapping(
        tuple(topics),
        robot=robot,
        control_rate_hz=rate,
        instruction=instruction,
        action_convention=conv,
        action_from=action_from,
    )


def _reject_unknown_keys(origin, where: str, data: dict, allowed: frozenset | set, kind: str = "") -> None:
    unknown = sorted(set(map(str, data)) - allowed)
    if unknown:
        raise MappingError(origin, f"{where}unknown {kind}key(s) {unknown}; expected some of {sorted(allowed)}")


def _str_list(origin, topic: str, key: str, value) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise MappingError(origin, f"topic '{topic}': '{key}' must be a list of strings, got {value!r}")
    return tuple(value)


def _parse_topic(origin, topic: str, spec) -> TopicMapping:
    if isinstance(spec, str):
        spec = {"feature": spec}
    if not isinstance(spec, dict):
        raise MappingError(origin, f"topic '{topic}': settings must be a mapping with at least 'feature', got {spec!r}")
    _reject_unknown_keys(origin, f"topic '{topic}': ", spec, _TOPIC_KEYS)
    feat = spec.get("feature")
    if not isinstance(feat, str) or not (
        feat in FEATURES
        or (feat.startswith(FEATURE_PREFIXES) and len(feat.split(".")[-1]) > 0 and feat not in FEATURE_PREFIXES)
    ):
        raise MappingError(
            origin,
            f"topic '{topic}': 'feature' must be one of {list(FEATURES)} or start with "
            f"{list(FEATURE_PREFIXES)}, got {feat!r}",
        )
    fields = _str_list(origin, topic, "fields", spec["fields"]) if spec.get("fields") is not None else ()
    for fp in fields:
        if not _PATH_RE.match(fp):
            raise MappingError(origin, f"topic '{topic}': field path '{fp}' is not of the form a.b[0].c or a[0:3]")
    names = _str_list(origin, topic, "names", spec["names"]) if spec.get("names") is not None else None
    joints = _str_list(origin, topic, "joints", spec["joints"]) if spec.get("joints") is not None else None
    stamp = spec.get("stamp", "auto")
    if stamp not in STAMP_MODES:
        raise MappingError(origin, f"topic '{topic}': 'stamp' must be one of {list(STAMP_MODES)}, got {stamp!r}")
    for k in ("child_frame", "parent_frame", "camera_info"):
        if spec.get(k) is not None and not (isinstance(spec[k], str) and spec[k]):
            raise MappingError(origin, f"topic '{topic}': '{k}' must be a string, got {spec[k]!r}")
    camera_info, extrinsics = spec.get("camera_info"), None
    if (camera_info is not None or spec.get("extrinsics") is not None) and not feat.startswith(OBS_IMAGES_PREFIX):
        raise MappingError(origin, f"topic '{topic}': 'camera_info' and 'extrinsics' belong to camera features only")
    if spec.get("extrinsics") is not None:
        if camera_info is None:
            raise MappingError(origin, f"topic '{topic}': 'extrinsics' needs 'camera_info' (the intrinsics)")
        extrinsics = _parse_extrinsics(origin, topic, spec["extrinsics"])
    return TopicMapping(
        topic,
        feat,
        fields,
        names,
        joints,
        spec.get("child_frame"),
        spec.get("parent_frame"),
        stamp,
        camera_info,
        extrinsics,
    )


def _numbers(origin, topic: str, key: str, value, n: int) -> list[float]:
    ok = isinstance(value, list) and len(value) == n
    ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    if not ok:
        raise MappingError(origin, f"topic '{topic}': extrinsics '{key}' must be a list of {n} numbers, got {value!r}")
    return [float(v) for v in value]


def _parse_extrinsics(origin, topic: str, spec) -> CameraExtrinsics:
    """``{xyz: [3], quat_wxyz: [4]}`` or ``{tf: <topic>, base_frame: .., camera_frame: ..}``."""
    if not isinstance(spec, dict):
        raise MappingError(origin, f"topic '{topic}': 'extrinsics' must be a mapping, got {spec!r}")
    if "tf" in spec:
        _reject_unknown_keys(origin, f"topic '{topic}': extrinsics: ", spec, _TF_KEYS)
        for k in ("tf", "base_frame", "camera_frame"):
            if (k != "camera_frame" or spec.get(k) is not None) and not (isinstance(spec.get(k), str) and spec[k]):
                raise MappingError(origin, f"topic '{topic}': extrinsics '{k}' must be a string, got {spec.get(k)!r}")
        return CameraExtrinsics(None, spec["tf"], spec["base_frame"], spec.get("camera_frame"))
    _reject_unknown_keys(origin, f"topic '{topic}': extrinsics: ", spec, _POSE_KEYS)
    missing = sorted(_POSE_KEYS - set(spec))
    if missing:
        raise MappingError(
            origin, f"topic '{topic}': extrinsics need {missing} (or 'tf', 'base_frame' for a TF lookup)"
        )
    xyz = _numbers(origin, topic, "xyz", spec["xyz"], 3)
    quat = _numbers(origin, topic, "quat_wxyz", spec["quat_wxyz"], 4)
    norm = math.sqrt(sum(v * v for v in quat))
    if norm < 1e-9:
        raise MappingError(origin, f"topic '{topic}': extrinsics 'quat_wxyz' is the zero quaternion")
    return CameraExtrinsics(tuple(xyz + [v / norm for v in quat]))


def as_mapping(mapping) -> Ros2Mapping:
    """A ``Ros2Mapping`` from a mapping, a dict (the YAML document), a YAML path or None (maps nothing)."""
    if mapping is None:
        return EMPTY_MAPPING
    if isinstance(mapping, Ros2Mapping):
        return mapping
    if isinstance(mapping, dict):
        return parse_mapping(mapping)
    if isinstance(mapping, (str, Path)):
        return load_mapping(mapping)
    raise MappingError("<mapping>", f"expected a Ros2Mapping, dict or YAML path, got {type(mapping).__name__}")
