"""Reader for RLDS / TFDS TFRecord episodes, without TensorFlow.

Each record of an RLDS shard (``tfrecord.iter_records``: framing and CRC32C) is one
``tf.train.Example`` (``tf_example.parse_example``) holding one episode, whose feature keys are
the flattened TFDS feature paths (``steps/observation/state`` holds ``n_steps * 7`` floats);
``features.json`` beside the file gives the per-step shapes. This module turns those features
into ``RawEpisode`` records: steps, state and action, instruction, cameras, extras; what the
files beside the shard say (shapes, the dataset, the control rate) is ``rlds_meta``'s.

RLDS has no timestamps: they are synthesized from the step index at the control rate, which
comes from the dataset or from the caller, never from an assumption:

1. a rate the dataset records: ``episode_metadata/<key>`` of the episode, else a top-level (or
   ``metadata``) ``<key>`` of ``dataset_info.json`` or TFDS's ``metadata.json`` beside the
   shard, ``<key>`` one of ``rlds_meta.RATE_KEYS`` (BridgeData V2 records none: its
   ``dataset_info.json``, ``features.json`` and ``episode_metadata`` were searched);
2. the caller's ``control_rate_hz`` (the user's ``--control-rate``);
3. else the file's episodes are not read: one ``ShardProblem`` (``no_control_rate``) names
   the file (and the episodes' keys) and says to pass ``--control-rate HZ``, with the published rate of a dataset in
   ``rlds_meta.KNOWN_DATASETS`` as a hint (``KNOWN_DATASETS`` still gives the robot and the
   action convention).

Every episode says where its rate came from in ``RawEpisode.problems``.

A problem that keeps several episodes of the shard out (``no_control_rate``, ``bad_metadata``)
is one ``ShardProblem`` naming their keys (``episode_keys``; the shard's records are counted
from the framing alone, ``tfrecord.count_records``), so the ingest report counts each of them
as an input and as quarantined; ``episode_keys`` is None where they cannot be counted.

A record whose payload CRC fails is one ``bad_crc`` problem and reading goes on at the next
record; damage to the framing itself (a bad length CRC, a cut) ends the file there, keeping
the episodes read before it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from assets.core.types import RawEpisode, ReadResult, SourceProblem, TimedArray, TimedImages
from assets.readers.rlds_meta import (
    MetadataError,
    ShardMeta,
    declared_shard_length,
    episode_rate,
    no_rate_detail,
    positive_rate,
    read_metadata,
    shard_meta,
)
from assets.readers.tf_example import ExampleError, FeatureValue, parse_example
from assets.readers.tfrecord import TFRecordError, count_records, iter_records

STEPS = "steps/"
STATE_KEY = "steps/observation/state"
ACTION_KEY = "steps/action"
INSTRUCTION_KEY = "steps/language_instruction"
IMAGE_PREFIX = "steps/observation/"
METADATA_PREFIX = "episode_metadata/"
STEP_COUNT_KEYS = ("steps/is_first", "steps/reward", "steps/discount", "steps/is_last")
EE_STATE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
BLANK_PTP = 2  # a camera whose decoded frames vary by at most this many grey levels is "blank"

ExampleDict = dict[str, FeatureValue]  # parse_example's result


@dataclass
class ShardProblem(SourceProblem):
    """A problem of a multi-episode file that keeps several of its episodes out, all of them
    (``bad_metadata``, a reader failure) or those it names (``no_control_rate``).

    ``episode_keys``: the keys of the episodes it keeps out (``episode_<record index>``); the
    ingest report counts each as an input and as quarantined. None: their number could not be
    told (the framing is damaged too, or the file cannot be read); the report counts the file as
    one input and says so.
    """

    episode_keys: tuple[str, ...] | None = None


def record_key(index: int) -> str:
    """The episode key of the shard's record ``index`` (0-based): ``episode_000003``."""
    return f"episode_{index:06d}"


def shard_episode_keys(path: str | Path) -> tuple[str, ...] | None:
    """The episode keys of every record of the shard, counted from the framing alone (no record is
    parsed; ``tfrecord.count_records``); None where the framing is damaged or the file unreadable."""
    try:
        n = count_records(path)
    except (TFRecordError, OSError):
        return None
    return tuple(record_key(i) for i in range(n))


# ---------------------------------------------------------------------------------------------
# one shard


