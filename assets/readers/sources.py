"""One entry for every source format: ``read_source(path) -> ReadResult``.

Detection, in order:

- a folder with ``meta/info.json``: a LeRobot dataset (``lerobot_local.read_lerobot``);
- a rosbag2 folder (``metadata.yaml`` listing the bag's split ``.mcap`` files, or only
  ``<folder>_<n>.mcap`` files): ONE episode through ``mapping`` (``rosbag2.read_rosbag2``);
- a file whose name contains ``.tfrecord``: an RLDS / TFDS shard (``rlds.read_rlds``);
- an MCAP file (``.mcap`` or MCAP magic): the project's own schema when the header profile is
  ``xembody`` (``own_mcap.read_recording``, converted here), else ROS 2 through ``mapping``
  (``ros2_mcap.read_ros2_mcap``);
- a folder of such files (an RLDS dataset folder, a folder of recordings or of rosbag2 bags):
  each file, and each rosbag2 bag folder as one source, in name order (``folder_sources``).

Every failure is a ``SourceProblem`` (file, reason kind, a message naming the file); no
exception escapes from inside a library. A failure that keeps a multi-episode RLDS shard's
episodes out is an ``rlds.ShardProblem`` naming their keys (counted from the TFRecord framing,
``rlds.shard_episode_keys``), so the ingest report counts every episode of the file.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from assets.core import mcap_schema as S
from assets.core.files import sha256_file
from assets.core.types import (
    CAMERA_CONVENTION,
    RawEpisode,
    ReadResult,
    SourceProblem,
    TimedArray,
    TimedImages,
    calibration_record,
)
from assets.readers.lerobot_local import is_lerobot_folder, read_lerobot
from assets.readers.own_mcap import Recording, RecordingError, read_recording
from assets.readers.rlds import ShardProblem, read_rlds, shard_episode_keys
from assets.readers.ros2_mapping import MappingError, Ros2Mapping, as_mapping
from assets.readers.ros2_mcap import MCAP_MAGIC, mcap_profile, read_ros2_mcap
from assets.readers.rosbag2 import is_rosbag2_folder, read_rosbag2

MCAP_SUFFIX = ".mcap"


def detect_format(path: str | Path) -> str | None:
    """'lerobot' | 'rosbag2' | 'rlds' | 'xembody_mcap' | 'ros2_mcap' | 'mcap' (other profile) | 'folder' | None."""
    path = Path(path)
    if path.is_dir():
        if is_lerobot_folder(path):
            return "lerobot"
        return "rosbag2" if is_rosbag2_folder(path) else "folder"
    if not path.is_file():
        return None
    if ".tfrecord" in path.name:
        return "rlds"
    try:
        with open(path, "rb") as f:
            magic = f.read(len(MCAP_MAGIC))
    except OSError:
        return None
    if magic == MCAP_MAGIC or path.suffix == MCAP_SUFFIX:
        profile = mcap_profile(path)
        if profile == S.PROFILE:
            return "xembody_mcap"
        return "ros2_mcap" if profile in ("ros2", None) else "mcap"
    return None


def read_source(
    path: str | Path,
    mapping: Ros2Mapping | dict | str | Path | None = None,
    control_rate_hz: float | None = None,
) -> ReadResult:
    """Read any supported source into ``RawEpisode`` records.

    Args:
        path: a file or a dataset folder.
        mapping: the ROS 2 topic mapping (``Ros2Mapping``, dict or YAML path); used for ROS 2
            MCAP files and rosbag2 folders only.
        control_rate_hz: the control rate of RLDS shards (which record none; their timestamps
            are synthesized from it); None: the reader's default for the dataset. Other formats
            carry their own rate (ROS 2: the mapping's).

    Returns:
        ``ReadResult``: episodes plus a ``SourceProblem`` for every file or episode that could
        not be read (missing, empty, unknown format, corrupt, ...).
    """
    path = Path(path)
    try:
        return _read(path, mapping, control_rate_hz)
    except Exception as exc:  # the last line of defence: report, never raise from deep inside a library
        return ReadResult(problems=[reader_failure(path, exc)])


def reader_failure(path: Path, exc: Exception) -> SourceProblem:
    """The ``reader_error`` problem of a reader that raised: for an RLDS shard, a ``ShardProblem``
    naming every record's episode (the file's episodes are all lost; None where the framing
    cannot be counted either)."""
    detail = f"{path}: reader failed ({type(exc).__name__}: {exc})"
    if path.is_file() and ".tfrecord" in path.name:  # detect_format's RLDS rule, without opening the file
        return ShardProblem(path, None, "reader_error", detail, shard_episode_keys(path))
    return SourceProblem(path, None, "reader_error", detail)


def _problem(path: Path, reason: str, detail: str) -> ReadResult:
    return ReadResult(problems=[SourceProblem(path, None, reason, detail)])


def _ros2_mapping(path: Path, mapping) -> Ros2Mapping | ReadResult:
    try:
        return as_mapping(mapping)
    except MappingError as exc:
        return _problem(path, exc.reason, f"{path}: {exc}")


def _read(path: Path, mapping, control_rate_hz: float | None = None) -> ReadResult:
    if not path.exists():
        return _problem(path, "missing_file", f"{path}: file not found")
    if path.is_dir():
        if is_lerobot_folder(path):
            return read_lerobot(path)
        if is_rosbag2_folder(path):
            mp = _ros2_mapping(path, mapping)
            return mp if isinstance(mp, ReadResult) else read_rosbag2(path, mp)
        return _read_folder(path, mapping, control_rate_hz)
    if path.stat().st_size == 0:
        return _problem(path, "empty_file", f"{path}: empty file")
    fmt = detect_format(path)
    if fmt == "rlds":
        # The keyword only when set, so a reader without it (or a stand-in) keeps working.
        return read_rlds(path, control_rate_hz=control_rate_hz) if control_rate_hz is not None else read_rlds(path)
    if fmt == "xembody_mcap":
        return read_own_mcap(path)
    if fmt == "ros2_mcap":
        mp = _ros2_mapping(path, mapping)
        return mp if isinstance(mp, ReadResult) else read_ros2_mcap(path, mp)
    if fmt == "mcap":
        return _problem(
            path,
            "unknown_format",
            f"{path}: MCAP with profile '{mcap_profile(path)}' (supported: '{S.PROFILE}', 'ros2')",
        )
    return _problem(
        path,
        "unknown_format",
        f"{path}: unknown format (not a LeRobot folder, an RLDS *.tfrecord* shard or an MCAP file)",
    )


def folder_sources(path: str | Path) -> list[Path]:
    """The sources inside a folder that is no dataset itself, in name order (recursively): every
    ``*.mcap`` and ``*.tfrecord*`` file, except that a rosbag2 bag folder is one source (its
    files are parts of one recording)."""
    return _folder_sources(Path(path), set())


def _folder_sources(path: Path, seen: set[Path]) -> list[Path]:
    seen.add(path.resolve())
    out: list[Path] = []
    for p in sorted(path.iterdir()):
        if p.is_dir():
            if is_rosbag2_folder(p):
                out.append(p)
            elif p.resolve() not in seen:  # a link back up the tree is not walked twice
                out.extend(_folder_sources(p, seen))
        elif p.is_file() and (".tfrecord" in p.name or p.suffix == MCAP_SUFFIX):
            out.append(p)
    return out


def _read_folder(path: Path, mapping, control_rate_hz: float | None = None) -> ReadResult:
    sources = folder_sources(path)
    if not sources:
        return _problem(
            path,
            "unknown_format",
            f"{path}: folder holds no LeRobot meta/info.json, rosbag2 metadata.yaml, *.tfrecord* or *.mcap files",
        )
    result = ReadResult()
    for f in sources:
        result.extend(read_source(f, mapping, control_rate_hz))
    note_duplicates(result.episodes)
    return result


def note_duplicates(episodes: list[RawEpisode]) -> None:
    """Add a note to every episode whose state and action equal an earlier one's (e.g. Bridge's
    train and val shards hold the same 25 episodes in another order). Nothing is dropped."""
    seen: dict[str, RawEpisode] = {}
    for ep in episodes:
        if ep.state is None or ep.action is None:
            continue
        h = hashlib.sha256()
        for arr in (ep.state.values, ep.action.values):
            h.update(str(arr.shape).encode())
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        key = h.hexdigest()
        first = seen.setdefault(key, ep)
        if first is not ep:
            ep.problems.append(
                f"same state and action as {first.source} [{first.episode_key}]: likely a duplicate episode"
            )


# ---------------------------------------------------------------------------------------------
# own schema -> RawEpisode


def _reason_for(exc: RecordingError, path: Path) -> str:
    """The error's own reason; a corrupt MCAP without its closing magic is a truncated one."""
    if exc.reason == "corrupt_mcap" and not _ends_with_magic(path):
        return "truncated_mcap"
    return exc.reason


