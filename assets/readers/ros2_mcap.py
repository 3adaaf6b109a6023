"""Reader for ROS 2 MCAP files (CDR, ``ros2msg`` schemas) through a YAML topic mapping.

ROS 2 bags carry no notion of "state" or "action": a mapping (``ros2_mapping``: YAML format,
validation, ``Ros2Mapping``) says which topic is which feature.

Without ``fields``, standard messages get defaults: ``JointState`` → ``position``;
``PoseStamped`` → ``pose.position.{x,y,z}``, ``pose.orientation.{w,x,y,z}``; ``TFMessage`` /
``TransformStamped`` → ``transform.translation.{x,y,z}``, ``transform.rotation.{w,x,y,z}``;
``std_msgs/String`` → ``data``. Poses are ``[x y z qw qx qy qz]`` as in the project's own
schema. ``sensor_msgs/Image`` frames are decoded to RGB arrays (``rgb8``); ``CompressedImage``
frames stay JPEG/PNG bytes (their magic bytes are checked, and fully decoded with
``verify_images=True``).

Every file that opens gives one ``RawEpisode`` (keyed by the file stem) whose ``declared``
holds the per-topic message counts of the file's statistics record; decoder failures, CRC
errors and truncation become ``SourceProblem`` records naming the file, topic and schema.
"""

from __future__ import annotations

import contextlib
import io
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from assets.core.feature_keys import ACTION, OBS_IMAGES_PREFIX, OBS_STATE
from assets.core.files import sha256_file
from assets.core.types import RawEpisode, ReadResult, SourceProblem, TimedArray, TimedImages
from assets.readers.ros2_mapping import (  # noqa: F401  (load_mapping: tests/pipelines/test_compare.py imports it from here)
    MappingError,
    Ros2Mapping,
    TopicMapping,
    as_mapping,
    load_mapping,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"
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


# ---------------------------------------------------------------------------------------------
# field access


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


# ---------------------------------------------------------------------------------------------
# reading: scan the records, decode the kept messages, apply the mapping


@dataclass
class _Topic:
    """Messages of one channel, raw until decoded."""

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    log_ns: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)
    n: int = 0


