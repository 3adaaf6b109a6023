"""Encoders the reader tests write their fixtures with (not part of the package: the readers only read).

- ``write_tfrecord``: TFRecord framing with both masked CRC32Cs;
- ``encode_example``: a ``tf.train.Example`` through the package's protobuf classes;
- ``STANDARD_MSGDEFS``: ROS 2 message definitions (``ros2msg`` text) of the standard messages,
  for ``mcap_ros2.writer.Writer.register_msgdef``;
- ``MAPPING_YAML``: a topic mapping for the bag ``test_ros2_mcap.py`` writes;
- ``jpeg``, ``noise``: small JPEG frames and random images; ``reasons``: the problem reasons of a read.

Imported by the test modules beside it as ``reader_encoders`` (pytest puts a test file's folder
on ``sys.path``; the name is unique across tests/).
"""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
from PIL import Image

from assets.core.types import ReadResult
from assets.readers.tf_example import BytesList, Example, Feature, FloatList, Int64List
from assets.readers.tfrecord import masked_crc32c

# ---------------------------------------------------------------------------------------------
# Images and read results


def jpeg(value: int | np.ndarray, size: int = 16) -> bytes:
    img = value if isinstance(value, np.ndarray) else np.full((size, size, 3), value, np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def noise(seed: int, size: int = 16) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (size, size, 3), dtype=np.uint8)


def reasons(res: ReadResult) -> list[str]:
    return [p.reason for p in res.problems]


# ---------------------------------------------------------------------------------------------
# TFRecord / tf.train.Example


def write_tfrecord(path: Path | str, payloads: list[bytes]) -> None:
    """Write payloads with TFRecord framing."""
    with open(path, "wb") as f:
        for p in payloads:
            header = struct.pack("<Q", len(p))
            f.write(header + struct.pack("<I", masked_crc32c(header)) + p + struct.pack("<I", masked_crc32c(p)))


def feature(value: list[bytes] | np.ndarray | list[float] | list[int]):
    """One ``Feature``: a list of bytes, else floats (float dtype) or int64s."""
    if isinstance(value, list) and (not value or isinstance(value[0], (bytes, bytearray))):
        return Feature(bytes_list=BytesList(value=[bytes(v) for v in value]))
    arr = np.asarray(value)
    if arr.dtype.kind == "f":
        return Feature(float_list=FloatList(value=arr.astype(np.float32).ravel().tolist()))
    return Feature(int64_list=Int64List(value=[int(v) for v in arr.ravel()]))


def encode_example(features: dict[str, list[bytes] | np.ndarray | list[float] | list[int]]) -> bytes:
    """Serialize {key: bytes list | float array | int array} as a ``tf.train.Example`` (packed lists)."""
    ex = Example()
    for key, value in features.items():
        ex.features.feature[key].CopyFrom(feature(value))
    return ex.SerializeToString()


# ---------------------------------------------------------------------------------------------
# ROS 2 message definitions of the standard messages

_SEP = "=" * 80
_TIME = "int32 sec\nuint32 nanosec"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id"


def _msgdef(main: str, *deps: tuple[str, str]) -> str:
    return main + "".join(f"\n{_SEP}\nMSG: {name}\n{text}" for name, text in deps)


_DEP_HEADER = (("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME))
_DEP_POSE = (
    ("geometry_msgs/Pose", "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation"),
    ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z"),
    ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w"),
)
_DEP_TRANSFORM = (
    ("geometry_msgs/Transform", "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation"),
    ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z"),
    ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w"),
)
_TRANSFORM_STAMPED = "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform"

STANDARD_MSGDEFS: dict[str, str] = {
    "sensor_msgs/msg/JointState": _msgdef(
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort", *_DEP_HEADER
    ),
    "sensor_msgs/msg/CompressedImage": _msgdef("std_msgs/Header header\nstring format\nuint8[] data", *_DEP_HEADER),
    "sensor_msgs/msg/Image": _msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
        "uint8[] data",
        *_DEP_HEADER,
    ),
    "geometry_msgs/msg/PoseStamped": _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Pose pose", *_DEP_HEADER, *_DEP_POSE
    ),
    "geometry_msgs/msg/TransformStamped": _msgdef(_TRANSFORM_STAMPED, *_DEP_HEADER, *_DEP_TRANSFORM),
    "tf2_msgs/msg/TFMessage": _msgdef(
        "geometry_msgs/TransformStamped[] transforms",
        ("geometry_msgs/TransformStamped", _TRANSFORM_STAMPED),
        *_DEP_HEADER,
        *_DEP_TRANSFORM,
    ),
    "sensor_msgs/msg/CameraInfo": _msgdef(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi",
        *_DEP_HEADER,
        (
            "sensor_msgs/RegionOfInterest",
            "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify",
        ),
    ),
    "std_msgs/msg/String": "string data",
    "std_msgs/msg/Float64MultiArray": _msgdef(
        "std_msgs/MultiArrayLayout layout\nfloat64[] data",
        ("std_msgs/MultiArrayLayout", "std_msgs/MultiArrayDimension[] dim\nuint32 data_offset"),
        ("std_msgs/MultiArrayDimension", "string label\nuint32 size\nuint32 stride"),
    ),
}


# ---------------------------------------------------------------------------------------------
# A topic mapping for the bag test_ros2_mcap.py writes

MAPPING_YAML = """
robot: xarm7
control_rate_hz: 10
action_convention: joint_position
topics:
  /joint_states: {feature: observation.state, fields: [position]}
  /joint_command: {feature: action, joints: [j1, j2, j3]}
  /wrist/image/compressed: {feature: observation.images.wrist}
  /top/image_raw: {feature: observation.images.top}
  /tf: {feature: ee_pose, child_frame: tool0}
  /ee_pose: {feature: extras.pose_topic}
  /instruction: {feature: instruction}
"""