def read_rlds(
    path: str | Path,
    control_rate_hz: float | None = None,
    robot: str | None = None,
    check_crc: bool = True,
    check_images: bool = True,
) -> ReadResult:
    """Read one RLDS TFRecord shard: one ``RawEpisode`` per ``tf.train.Example``.

    Args:
        path: the ``*.tfrecord-XXXXX-of-YYYYY`` file; ``features.json`` and ``dataset_info.json``
            are looked up beside it.
        control_rate_hz: the user's ``--control-rate``: used to synthesize timestamps when the
            dataset records no rate of its own (a recorded rate wins, and a different one given
            here is noted). With neither, the file's episodes are not read: one
            ``no_control_rate`` problem (a ``ShardProblem`` naming them) says so.
        robot: robot name to record; defaults to the dataset's known robot.
        check_crc: verify both CRC32Cs of every record.
        check_images: decode every frame (undecodable frames are dropped and reported; blank
            cameras are reported).

    Returns:
        ``ReadResult``. A record whose payload CRC fails is one ``bad_crc`` problem for that
        record and the records after it are read; a record that cannot be parsed is one
        problem for that record; damaged framing (bad length CRC, truncation) ends the file
        with one problem saying where, keeping the episodes before it.

    Raises:
        ValueError: ``control_rate_hz`` is not a positive number.
    """
    if control_rate_hz is not None and not positive_rate(control_rate_hz):
        raise ValueError(f"control_rate_hz must be a positive number, got {control_rate_hz!r}")
    path = Path(path)
    result = ReadResult()
    if not path.is_file():
        return _with_problem(result, path, "missing_file", f"{path}: file not found")
    if path.stat().st_size == 0:
        return _with_problem(result, path, "empty_file", f"{path}: empty file")
    try:
        features, info, extra = read_metadata(path)
        shard = shard_meta(path, features, info, extra, control_rate_hz, robot, check_images)
    except MetadataError as exc:
        result.problems.append(ShardProblem(path, None, "bad_metadata", str(exc), shard_episode_keys(path)))
        return result
    declared = declared_shard_length(info, path)
    progress = _Progress()
    try:
        _read_records(shard, check_crc, result, progress)
    except TFRecordError as exc:
        _with_problem(result, path, exc.reason, _framing_detail(exc, progress, declared))
    except OSError as exc:
        _with_problem(result, path, "unreadable_file", f"{path}: cannot read ({exc})")
    else:
        if declared is not None and declared != progress.records:
            _with_problem(
                result,
                path,
                "count_mismatch",
                f"{path}: dataset_info.json declares {declared} episodes "
                f"in this shard, the file holds {progress.records} records",
            )
    if progress.no_rate:
        detail = no_rate_detail(shard, len(progress.no_rate))
        result.problems.append(ShardProblem(path, None, "no_control_rate", detail, tuple(progress.no_rate)))
    return result


@dataclass
class _Progress:
    records: int = 0  # records framed (read or quarantined)
    no_rate: list[str] = field(default_factory=list)  # keys of the episodes not read for want of a control rate


def _framing_detail(exc: TFRecordError, progress: _Progress, declared: int | None) -> str:
    """The framing error, where it leaves the file and what was read before it."""
    where = f"record {exc.index}" if exc.index is not None else "a record"
    of = f" of the {declared} dataset_info.json declares for this shard" if declared is not None else ""
    return f"{exc} ({where}); the file cannot be read past it: the {progress.records} record(s) before it{of} were read"


def _with_problem(result: ReadResult, path: Path, reason: str, detail: str, key: str | None = None) -> ReadResult:
    result.problems.append(SourceProblem(path, key, reason, detail))
    return result


def _read_records(shard: ShardMeta, check_crc: bool, result: ReadResult, progress: _Progress) -> None:
    """One episode (or one problem) per record, a record with a bad payload CRC included;
    framing errors raise ``TFRecordError`` (``progress`` says how far it got)."""
    path = shard.path
    for rec in iter_records(path, check_crc=check_crc):
        progress.records += 1
        index, offset = rec.index, rec.offset
        key = record_key(index)
        if rec.error is not None:
            _with_problem(
                result,
                path,
                rec.error.reason,
                f"{path}: record {index} at byte {offset}: {rec.error.problem}; record skipped, "
                f"reading resumed at the next record (byte {rec.end})",
                key,
            )
            continue
        try:
            ex = parse_example(rec.payload, path)
        except ExampleError as exc:
            _with_problem(result, path, exc.reason, f"{path}: record {index} at byte {offset}: {exc.problem}", key)
            continue
        ep = _episode(shard, key, ex)
        if ep is None:
            progress.no_rate.append(key)
        elif isinstance(ep, SourceProblem):
            result.problems.append(ep)
        else:
            result.episodes.append(ep)


# ---------------------------------------------------------------------------------------------
# one episode


class _ShapeError(ValueError):
    pass