def mcap_profile(path: str | Path) -> str | None:
    """The MCAP header's profile ('ros2', 'xembody', ...), or None when the file is no MCAP."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return None
            f.seek(0)
            return make_reader(f).get_header().profile
    except Exception:  # a header too broken to parse: the caller reports the file
        return None


def read_ros2_mcap(
    path: str | Path,
    mapping: Ros2Mapping | dict | str | Path | None = None,
    verify_images: bool = False,
) -> ReadResult:
    """Read one ROS 2 MCAP file into a ``RawEpisode`` through a topic mapping.

    Args:
        path: the ``.mcap`` file.
        mapping: a ``Ros2Mapping``, a mapping dict, or a YAML path (``load_mapping``); ``None``
            maps nothing (the file is opened, validated and its topics counted).
        verify_images: fully decode every ``CompressedImage`` (default: check magic bytes).

    Returns:
        ``ReadResult`` with one episode per file that opens; CRC errors, truncation and
        undecodable schemas become ``SourceProblem`` records.
    """
    path = Path(path)
    result = ReadResult()
    try:
        mp = as_mapping(mapping)
        _check_file(path)
        scan = _scan(path, {t.topic for t in mp.topics})
    except MappingError as exc:
        return _with_problem(result, path, exc.reason, f"{path}: {exc}")
    except _FileError as exc:
        return _with_problem(result, path, exc.reason, str(exc))
    notes = _scan_notes(scan)
    decoded = _decode_topics(path, scan, {t.topic for t in mp.topics}, result, notes)
    ep = RawEpisode(
        source=path,
        source_sha256=sha256_file(path),
        episode_key=path.stem,
        robot=mp.robot,
        control_rate_hz=mp.control_rate_hz,
        instruction=mp.instruction or "",
        state=None,
        action=None,
        declared={"message_counts": scan.declared_counts if scan.declared_counts is not None else scan.counts},
        action_convention=mp.action_convention,
        problems=notes,
    )
    _apply_mapping(ep, mp, scan, decoded, verify_images, result, notes)
    _declare_counts(ep, mp, scan.declared_counts)
    result.episodes.append(ep)
    return result


def _with_problem(result: ReadResult, path: Path, reason: str, detail: str) -> ReadResult:
    result.problems.append(SourceProblem(path, None, reason, detail))
    return result


class _FileError(ValueError):
    """The file cannot be read as an MCAP at all; ``reason`` is the ``SourceProblem`` reason."""

    def __init__(self, reason: str, message: str):
        self.reason = reason
        super().__init__(message)


def _check_file(path: Path) -> None:
    """Missing, empty, not an MCAP, or cut (no closing magic): raise ``_FileError``."""
    if not path.is_file():
        raise _FileError("missing_file", f"{path}: file not found")
    size = path.stat().st_size
    if size == 0:
        raise _FileError("empty_file", f"{path}: empty file")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        f.seek(max(0, size - len(MCAP_MAGIC)))
        tail = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise _FileError("not_mcap", f"{path}: not an MCAP file (no MCAP magic at the start)")
    if tail != MCAP_MAGIC:
        raise _FileError(
            "truncated_mcap", f"{path}: truncated MCAP (no closing magic: the file was cut at {size} bytes)"
        )


@dataclass
class _Scan:
    """The records of one file: schemas, channels, raw messages per channel, statistics."""

    schemas: dict = field(default_factory=dict)  # id -> mcap.records.Schema
    channels: dict = field(default_factory=dict)  # id -> mcap.records.Channel
    topics: dict[int, _Topic] = field(default_factory=dict)  # channel id -> raw messages
    stats: object | None = None  # mcap.records.Statistics
    profile: str | None = None

    @property
    def counts(self) -> dict[str, int]:
        """Messages per topic in the file."""
        counts: dict[str, int] = {}
        for cid, ch in sorted(self.channels.items()):
            counts[ch.topic] = counts.get(ch.topic, 0) + (self.topics[cid].n if cid in self.topics else 0)
        return counts

    @property
    def declared_counts(self) -> dict[str, int] | None:
        """Messages per topic that the statistics record declares (None without one)."""
        if self.stats is None:
            return None
        return {
            self.channels[c].topic: int(n) for c, n in self.stats.channel_message_counts.items() if c in self.channels
        }


def _scan(path: Path, wanted: set[str]) -> _Scan:
    """Read every record (CRCs checked); keep every message of a mapped topic, the first of the others."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Header, Message, Schema, Statistics
    from mcap.stream_reader import CRCValidationError, StreamReader

    scan = _Scan()
    try:
        with open(path, "rb") as f:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    scan.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    scan.channels[rec.id] = rec
                elif isinstance(rec, Message):
                    _keep_message(path, scan, rec, wanted)
                elif isinstance(rec, Statistics):
                    scan.stats = rec
                elif isinstance(rec, Header):
                    scan.profile = rec.profile
    except _FileError:
        raise
    except CRCValidationError as exc:
        raise _FileError("bad_crc", f"{path}: CRC check failed ({exc})") from exc
    except (McapError, EOFError, OSError, ValueError, KeyError, IndexError) as exc:
        raise _FileError("corrupt_mcap", f"{path}: corrupt MCAP ({type(exc).__name__}: {exc})") from exc
    except Exception as exc:  # zstd / lz4 decompression errors come from their own libraries
        raise _FileError("corrupt_mcap", f"{path}: corrupt MCAP ({type(exc).__name__}: {exc})") from exc
    return scan


