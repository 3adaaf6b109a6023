"""Reader for ROS 2 MCAP files (CDR, ``ros2msg`` schemas) through a YAML topic mapping.

ROS 2 bags carry no notion of "state" or "action": a mapping (``ros2_mapping``: YAML format,
validation, ``Ros2Mapping``) says which topic is which feature.

Without ``fields``, standard messages get defaults: ``JointState`` → ``position``;
``PoseStamped`` → ``pose.position.{x,y,z}``, ``pose.orientation.{w,x,y,z}``; ``TFMessage`` /
``TransformStamped`` → ``transform.translation.{x,y,z}``, ``transform.rotation.{w,x,y,z}``;
``std_msgs/String`` → ``data``. Poses are ``[x y z qw qx qy qz]`` as in the project's own
schema. ``sensor_msgs/Image`` frames are decoded to RGB arrays (``rgb8``); ``CompressedImage``
frames stay JPEG/PNG bytes (their magic bytes are checked, and fully decoded with
``verify_images=True``). A camera mapped with ``camera_info`` (and ``extrinsics``) gets a
``RawEpisode.calibration`` entry from its ``sensor_msgs/CameraInfo`` (``k``, width, height) and
its pose from the mapping or a TF topic.

Every file that opens gives one ``RawEpisode`` (keyed by the file stem) whose ``declared``
holds the per-topic message counts of the file's statistics record; decoder failures, CRC
errors and truncation become ``SourceProblem`` records naming the file, topic and schema.

A rosbag2 folder (``metadata.yaml`` + split files, one episode) is read by ``rosbag2.read_rosbag2``
with the scanning and decoding of this module.

``action_from: next_state`` in the mapping derives the action from the state (bags without a
command topic): action[t] = state[t+1] (the gripper's value at tick t+1 appended when a topic is
mapped to ``gripper``), convention ``joint_position``; the last tick has no next state and is
dropped (``declared["n_ticks"]`` says so too), noted in ``RawEpisode.problems``.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from assets.core.feature_keys import ACTION, OBS_IMAGES_PREFIX, OBS_STATE
from assets.core.files import sha256_file
from assets.core.timebase import median_period_ns, nearest_within
from assets.core.types import RawEpisode, ReadResult, SourceProblem, TimedArray
from assets.readers.ros2_mapping import (
    MappingError,
    Ros2Mapping,
    as_mapping,
)
from assets.readers.ros2_messages import (
    FieldMappingError,
    RawTopic,
    apply_topic,
    camera_calibration,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"


# ---------------------------------------------------------------------------------------------
# reading: scan the records, decode the kept messages, apply the mapping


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
    try:
        mp = as_mapping(mapping)
    except MappingError as exc:
        return with_problem(ReadResult(), path, exc.reason, f"{path}: {exc}")
    wanted = mp.wanted_topics()
    scans, bad = scan_files([path], wanted)
    if bad:
        return with_problem(ReadResult(), path, bad[0].reason, str(bad[0]))
    result = ReadResult()
    scan = scans[0][1]
    notes = scan_notes(scan)
    decoded = decode_topics(path, scan, wanted, result, notes, path.stem)
    sha = sha256_file(path)
    return build_episode(
        result, path, path.stem, sha, mp, scan.counts, scan.declared_counts, decoded, verify_images, notes
    )


def scan_files(files: list[Path], wanted: set[str]) -> tuple[list[tuple[Path, McapScan]], list[McapFileError]]:
    """The scans of one recording's files (one file, or a bag's split files in order), and the
    errors that keep them out: the cheap checks first, naming every missing or cut file at once."""
    scans: list[tuple[Path, McapScan]] = []
    bad = []
    for f in files:
        try:
            _check_file(f)
        except McapFileError as exc:
            bad.append(exc)
    for f in files if not bad else []:
        try:
            scans.append((f, _scan(f, wanted)))
        except McapFileError as exc:
            bad.append(exc)
            break
    return scans, bad


def build_episode(
    result: ReadResult,
    source: Path,
    key: str,
    sha256: str,
    mp: Ros2Mapping,
    counts: dict[str, int],
    declared: dict[str, int] | None,
    decoded: dict[str, tuple[RawTopic, list]],
    verify_images: bool,
    notes: list[str],
) -> ReadResult:
    """One recording's episode from its decoded topics (of one file, or merged from a bag's files)."""
    ep = RawEpisode(
        source=source,
        source_sha256=sha256,
        episode_key=key,
        robot=mp.robot,
        control_rate_hz=mp.control_rate_hz,
        instruction=mp.instruction or "",
        state=None,
        action=None,
        declared={"message_counts": declared if declared is not None else counts},
        action_convention=mp.action_convention,
        problems=notes,
    )
    _apply_mapping(ep, mp, counts, decoded, verify_images, result, notes)
    _apply_calibration(ep, mp, counts, decoded, notes)
    derived = _derive_action(ep, mp, notes)
    _declare_counts(ep, mp, declared, derived)
    result.episodes.append(ep)
    return result


def with_problem(result: ReadResult, path: Path, reason: str, detail: str, key: str | None = None) -> ReadResult:
    """``result`` with one more ``SourceProblem`` (for the file, or for its episode ``key``)."""
    result.problems.append(SourceProblem(path, key, reason, detail))
    return result


class McapFileError(ValueError):
    """The file cannot be read as an MCAP at all; ``reason`` is the ``SourceProblem`` reason."""

    def __init__(self, reason: str, message: str):
        self.reason = reason
        super().__init__(message)


def _check_file(path: Path) -> None:
    """Missing, empty, not an MCAP, or cut (no closing magic): raise ``McapFileError``."""
    if not path.is_file():
        raise McapFileError("missing_file", f"{path}: file not found")
    size = path.stat().st_size
    if size == 0:
        raise McapFileError("empty_file", f"{path}: empty file")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
        f.seek(max(0, size - len(MCAP_MAGIC)))
        tail = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise McapFileError("not_mcap", f"{path}: not an MCAP file (no MCAP magic at the start)")
    if tail != MCAP_MAGIC:
        raise McapFileError(
            "truncated_mcap", f"{path}: truncated MCAP (no closing magic: the file was cut at {size} bytes)"
        )


@dataclass
class McapScan:
    """The records of one file: schemas, channels, raw messages per channel, statistics."""

    schemas: dict = field(default_factory=dict)  # id -> mcap.records.Schema
    channels: dict = field(default_factory=dict)  # id -> mcap.records.Channel
    topics: dict[int, RawTopic] = field(default_factory=dict)  # channel id -> raw messages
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


def _scan(path: Path, wanted: set[str]) -> McapScan:
    """Read every record (CRCs checked); keep every message of a mapped topic, the first of the others."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Header, Message, Schema, Statistics
    from mcap.stream_reader import CRCValidationError, StreamReader

    scan = McapScan()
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
    except McapFileError:
        raise
    except CRCValidationError as exc:
        raise McapFileError("bad_crc", f"{path}: CRC check failed ({exc})") from exc
    except (McapError, EOFError, OSError, ValueError, KeyError, IndexError) as exc:
        raise McapFileError("corrupt_mcap", f"{path}: corrupt MCAP ({type(exc).__name__}: {exc})") from exc
    except Exception as exc:  # zstd / lz4 decompression errors come from their own libraries
        raise McapFileError("corrupt_mcap", f"{path}: corrupt MCAP ({type(exc).__name__}: {exc})") from exc
    return scan