def _episode(shard: ShardMeta, key: str, ex: ExampleDict) -> RawEpisode | SourceProblem | None:
    """The record's episode, or the problem that keeps it out; None: no control rate for it."""
    path, src = shard.path, f"{shard.path} [{key}]"
    notes = list(shard.notes)
    meta = {k[len(METADATA_PREFIX) :]: v for k, v in ex.items() if k.startswith(METADATA_PREFIX)}
    rate = episode_rate(shard, meta, notes)
    if rate is None:
        return None
    if STATE_KEY not in ex and ACTION_KEY not in ex:
        return SourceProblem(path, key, "missing_modality", f"{src}: no {STATE_KEY} or {ACTION_KEY} feature")
    n_steps = _n_steps(ex)
    if n_steps is None:
        return SourceProblem(path, key, "bad_shape", f"{src}: cannot tell the number of steps")
    t_ns = np.arange(n_steps, dtype=np.int64) * int(round(1e9 / rate))
    try:
        state = _step_tensor(ex, STATE_KEY, t_ns, shard.shapes, notes, src)
        action = _step_tensor(ex, ACTION_KEY, t_ns, shard.shapes, notes, src)
    except _ShapeError as exc:
        return SourceProblem(path, key, "bad_shape", str(exc))
    _name_state(state, notes)
    instruction = _instruction(ex, notes)
    images = _cameras(ex, t_ns, shard, meta, notes, src)
    extras = _extras(ex, t_ns, shard.shapes, notes)
    known = shard.known
    if known and known.action_note and action is not None:
        notes.append(known.action_note)
    return RawEpisode(
        source=path,
        source_sha256=shard.sha256,
        episode_key=key,
        robot=shard.robot,
        control_rate_hz=rate,
        instruction=instruction,
        state=state,
        action=action,
        images=images,
        extras=extras,
        declared=_declared(meta, n_steps),
        embodiment=None,
        labels=None,
        action_convention=known.action_convention if (known and action is not None) else None,
        problems=notes,
    )


def _n_steps(ex: ExampleDict) -> int | None:
    for k in STEP_COUNT_KEYS:
        if k in ex and not isinstance(ex[k], list):
            return int(np.asarray(ex[k]).size)
    if INSTRUCTION_KEY in ex:
        return len(ex[INSTRUCTION_KEY])
    for k, v in ex.items():
        if k.startswith(IMAGE_PREFIX) and isinstance(v, list):
            return len(v)
    return None