def _keep_message(path: Path, scan: _Scan, rec, wanted: set[str]) -> None:
    ch = scan.channels.get(rec.channel_id)
    if ch is None:
        raise _FileError(
            "corrupt_mcap", f"{path}: message on channel id {rec.channel_id} before (or without) its channel record"
        )
    tp = scan.topics.get(ch.id)
    if tp is None:
        sc = scan.schemas.get(ch.schema_id)
        tp = scan.topics[ch.id] = _Topic(
            ch.topic, sc.name if sc else "", sc.encoding if sc else "", ch.message_encoding
        )
    tp.n += 1
    # Keep every message of a mapped topic; only the first of the others (to probe it).
    if ch.topic in wanted or tp.n == 1:
        tp.log_ns.append(int(rec.log_time))
        tp.data.append(bytes(rec.data))


def _scan_notes(scan: _Scan) -> list[str]:
    """The episode's first notes: profile, topics with their schemas and counts, statistics mismatches."""
    notes: list[str] = []
    if scan.profile not in ("ros2", None):
        notes.append(f"MCAP profile is '{scan.profile}', not 'ros2'")
    counts, declared = scan.counts, scan.declared_counts
    summary = ", ".join(
        f"{ch.topic} ({scan.schemas[ch.schema_id].name if ch.schema_id in scan.schemas else 'no schema'}): "
        f"{counts[ch.topic]}"
        for ch in scan.channels.values()
    )
    notes.append(f"topics: {summary or 'none'}")
    for t, n in (declared or {}).items():
        if counts.get(t, 0) != n:
            notes.append(f"statistics record declares {n} messages on {t}, the file holds {counts.get(t, 0)}")
    return notes


def _decode_topics(
    path: Path, scan: _Scan, wanted: set[str], result: ReadResult, notes: list[str]
) -> dict[str, tuple[_Topic, list]]:
    """Decode every kept message: {mapped topic: (topic, messages with None for undecodable ones)}."""
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    decoded: dict[str, tuple[_Topic, list]] = {}
    for cid, tp in scan.topics.items():
        ch = scan.channels[cid]
        where = f"{path}: topic {tp.topic} (schema {tp.schema_name or 'none'}, {tp.schema_encoding or 'no'} encoding)"
        dec = _decoder(factory, path, ch, scan.schemas.get(ch.schema_id), tp, where, wanted, result, notes)
        if dec is None:
            continue
        msgs, bad, first_err = [], [], None
        for i, data in enumerate(tp.data):
            try:
                msgs.append(dec(data))
            except Exception as exc:  # CDR reader raises struct / index / unicode errors on bad bytes
                msgs.append(None)
                bad.append(i)
                first_err = first_err or f"{type(exc).__name__}: {exc}"
        if bad:
            result.problems.append(
                SourceProblem(
                    path,
                    path.stem,
                    "undecodable_message",
                    f"{where}: {len(bad)} of {len(tp.data)} messages do not decode "
                    f"(first at #{bad[0]}: {first_err}); they are dropped",
                )
            )
        if tp.topic in wanted:
            decoded[tp.topic] = (tp, msgs)
    return decoded


