"""ROS 2 messages to episode streams (the ROS 2 MCAP reader's per-topic half).

Field access by dotted path, header stamps, and the conversion of one mapped topic's messages
into a state/action array, a transform track, a camera stream or a camera calibration.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass, field

import numpy as np

from assets.core.feature_keys import ACTION, OBS_IMAGES_PREFIX, OBS_STATE
from assets.core.types import RawEpisode, TimedArray, TimedImages, calibration_record
from assets.readers.ros2_mapping import CameraExtrinsics, TopicMapping

_TOKEN_RE = re.compile(r"([A-Za-z_]\w*)|\[(-?\d*)(?::(-?\d*))?\]")

POSE_FIELDS = (
    "position.x",
    "position.y",
    "position.z",
    "orientation.w",
    "orientation.x",
    "orientation.y",
    "orientation.z",
)
TRANSFORM_FIELDS = (
    "transform.translation.x",
    "transform.translation.y",
    "transform.translation.z",
    "transform.rotation.w",
    "transform.rotation.x",
    "transform.rotation.y",
    "transform.rotation.z",
)
POSE_NAMES = ("x", "y", "z", "qw", "qx", "qy", "qz")
_MAGIC = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}


def _short_type(schema_name: str) -> str:
    """'sensor_msgs/msg/JointState' and 'sensor_msgs/JointState' -> 'sensor_msgs/JointState'."""
    parts = schema_name.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) >= 2 else schema_name


def _get(obj, name: str):
    if isinstance(obj, dict):
        return obj[name]
    if not hasattr(obj, name):
        raise KeyError(name)
    return getattr(obj, name)


def resolve_path(msg, path: str):
    """Follow a field path (``pose.position.x``, ``transforms[0].transform``, ``position[0:7]``)."""
    obj = msg
    for m in _TOKEN_RE.finditer(path):
        name, a, b = m.group(1), m.group(2), m.group(3)
        if name is not None:
            obj = _get(obj, name)
        elif b is None and ":" not in m.group(0):
            obj = obj[int(a)]
        else:
            obj = obj[slice(int(a) if a else None, int(b) if b else None)]
    return obj


def _numeric(value) -> np.ndarray:
    if isinstance(value, (bytes, bytearray, memoryview)):
        return np.frombuffer(bytes(value), dtype=np.uint8).astype(np.float64)
    if isinstance(value, str):
        raise TypeError(f"string value {value[:40]!r} where a number was expected")
    arr = np.asarray(value, dtype=np.float64)
    return arr.ravel()


def _stamp_ns(msg) -> int | None:
    try:
        st = msg.header.stamp if not isinstance(msg, dict) else msg["header"]["stamp"]
        sec, nsec = _get(st, "sec"), _get(st, "nanosec")
    except (AttributeError, KeyError, TypeError):
        return None
    return int(sec) * 1_000_000_000 + int(nsec)


@dataclass
class RawTopic:
    """Messages of one channel, raw until decoded."""

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    log_ns: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)
    n: int = 0


class FieldMappingError(ValueError):
    """A mapped field does not fit the topic's messages."""

    reason = "bad_field"


def _default_fields(short: str, feature: str) -> tuple[str, ...]:
    if short == "sensor_msgs/JointState":
        return ("position",)
    if short == "geometry_msgs/PoseStamped":
        return tuple(f"pose.{f}" for f in POSE_FIELDS)
    if short == "geometry_msgs/Pose":
        return POSE_FIELDS
    if short in ("geometry_msgs/TransformStamped", "tf2_msgs/TFMessage"):
        return TRANSFORM_FIELDS
    if short in ("std_msgs/String",) and feature == "instruction":
        return ("data",)
    if short.startswith("std_msgs/") and short.endswith("MultiArray"):
        return ("data",)
    if short.startswith("std_msgs/") and short.split("/")[-1] in ("Float64", "Float32", "Int32", "Int64", "Bool"):
        return ("data",)
    raise FieldMappingError(f"no default fields for {short}; give 'fields' in the mapping")