def _per_step(values: np.ndarray, n_steps: int, shape: list[int] | None) -> np.ndarray:
    width = int(np.prod(shape)) if shape else (values.size // n_steps if n_steps else 0)
    if n_steps == 0 or width == 0 or values.size != n_steps * width:
        raise ValueError(f"{values.size} values do not split into {n_steps} steps of {width}")
    return values.reshape(n_steps, width).astype(np.float64)


def _step_tensor(
    ex: ExampleDict, k: str, t_ns: np.ndarray, shapes: dict, notes: list[str], src: str
) -> TimedArray | None:
    """A per-step tensor feature as a ``TimedArray`` (None, noted, when the feature is absent)."""
    if k not in ex:
        notes.append(f"feature {k} missing")
        return None
    try:
        return TimedArray(t_ns.copy(), _per_step(np.asarray(ex[k]), t_ns.size, shapes.get(k, {}).get("shape")))
    except ValueError as exc:
        raise _ShapeError(f"{src}: feature {k}: {exc}") from exc


def _name_state(state: TimedArray | None, notes: list[str]) -> None:
    # BridgeData V2's features.json describes a joint-space state, but the 7 values are the
    # end-effector pose (x, y, z, roll, pitch, yaw) and the gripper; we say which we assume.
    if state is None:
        return
    state.names = list(EE_STATE_NAMES) if state.values.shape[1] == 7 else None
    if state.values.shape[1] == 7:
        notes.append(
            "state taken as 7-D end-effector state (xyz, rpy, gripper), not joint angles as features.json says"
        )


def _instruction(ex: ExampleDict, notes: list[str]) -> str:
    if INSTRUCTION_KEY not in ex:
        notes.append(f"no {INSTRUCTION_KEY} feature")
        return ""
    texts = [b.decode("utf-8", errors="replace") for b in ex[INSTRUCTION_KEY]]
    if len(set(texts)) > 1:
        notes.append(f"language_instruction varies within the episode ({len(set(texts))} distinct); the first is used")
    return texts[0] if texts else ""


def _extras(ex: ExampleDict, t_ns: np.ndarray, shapes: dict, notes: list[str]) -> dict[str, TimedArray]:
    """Every other per-step numeric feature (reward, is_first, ...), keyed by its path under steps/."""
    extras: dict[str, TimedArray] = {}
    for k, v in ex.items():
        if not k.startswith(STEPS) or k in (STATE_KEY, ACTION_KEY) or isinstance(v, list):
            continue
        spec = shapes.get(k, {})
        if spec.get("kind") in ("image", "text"):
            continue
        leaf = k[len(STEPS) :].replace("/", ".")
        if leaf == "language_embedding":
            continue  # a 512-D sentence embedding per step; not a signal to sync
        try:
            extras[leaf] = TimedArray(t_ns.copy(), _per_step(np.asarray(v), t_ns.size, spec.get("shape")))
        except ValueError as exc:
            notes.append(f"feature {k} skipped: {exc}")
    for flag in ("is_last", "is_terminal"):
        if flag in extras and not extras[flag].values.any():
            notes.append(f"{flag} is never set in this episode")
    if "reward" in extras and not extras["reward"].values.any():
        notes.append("reward is 0 at every step: no success label in the source")
    return extras


def _declared(meta: dict[str, FeatureValue], n_steps: int) -> dict:
    declared: dict = {"n_ticks": n_steps}
    if "episode_id" in meta and np.size(meta["episode_id"]):
        declared["episode_id"] = int(np.asarray(meta["episode_id"]).ravel()[0])
    file_path = meta.get("file_path")
    if isinstance(file_path, list) and file_path:
        declared["original_file"] = file_path[0].decode("utf-8", errors="replace")
    return declared


# ---------------------------------------------------------------------------------------------
# cameras


def _is_camera(k: str, shapes: dict) -> bool:
    kind = shapes.get(k, {}).get("kind")
    return k.startswith(IMAGE_PREFIX) and (kind == "image" or (kind is None and k.split("/")[-1].startswith("image")))


def _cameras(
    ex: ExampleDict, t_ns: np.ndarray, shard: ShardMeta, meta: dict, notes: list[str], src: str
) -> dict[str, TimedImages]:
    images: dict[str, TimedImages] = {}
    for k in sorted(ex):
        if not _is_camera(k, shard.shapes):
            continue
        cam = k[len(IMAGE_PREFIX) :].replace("/", ".")
        frames = list(ex[k])
        images[cam] = _camera(cam, frames, t_ns, shard.shapes.get(k, {}), meta, notes, shard.check_images)
    return images


def _decode_image(data: bytes) -> np.ndarray:
    from assets.core.image_codec import decode_rgb

    return decode_rgb(data)


def _check_frames(cam: str, frames: list, notes: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
    """Decode every frame: (mask of decodable frames, first decoded frame); notes undecodable and blank."""
    keep = np.ones(len(frames), dtype=bool)
    lo, hi, first = 255, 0, None
    for i, fr in enumerate(frames):
        try:
            arr = _decode_image(fr)
        except Exception as exc:  # PIL raises several types for corrupt data
            keep[i] = False
            notes.append(f"{cam}: frame {i} undecodable ({type(exc).__name__}: {exc}); dropped")
            continue
        first = arr if first is None else first
        lo, hi = min(lo, int(arr.min())), max(hi, int(arr.max()))
    if first is not None and hi - lo <= BLANK_PTP:
        notes.append(f"camera {cam} is blank: every frame is a constant image (value {lo}..{hi}); kept")
    return keep, first


def _camera(
    cam: str, frames: list, t_ns: np.ndarray, spec: dict, meta: dict, notes: list[str], check_images: bool
) -> TimedImages:
    fmt = str(spec.get("encoding", "")).lower() or None
    shape = spec.get("shape") or [None, None]
    flag = meta.get(f"has_{cam}")
    if flag is not None and np.size(flag) and not int(np.asarray(flag).ravel()[0]) and frames:
        notes.append(f"episode_metadata/has_{cam} says 0 but {len(frames)} {cam} frames are present (kept)")
    keep, first = _check_frames(cam, frames, notes) if check_images else (np.ones(len(frames), dtype=bool), None)
    if len(frames) != len(t_ns):
        notes.append(f"{cam} has {len(frames)} frames for {len(t_ns)} steps")
    n = min(len(frames), len(t_ns))
    idx = np.where(keep[:n])[0]
    enc = "jpeg" if fmt in ("jpeg", "jpg") else ("png" if fmt == "png" else (fmt or "jpeg"))
    height, width = (int(first.shape[0]), int(first.shape[1])) if first is not None else (shape[0], shape[1])
    return TimedImages(
        t_ns=t_ns[idx].copy(),
        frames=[bytes(frames[i]) for i in idx],
        encoding=enc,
        height=height,
        width=width,
        frame_indices=idx.astype(np.int64),
    )