def _keep_message(path: Path, scan: McapScan, rec, wanted: set[str]) -> None:
    ch = scan.channels.get(rec.channel_id)
    if ch is None:
        raise McapFileError(
            "corrupt_mcap", f"{path}: message on channel id {rec.channel_id} before (or without) its channel record"
        )
    tp = scan.topics.get(ch.id)
    if tp is None:
        sc = scan.schemas.get(ch.schema_id)
        tp = scan.topics[ch.id] = RawTopic(
            ch.topic, sc.name if sc else "", sc.encoding if sc else "", ch.message_encoding
        )
    tp.n += 1
    # Keep every message of a mapped topic; only the first of the others (to probe it).
    if ch.topic in wanted or tp.n == 1:
        tp.log_ns.append(int(rec.log_time))
        tp.data.append(bytes(rec.data))


def scan_notes(scan: McapScan) -> list[str]:
    """The episode's first notes: profile, topics with their schemas and counts, statistics mismatches."""
    notes: list[str] = []
    if scan.profile not in ("ros2", None):
        notes.append(f"MCAP profile is '{scan.profile}', not 'ros2'")
    counts, declared = scan.counts, scan.declared_counts
    summary = ", ".join(
        f"{ch.topic} ({channel_schema_name(scan, ch)}): {counts[ch.topic]}" for ch in scan.channels.values()
    )
    notes.append(f"topics: {summary or 'none'}")
    for t, n in (declared or {}).items():
        if counts.get(t, 0) != n:
            notes.append(f"statistics record declares {n} messages on {t}, the file holds {counts.get(t, 0)}")
    return notes