def apply_topic(
    ep: RawEpisode, tm: TopicMapping, tp: RawTopic, msgs: list, verify_images: bool, notes: list[str]
) -> None:
    """Put one mapped topic's decoded messages into the episode (a camera, the instruction, state,
    action or an extra); raises ``FieldMappingError`` when the mapped fields do not fit them."""
    short = _short_type(tp.schema_name)
    pairs = [(t, m) for t, m in zip(tp.log_ns, msgs) if m is not None]
    if tm.feature.startswith(OBS_IMAGES_PREFIX):
        cam = tm.feature[len(OBS_IMAGES_PREFIX) :]
        imgs = _images(tm, short, pairs, verify_images, notes)
        if imgs is not None:
            ep.images[cam] = imgs
        return
    if tm.feature == "instruction":
        fp = tm.fields[0] if tm.fields else "data"
        texts = []
        for _, m in pairs:
            try:
                texts.append(str(resolve_path(m, fp)))
            except (KeyError, IndexError, TypeError, AttributeError) as exc:
                raise FieldMappingError(f"field '{fp}' not found ({type(exc).__name__}: {exc})") from exc
        if texts:
            if ep.instruction and ep.instruction != texts[0]:
                notes.append(f"instruction from {tm.topic} ('{texts[0]}') replaces the mapping's ('{ep.instruction}')")
            ep.instruction = texts[0]
            if len(set(texts)) > 1:
                notes.append(f"{tm.topic} carries {len(set(texts))} different instructions; the first is used")
        return
    if short == "tf2_msgs/TFMessage":
        pairs = _tf_pairs(tm, pairs, notes)
    arr = _numeric_stream(tm, short, pairs, notes)
    if arr is None:
        return
    if tm.feature == OBS_STATE:
        ep.state = arr
    elif tm.feature == ACTION:
        ep.action = arr
    elif tm.feature.startswith("extras."):
        ep.extras[tm.feature[len("extras.") :]] = arr
    else:  # ee_pose, gripper
        ep.extras[tm.feature] = arr


def _tf_pairs(tm: TopicMapping, pairs: list, notes: list[str]) -> list:
    """Turn TFMessages into (time, TransformStamped) of the mapped child frame."""
    if not tm.child_frame:
        raise FieldMappingError("a tf2_msgs/msg/TFMessage topic needs 'child_frame' in the mapping")
    out, seen = [], set()
    for t, m in pairs:
        for tr in m.transforms:
            seen.add(tr.child_frame_id)
            if tr.child_frame_id == tm.child_frame and (
                tm.parent_frame is None or tr.header.frame_id == tm.parent_frame
            ):
                out.append((t, tr))
    if not out:
        notes.append(
            f"{tm.topic}: no transform to child frame '{tm.child_frame}' "
            f"(child frames present: {sorted(seen) or 'none'})"
        )
    return out


def _numeric_stream(tm: TopicMapping, short: str, pairs: list, notes: list[str]) -> TimedArray | None:
    if not pairs:
        notes.append(f"{tm.topic} ({tm.feature}): no decodable messages")
        return None
    fields = tm.fields or _default_fields(short, tm.feature)
    is_joint = short == "sensor_msgs/JointState"
    ref_names: list[str] | None = list(tm.joints) if tm.joints else None
    rows, times, reordered, header_stamps, missing = [], [], 0, [], 0
    for t, m in pairs:
        parts = []
        for fp in fields:
            try:
                val = resolve_path(m, fp)
                vec = _numeric(val)
            except (KeyError, IndexError, AttributeError) as exc:
                raise FieldMappingError(f"field '{fp}' not found in the message ({type(exc).__name__}: {exc})") from exc
            except (TypeError, ValueError) as exc:
                raise FieldMappingError(f"field '{fp}' is not numeric ({exc})") from exc
            if is_joint and fp in ("position", "velocity", "effort"):
                names = list(m.name)
                if ref_names is None:
                    ref_names = names
                if names != ref_names:
                    reordered += 1
                    lookup = dict(zip(names, vec)) if len(names) == vec.size else {}
                    missing += sum(1 for n in ref_names if n not in lookup)
                    vec = np.array([lookup.get(n, np.nan) for n in ref_names], dtype=np.float64)
            parts.append(vec)
        rows.append(np.concatenate(parts) if parts else np.zeros(0))
        times.append(t)
        header_stamps.append(_stamp_ns(m))
    if reordered and not tm.joints:
        notes.append(
            f"{tm.topic}: joint names differ from the first message's in {reordered} messages (columns matched by name)"
        )
    if missing:
        notes.append(f"{tm.topic}: {missing} joint values missing (NaN) when matching columns by name")
    widths = {r.size for r in rows}
    width = max(widths)
    if len(widths) > 1:
        notes.append(f"{tm.topic}: messages have {sorted(widths)} values; short rows padded with NaN")
    values = np.full((len(rows), width), np.nan)
    for i, r in enumerate(rows):
        values[i, : r.size] = r
    t_ns = _times(tm, np.asarray(times, dtype=np.int64), header_stamps, notes)
    order = np.argsort(t_ns, kind="stable")
    if not np.array_equal(order, np.arange(order.size)):
        notes.append(f"{tm.topic}: messages are not in time order; sorted")
    names = list(tm.names) if tm.names else _column_names(fields, is_joint, ref_names, short, width)
    if names is not None and len(names) != width:
        notes.append(f"{tm.topic}: {len(names)} names for {width} columns; names dropped")
        names = None
    return TimedArray(t_ns[order], values[order], names)