def _decoder(
    factory, path: Path, ch, sc, tp: _Topic, where: str, wanted: set[str], result: ReadResult, notes: list[str]
):
    """The channel's CDR decoder, or None (a rejected schema or a non-CDR encoding is reported)."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            dec = factory.decoder_for(ch.message_encoding, sc)
    except Exception as exc:  # the vendored rosidl parser raises its own exception types
        said = err.getvalue().strip().replace("\n", " ")
        result.problems.append(
            SourceProblem(
                path,
                path.stem,
                "undecodable_schema",
                f"{where}: the ROS 2 decoder rejects the schema "
                f"({type(exc).__name__}: {exc}{'; ' + said if said else ''}); "
                f"its {tp.n} messages are not read",
            )
        )
        return None
    if dec is None:
        if tp.topic in wanted:
            result.problems.append(
                SourceProblem(
                    path,
                    path.stem,
                    "undecodable_schema",
                    f"{where}: no ROS 2 decoder for message encoding "
                    f"'{ch.message_encoding}'; its {tp.n} messages are not read",
                )
            )
        else:
            notes.append(f"topic {tp.topic}: message encoding '{ch.message_encoding}' is not CDR (not decoded)")
    return dec


def _apply_mapping(
    ep: RawEpisode,
    mp: Ros2Mapping,
    scan: _Scan,
    decoded: dict[str, tuple[_Topic, list]],
    verify_images: bool,
    result: ReadResult,
    notes: list[str],
) -> None:
    """Fill the episode's features from the mapped topics; a topic whose fields do not fit is a problem."""
    path, counts = ep.source, scan.counts
    for tm in mp.topics:
        if tm.topic not in counts:
            notes.append(f"mapped topic {tm.topic} ({tm.feature}) is not in the file")
            continue
        if tm.topic not in decoded:
            continue  # reported as a SourceProblem while decoding
        tp, msgs = decoded[tm.topic]
        where = f"{path}: topic {tm.topic} (schema {tp.schema_name})"
        try:
            _apply(ep, tm, tp, msgs, verify_images, notes)
        except _MapError as exc:
            result.problems.append(SourceProblem(path, path.stem, exc.reason, f"{where}: {exc}"))
        except (AttributeError, KeyError, TypeError, ValueError, IndexError) as exc:  # a message unlike its type
            result.problems.append(
                SourceProblem(
                    path,
                    path.stem,
                    "bad_field",
                    f"{where}: messages do not have the fields of a {tp.schema_name} ({type(exc).__name__}: {exc})",
                )
            )
    for feat in (OBS_STATE, ACTION):
        if not mp.for_feature(feat):
            notes.append(f"no topic mapped to {feat}")


def _declare_counts(ep: RawEpisode, mp: Ros2Mapping, declared_counts: dict[str, int] | None) -> None:
    """Ticks and frames the statistics record declares for the state topic and the one camera."""
    if declared_counts is None:
        return
    st = mp.for_feature(OBS_STATE)
    if st and st[0].topic in declared_counts:
        ep.declared["n_ticks"] = declared_counts[st[0].topic]
    cams = [t for t in mp.topics if t.feature.startswith(OBS_IMAGES_PREFIX)]
    if len(cams) == 1 and cams[0].topic in declared_counts:
        ep.declared["n_frames"] = declared_counts[cams[0].topic]


class _MapError(ValueError):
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
    raise _MapError(f"no default fields for {short}; give 'fields' in the mapping")


def _apply(ep: RawEpisode, tm: TopicMapping, tp: _Topic, msgs: list, verify_images: bool, notes: list[str]) -> None:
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
                raise _MapError(f"field '{fp}' not found ({type(exc).__name__}: {exc})") from exc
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
        raise _MapError("a tf2_msgs/msg/TFMessage topic needs 'child_frame' in the mapping")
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
                raise _MapError(f"field '{fp}' not found in the message ({type(exc).__name__}: {exc})") from exc
            except (TypeError, ValueError) as exc:
                raise _MapError(f"field '{fp}' is not numeric ({exc})") from exc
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


_MAGIC = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}


def _compressed_encoding(fmt: str, data: bytes) -> str | None:
    for enc, magic in _MAGIC.items():
        if data[: len(magic)] == magic:
            return enc
    f = fmt.lower()
    return "png" if "png" in f else ("jpeg" if ("jpeg" in f or "jpg" in f) else None)


def _images(tm: TopicMapping, short: str, pairs: list, verify: bool, notes: list[str]) -> TimedImages | None:
    from PIL import Image

    if short not in ("sensor_msgs/CompressedImage", "sensor_msgs/Image"):
        raise _MapError(f"camera features need sensor_msgs/msg/Image or CompressedImage, got {short}")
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