def channel_schema_name(scan: McapScan, ch) -> str:
    """The name of a channel's schema, or "no schema"."""
    return scan.schemas[ch.schema_id].name if ch.schema_id in scan.schemas else "no schema"


def decode_topics(
    path: Path, scan: McapScan, wanted: set[str], result: ReadResult, notes: list[str], key: str | None = None
) -> dict[str, tuple[RawTopic, list]]:
    """Decode every kept message: {mapped topic: (topic, messages with None for undecodable ones)}."""
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    decoded: dict[str, tuple[RawTopic, list]] = {}
    for cid, tp in scan.topics.items():
        ch = scan.channels[cid]
        where = f"{path}: topic {tp.topic} (schema {tp.schema_name or 'none'}, {tp.schema_encoding or 'no'} encoding)"
        dec = _decoder(factory, path, ch, scan.schemas.get(ch.schema_id), tp, where, wanted, result, notes, key)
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
                    key or path.stem,
                    "undecodable_message",
                    f"{where}: {len(bad)} of {len(tp.data)} messages do not decode "
                    f"(first at #{bad[0]}: {first_err}); they are dropped",
                )
            )
        if tp.topic in wanted:
            decoded[tp.topic] = (tp, msgs)
    return decoded


def _decoder(
    factory,
    path: Path,
    ch,
    sc,
    tp: RawTopic,
    where: str,
    wanted: set[str],
    result: ReadResult,
    notes: list[str],
    key: str | None = None,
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
                key or path.stem,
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
                    key or path.stem,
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
    counts: dict[str, int],
    decoded: dict[str, tuple[RawTopic, list]],
    verify_images: bool,
    result: ReadResult,
    notes: list[str],
) -> None:
    """Fill the episode's features from the mapped topics; a topic whose fields do not fit is a problem."""
    path, key = ep.source, ep.episode_key
    for tm in mp.topics:
        if tm.topic not in counts:
            notes.append(f"mapped topic {tm.topic} ({tm.feature}) is not in the file")
            continue
        if tm.topic not in decoded:
            continue  # reported as a SourceProblem while decoding
        tp, msgs = decoded[tm.topic]
        where = f"{path}: topic {tm.topic} (schema {tp.schema_name})"
        try:
            apply_topic(ep, tm, tp, msgs, verify_images, notes)
        except FieldMappingError as exc:
            result.problems.append(SourceProblem(path, key, exc.reason, f"{where}: {exc}"))
        except (AttributeError, KeyError, TypeError, ValueError, IndexError) as exc:  # a message unlike its type
            result.problems.append(
                SourceProblem(
                    path,
                    key,
                    "bad_field",
                    f"{where}: messages do not have the fields of a {tp.schema_name} ({type(exc).__name__}: {exc})",
                )
            )
    for feat in (OBS_STATE, ACTION):
        if not mp.for_feature(feat) and not (feat == ACTION and mp.action_from):
            hint = "" if mp.topics else "; no mapping given: pass --mapping FILE (docs/ingestion.md)"
            notes.append(f"no topic mapped to {feat}{hint}")