def _column_names(fields, is_joint, joint_names, short, width) -> list[str] | None:
    if is_joint and joint_names:
        if tuple(fields) == ("position",):
            return list(joint_names)
        if all(f in ("position", "velocity", "effort") for f in fields):
            return [f"{j}.{f}" for f in fields for j in joint_names]
    if tuple(fields) in (POSE_FIELDS, tuple(f"pose.{f}" for f in POSE_FIELDS), TRANSFORM_FIELDS):
        return list(POSE_NAMES)
    if len(fields) == width:
        return list(fields)
    return None


def _times(tm: TopicMapping, log_ns: np.ndarray, header_ns: list, notes: list[str]) -> np.ndarray:
    if tm.stamp == "log_time":
        return log_ns
    have = [h is not None and h > 0 for h in header_ns]
    if all(have) and header_ns:
        return np.asarray(header_ns, dtype=np.int64)
    if tm.stamp == "header":
        missing = len(have) - sum(have)
        notes.append(f"{tm.topic}: {missing} messages have no header stamp; log times used for the topic")
    elif any(have):
        notes.append(f"{tm.topic}: header stamps are zero in some messages; log times used for the topic")
    return log_ns


def _compressed_encoding(fmt: str, data: bytes) -> str | None:
    for enc, magic in _MAGIC.items():
        if data[: len(magic)] == magic:
            return enc
    f = fmt.lower()
    return "png" if "png" in f else ("jpeg" if ("jpeg" in f or "jpg" in f) else None)


def _images(tm: TopicMapping, short: str, pairs: list, verify: bool, notes: list[str]) -> TimedImages | None:
    from PIL import Image

    if short not in ("sensor_msgs/CompressedImage", "sensor_msgs/Image"):
        raise FieldMappingError(f"camera features need sensor_msgs/msg/Image or CompressedImage, got {short}")
    times, frames, index, header_stamps, dropped = [], [], [], [], []
    enc0, hw = None, (None, None)
    for i, (t, m) in enumerate(pairs):
        try:
            if short == "sensor_msgs/CompressedImage":
                data = bytes(m.data)
                enc = _compressed_encoding(m.format, data)
                if enc is None or data[: len(_MAGIC[enc])] != _MAGIC[enc]:
                    raise ValueError(f"bytes are not {enc or m.format or 'a known image format'} (format '{m.format}')")
                if enc0 is None:
                    enc0 = enc
                elif enc != enc0:
                    raise ValueError(f"{enc} frame in a {enc0} stream")
                if verify or hw == (None, None):
                    with Image.open(io.BytesIO(data)) as im:
                        if verify:
                            im.load()
                        hw = hw if hw != (None, None) else (im.height, im.width)
                frame = data
            else:
                frame = _raw_image(m)
                enc0 = "rgb8"
                hw = (frame.shape[0], frame.shape[1])
        except Exception as exc:  # PIL and numpy raise several types on corrupt frames
            dropped.append((i, f"{type(exc).__name__}: {exc}"))
            continue
        times.append(t)
        frames.append(frame)
        index.append(i)
        header_stamps.append(_stamp_ns(m))
    if dropped:
        notes.append(
            f"{tm.topic}: {len(dropped)} of {len(pairs)} frames undecodable and dropped "
            f"(first: frame {dropped[0][0]}, {dropped[0][1]})"
        )
    if not frames:
        notes.append(f"{tm.topic} ({tm.feature}): no decodable frames")
        return None
    t_ns = _times(tm, np.asarray(times, dtype=np.int64), header_stamps, notes)
    order = np.argsort(t_ns, kind="stable")
    return TimedImages(
        t_ns[order], [frames[i] for i in order], enc0 or "jpeg", hw[0], hw[1], np.asarray(index, dtype=np.int64)[order]
    )