def _ends_with_magic(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            f.seek(-len(MCAP_MAGIC), 2)
            return f.read() == MCAP_MAGIC
    except OSError:
        return True  # cannot tell: leave it corrupt


def read_own_mcap(path: str | Path) -> ReadResult:
    """Read one xembody MCAP (``own_mcap``) and convert it to a ``RawEpisode``."""
    path = Path(path)
    try:
        rec = read_recording(path)
    except RecordingError as exc:
        return _problem(path, _reason_for(exc, path), str(exc))
    except Exception as exc:  # last line of defence: anything own_mcap did not turn into a RecordingError
        return _problem(path, "corrupt_mcap", f"{path}: corrupt or truncated MCAP ({type(exc).__name__}: {exc})")
    try:
        return ReadResult(episodes=[recording_to_raw(rec)])
    except RecordingError as exc:
        return _problem(path, _reason_for(exc, path), str(exc))
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        return _problem(path, "bad_recording", f"{path}: cannot convert to an episode ({type(exc).__name__}: {exc})")


def recording_to_raw(rec: Recording) -> RawEpisode:
    """``own_mcap.Recording`` -> ``RawEpisode`` (state, action, camera and its calibration, ee_pose, gripper, labels)."""
    path = rec.path
    md = rec.episode
    notes: list[str] = []
    js = rec.stream(S.TOPIC_JOINT_STATE)
    names = (rec.embodiment or {}).get("joint_names")
    q = rec.array(S.TOPIC_JOINT_STATE, "position")
    state = TimedArray(js.log_time_ns.copy(), q, list(names) if names and len(names) == q.shape[1] else None)
    act = rec.stream(S.TOPIC_ACTION)
    action = TimedArray(act.log_time_ns.copy(), rec.array(S.TOPIC_ACTION, "action"))
    conventions = {m.get("convention") for m in act.messages}
    convention = md.get("action_convention")
    if len(conventions - {None}) > 1:
        notes.append(f"/action carries several conventions {sorted(conventions - {None})}")
    if convention and conventions - {None} and convention not in conventions:
        notes.append(f"metadata says action convention '{convention}', /action says {sorted(conventions - {None})}")
    convention = convention or next(iter(conventions - {None}), None)

    extras: dict[str, TimedArray] = {}
    grip = [m.get("gripper") for m in js.messages]
    extras["gripper"] = TimedArray(
        js.log_time_ns.copy(), np.array([[np.nan if g is None else g] for g in grip], dtype=float), ["gripper"]
    )
    if S.TOPIC_EE_POSE in rec.streams:
        ee = rec.stream(S.TOPIC_EE_POSE)
        pos = rec.array(S.TOPIC_EE_POSE, "position")
        quat = rec.array(S.TOPIC_EE_POSE, "quaternion_wxyz")
        extras["ee_pose"] = TimedArray(
            ee.log_time_ns.copy(), np.hstack([pos, quat]), ["x", "y", "z", "qw", "qx", "qy", "qz"]
        )
    else:
        notes.append(f"no {S.TOPIC_EE_POSE} topic")

    images: dict[str, TimedImages] = {}
    if S.TOPIC_CAMERA in rec.streams:
        cam = rec.stream(S.TOPIC_CAMERA)
        headers = [h for h, _ in cam.messages]
        frames = [jpeg for _, jpeg in cam.messages]
        cm = rec.channel_metadata.get(S.TOPIC_CAMERA, {})
        h = headers[0].get("height") if headers else cm.get("height")
        w = headers[0].get("width") if headers else cm.get("width")
        images["rgb"] = TimedImages(
            t_ns=cam.log_time_ns.copy(),
            frames=frames,
            encoding="jpeg",
            height=int(h) if h is not None else None,
            width=int(w) if w is not None else None,
            frame_indices=np.array([hd.get("frame_index", i) for i, hd in enumerate(headers)], dtype=np.int64),
        )
    else:
        notes.append(f"no {S.TOPIC_CAMERA} topic")
    calibration = {}
    if images:
        cal = _own_calibration(rec.calibration, notes)
        if cal is not None:
            calibration["rgb"] = cal

    declared = {}
    for k in ("n_ticks", "n_frames"):
        if k in md:
            declared[k] = int(md[k])
    rate = md.get("control_rate_hz")
    return RawEpisode(
        source=path,
        source_sha256=sha256_file(path),
        episode_key=md.get("episode_id", path.stem),
        robot=md.get("robot") or (rec.embodiment or {}).get("robot"),
        control_rate_hz=float(rate) if rate is not None else None,
        instruction=str(rec.instruction.get("text", "")),
        state=state,
        action=action,
        images=images,
        extras=extras,
        declared=declared,
        embodiment=rec.embodiment,
        labels=rec.labels,
        action_convention=convention,
        problems=notes,
        calibration=calibration,
    )


def _own_calibration(msg: dict, notes: list[str]) -> dict | None:
    """The ``/camera/calibration`` message as a ``RawEpisode.calibration`` entry (None and a note if malformed)."""
    if not isinstance(msg, dict):
        notes.append(f"{S.TOPIC_CALIBRATION}: message is not a JSON object; no calibration recorded")
        return None
    convention = msg.get("convention") or CAMERA_CONVENTION
    if convention != CAMERA_CONVENTION:
        notes.append(
            f"{S.TOPIC_CALIBRATION}: convention '{convention}' is not '{CAMERA_CONVENTION}' (kept as recorded)"
        )
    try:
        return calibration_record(
            msg["width"], msg["height"], msg["K"], msg.get("X_BC"), "recording", "recording", convention
        )
    except (KeyError, TypeError, ValueError) as exc:
        notes.append(f"{S.TOPIC_CALIBRATION}: calibration not usable ({type(exc).__name__}: {exc}); none recorded")
        return None