def _apply_calibration(
    ep: RawEpisode,
    mp: Ros2Mapping,
    counts: dict[str, int],
    decoded: dict[str, tuple[RawTopic, list]],
    notes: list[str],
) -> None:
    """Each camera mapped with ``camera_info``: intrinsics (and extrinsics) into ``ep.calibration``.
    A calibration that cannot be read is a note, not a problem: the episode stays usable."""
    for tm in mp.topics:
        if not tm.camera_info:
            continue
        if tm.camera_info not in counts:
            notes.append(f"camera info topic {tm.camera_info} (of {tm.topic}) is not in the file")
            continue
        if tm.camera_info not in decoded:
            continue  # reported as a SourceProblem while decoding
        tf_topic = tm.extrinsics.tf_topic if tm.extrinsics is not None else None
        if tf_topic and tf_topic not in counts:
            notes.append(f"TF topic {tf_topic} (extrinsics of {tm.topic}) is not in the file")
        tf_msgs = decoded[tf_topic][1] if tf_topic in decoded else []
        info, msgs = decoded[tm.camera_info]
        try:
            cal = camera_calibration(tm, info, msgs, tf_msgs, notes)
        except FieldMappingError as exc:
            notes.append(f"{tm.camera_info}: {exc}; no calibration for {tm.topic}")
            continue
        except (AttributeError, KeyError, TypeError, ValueError, IndexError) as exc:  # a message unlike its type
            notes.append(
                f"{tm.camera_info} (schema {info.schema_name}): messages do not have the fields of a CameraInfo / "
                f"TFMessage ({type(exc).__name__}: {exc}); no calibration for {tm.topic}"
            )
            continue
        if cal is not None:
            ep.calibration[tm.feature[len(OBS_IMAGES_PREFIX) :]] = cal


def _derive_action(ep: RawEpisode, mp: Ros2Mapping, notes: list[str]) -> bool:
    """``action_from: next_state``: action[t] = state[t+1] (plus the gripper at tick t+1 when mapped);
    the last tick, which has no next state, is dropped. True when the action was derived."""
    if mp.action_from != "next_state":
        return False
    st = ep.state
    if st is None or st.values.shape[0] < 2:
        n = 0 if st is None else st.values.shape[0]
        notes.append(f"action_from next_state: the state has {n} ticks, too few to derive an action from")
        return False
    values, names = st.values[1:], list(st.names) if st.names else None
    grip = ep.extras.get("gripper")
    with_gripper = ""
    if grip is not None and grip.values.size:
        tol = 0.5 * np.nanmax([median_period_ns(st.t_ns), median_period_ns(grip.t_ns), 0.0]) + 1e6
        idx = nearest_within(st.t_ns[1:], grip.t_ns, tol)
        g = np.where(idx >= 0, grip.values[np.clip(idx, 0, None), 0], np.nan)
        values = np.column_stack([values, g])
        names = names + ["gripper"] if names is not None else None
        with_gripper = " and the gripper's"
        if (idx < 0).any():
            notes.append(
                f"action_from next_state: no gripper value within {tol / 1e6:.1f} ms of {int((idx < 0).sum())} "
                f"ticks (NaN in the action)"
            )
    ep.action = TimedArray(st.t_ns[:-1].copy(), np.array(values, dtype=np.float64), names)
    ep.state = TimedArray(st.t_ns[:-1].copy(), st.values[:-1].copy(), st.names)
    ep.action_convention = "joint_position"
    notes.append(
        f"action derived from {OBS_STATE} (action_from: next_state): action[t] = the state{with_gripper} at tick "
        f"t+1; the last of {st.values.shape[0]} ticks has no next state and is dropped"
    )
    return True


def _declare_counts(
    ep: RawEpisode, mp: Ros2Mapping, declared_counts: dict[str, int] | None, derived: bool = False
) -> None:
    """Ticks and frames the statistics record declares for the state topic and the one camera (one
    tick fewer when the action is derived from the next state: the last tick is dropped)."""
    if declared_counts is None:
        return
    st = mp.for_feature(OBS_STATE)
    if st and st[0].topic in declared_counts:
        ep.declared["n_ticks"] = declared_counts[st[0].topic] - (1 if derived else 0)
    cams = [t for t in mp.topics if t.feature.startswith(OBS_IMAGES_PREFIX)]
    if len(cams) == 1 and cams[0].topic in declared_counts:
        ep.declared["n_frames"] = declared_counts[cams[0].topic]