def _raw_image(m) -> np.ndarray:
    """sensor_msgs/Image (8-bit encodings) -> (H, W, 3) uint8 RGB."""
    enc = m.encoding.lower()
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1}.get(enc)
    if channels is None:
        raise ValueError(f"unsupported image encoding '{m.encoding}' (8-bit rgb/bgr/rgba/bgra/mono only)")
    h, w, step = int(m.height), int(m.width), int(m.step)
    data = np.frombuffer(bytes(m.data), dtype=np.uint8)
    if step < w * channels or data.size < h * step:
        raise ValueError(f"{data.size} bytes for {h}x{w} {m.encoding} with step {step}")
    img = data[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if enc in ("bgr8", "bgra8"):
        img = img[..., [2, 1, 0]]
    elif channels == 4:
        img = img[..., :3]
    elif channels == 1:
        img = np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img)


# ---------------------------------------------------------------------------------------------
# camera calibration: CameraInfo intrinsics, extrinsics from the mapping or a TF topic


def camera_calibration(tm: TopicMapping, info: RawTopic, info_msgs: list, tf_msgs: list | None, notes: list[str]):
    """The ``RawEpisode.calibration`` entry of a camera from its CameraInfo messages (the first
    decodable one; a later different K is noted) and its extrinsics; None (noted) when the
    camera is uncalibrated (K all zero)."""
    short = _short_type(info.schema_name)
    if short != "sensor_msgs/CameraInfo":
        raise FieldMappingError(f"'camera_info' of {tm.topic} must be a sensor_msgs/msg/CameraInfo topic, got {short}")
    msgs = [m for m in info_msgs if m is not None]
    if not msgs:
        notes.append(f"{info.topic} (camera info of {tm.topic}): no decodable messages; no calibration")
        return None
    m = msgs[0]
    k = np.asarray(list(m.k), dtype=float)
    if k.size != 9 or not np.any(k):
        notes.append(f"{info.topic}: K is {'all zero' if k.size == 9 else f'{k.size} values'} (uncalibrated camera)")
        return None
    if any(not np.allclose(list(o.k), k) or (o.width, o.height) != (m.width, m.height) for o in msgs[1:]):
        notes.append(f"{info.topic}: the intrinsics change during the recording; the first message's are used")
    ext = tm.extrinsics
    pose, pose_source = None, None
    if ext is not None and ext.pose is not None:
        pose, pose_source = list(ext.pose), "mapping"
    elif ext is not None:
        camera_frame = ext.camera_frame or m.header.frame_id
        pose = _tf_lookup(ext, camera_frame, tf_msgs or [], notes)
        pose_source = f"tf:{ext.tf_topic}" if pose is not None else None
    try:
        return calibration_record(m.width, m.height, k.reshape(3, 3), pose, "camera_info", pose_source)
    except ValueError as exc:
        raise FieldMappingError(f"camera info {info.topic}: {exc}") from exc


def _tf_lookup(ext: CameraExtrinsics, camera_frame: str, tf_msgs: list, notes: list[str]) -> list[float] | None:
    """X_base_camera as [x y z qw qx qy qz], composed along the TF tree (either direction); None if unconnected."""
    from scipy.spatial.transform import Rotation

    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    for msg in tf_msgs:
        for tr in getattr(msg, "transforms", []) if msg is not None else []:
            t, r = tr.transform.translation, tr.transform.rotation
            X = np.eye(4)
            X[:3, :3] = Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix()
            X[:3, 3] = [t.x, t.y, t.z]
            parent, child = tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/")
            edges.setdefault(parent, []).append((child, X))
            edges.setdefault(child, []).append((parent, np.linalg.inv(X)))
    start, goal = ext.base_frame.lstrip("/"), camera_frame.lstrip("/")
    found, todo = {start: np.eye(4)}, [start]
    while todo and goal not in found:
        frame = todo.pop(0)
        for nxt, X in edges.get(frame, []):
            if nxt not in found:
                found[nxt] = found[frame] @ X
                todo.append(nxt)
    if goal not in found:
        notes.append(
            f"{ext.tf_topic}: no transform chain from '{start}' to '{goal}' "
            f"(frames present: {sorted(edges) or 'none'}); camera pose unknown"
        )
        return None
    X = found[goal]
    x, y, z, w = Rotation.from_matrix(X[:3, :3]).as_quat()
    return [*map(float, X[:3, 3]), float(w), float(x), float(y), float(z)]
