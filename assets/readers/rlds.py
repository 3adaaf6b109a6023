"""Reader for RLDS / TFDS TFRecord episodes, without TensorFlow.

Each record of an RLDS shard (``tfrecord.iter_tfrecord``: framing and CRC32C) is one
``tf.train.Example`` (``tf_example.parse_example``) holding one episode, whose feature keys are
the flattened TFDS feature paths (``steps/observation/state`` holds ``n_steps * 7`` floats);
``features.json`` beside the file gives the per-step shapes. This module turns those features
into ``RawEpisode`` records: steps, state and action, instruction, cameras, extras.

RLDS has no timestamps: they are synthesized from the step index at the dataset's control
rate (``KNOWN_DATASETS``; BridgeData V2 is recorded at 5 Hz), and every episode says so in
``RawEpisode.problems``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from assets.core.files import sha256_file
from assets.core.types import RawEpisode, ReadResult, SourceProblem, TimedArray, TimedImages
from assets.readers.tf_example import ExampleError, FeatureValue, parse_example
from assets.readers.tfrecord import TFRecordError, iter_tfrecord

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


@dataclass(frozen=True)
class DatasetDefaults:
    """What the files of a known dataset do not carry themselves."""

    robot: str
    control_rate_hz: float
    note: str
    action_convention: str | None = None
    action_note: str | None = None


# Control rates are not stored in RLDS; these are the datasets' published values.
KNOWN_DATASETS: dict[str, DatasetDefaults] = {
    "bridge_dataset": DatasetDefaults(
        robot="widowx_250",
        control_rate_hz=5.0,
        note="BridgeData V2 (WidowX 250) is recorded at 5 Hz (Walke et al. 2023; Open X-Embodiment table)",
        action_convention="ee_delta",
        action_note="action taken as end-effector delta (dx, dy, dz, droll, dpitch, dyaw, gripper): the rotation "
        "part is a roll-pitch-yaw delta, not a rotation vector",
    ),
}


# ---------------------------------------------------------------------------------------------
# features.json: per-step shapes of the flattened keys


def step_shapes(features_json: dict) -> dict[str, dict]:
    """{flattened key: {"shape": [...], "kind": "tensor" | "image" | "text" | "scalar", "dtype": ...}}."""
    out: dict[str, dict] = {}

    def walk(node: dict, prefix: str) -> None:
        if "featuresDict" in node:
            for k, v in node["featuresDict"]["features"].items():
                walk(v, f"{prefix}{k}/")
        elif "sequence" in node:
            walk(node["sequence"]["feature"], prefix)
        else:
            out[prefix.rstrip("/")] = _leaf_shape(node)

    walk(features_json, "")
    return out


def _leaf_shape(node: dict) -> dict:
    if "image" in node:
        dims = [int(d) for d in node["image"]["shape"]["dimensions"]]
        return {
            "kind": "image",
            "shape": dims,
            "dtype": node["image"].get("dtype"),
            "encoding": node["image"].get("encodingFormat", "png"),
        }
    if "tensor" in node:
        dims = [int(d) for d in node["tensor"].get("shape", {}).get("dimensions", [])]
        return {"kind": "tensor" if dims else "scalar", "shape": dims, "dtype": node["tensor"].get("dtype")}
    if node.get("pythonClassName", "").endswith("Text") or "text" in node:
        return {"kind": "text", "shape": [], "dtype": "string"}
    return {"kind": "unknown", "shape": [], "dtype": None}


# ---------------------------------------------------------------------------------------------
# one shard


@dataclass(frozen=True)
class _Shard:
    """What every episode of one file shares."""

    path: Path
    sha256: str
    shapes: dict[str, dict]
    rate: float | None
    period_ns: int
    robot: str | None
    known: DatasetDefaults | None
    notes: tuple[str, ...]  # repeated in every episode's problems
    check_images: bool


class _MetadataError(ValueError):
    pass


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
        control_rate_hz: rate used to synthesize timestamps; defaults to the dataset's known rate.
        robot: robot name to record; defaults to the dataset's known robot.
        check_crc: verify both CRC32Cs of every record.
        check_images: decode every frame (undecodable frames are dropped and reported; blank
            cameras are reported).

    Returns:
        ``ReadResult``; a file that cannot be framed or parsed gives a ``SourceProblem``.
    """
    path = Path(path)
    result = ReadResult()
    if not path.is_file():
        return _with_problem(result, path, "missing_file", f"{path}: file not found")
    if path.stat().st_size == 0:
        return _with_problem(result, path, "empty_file", f"{path}: empty file")
    try:
        features, info = _metadata(path)
        shard = _shard(path, features, info, control_rate_hz, robot, check_images)
    except _MetadataError as exc:
        return _with_problem(result, path, "bad_metadata", str(exc))
    try:
        _read_records(shard, check_crc, result)
    except TFRecordError as exc:
        _with_problem(result, path, exc.reason, str(exc))
    except OSError as exc:
        _with_problem(result, path, "unreadable_file", f"{path}: cannot read ({exc})")
    declared = _declared_shard_length(info, path)
    if declared is not None and not result.problems and declared != len(result.episodes):
        _with_problem(
            result,
            path,
            "count_mismatch",
            f"{path}: dataset_info.json declares {declared} episodes "
            f"in this shard, the file holds {len(result.episodes)}",
        )
    return result


def _with_problem(result: ReadResult, path: Path, reason: str, detail: str, key: str | None = None) -> ReadResult:
    result.problems.append(SourceProblem(path, key, reason, detail))
    return result


def _load_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def _metadata(path: Path) -> tuple[dict | None, dict]:
    """``features.json`` (or None) and ``dataset_info.json`` (or {}) beside the shard."""
    try:
        return _load_json(path.parent / "features.json"), _load_json(path.parent / "dataset_info.json") or {}
    except (json.JSONDecodeError, OSError, UnicodeDecodeError) as exc:
        raise _MetadataError(
            f"{path}: unreadable features.json / dataset_info.json beside it ({type(exc).__name__}: {exc})"
        ) from exc


def _shard(
    path: Path, features: dict | None, info: dict, control_rate_hz: float | None, robot: str | None, check_images: bool
) -> _Shard:
    try:
        shapes = step_shapes(features) if features else {}
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise _MetadataError(
            f"{path}: unreadable features.json / dataset_info.json beside it ({type(exc).__name__}: {exc})"
        ) from exc
    known = KNOWN_DATASETS.get(str(info.get("name", "")))
    notes: list[str] = []
    if not features:
        notes.append(f"no features.json beside {path.name}: state/action widths are inferred from the step count")
    rate = control_rate_hz or (known.control_rate_hz if known else None)
    if rate is None:
        notes.append(
            "control rate unknown (not in the file, dataset not in KNOWN_DATASETS, none given): "
            "timestamps are the step index in seconds (1 Hz placeholder)"
        )
        period_ns = 1_000_000_000
    else:
        period_ns = int(round(1e9 / rate))
        why = known.note if (known and not control_rate_hz) else "rate given by the caller"
        notes.append(f"RLDS carries no timestamps: synthesized from the step index at {rate:g} Hz ({why})")
    return _Shard(
        path=path,
        sha256=sha256_file(path),
        shapes=shapes,
        rate=rate,
        period_ns=period_ns,
        robot=robot or (known.robot if known else None),
        known=known,
        notes=tuple(notes),
        check_images=check_images,
    )


def _read_records(shard: _Shard, check_crc: bool, result: ReadResult) -> None:
    """One episode (or one problem) per record; framing errors raise ``TFRecordError``."""
    path = shard.path
    for index, (offset, payload) in enumerate(iter_tfrecord(path, check_crc=check_crc)):
        key = f"episode_{index:06d}"
        try:
            ex = parse_example(payload, path)
        except ExampleError as exc:
            _with_problem(result, path, exc.reason, f"{path}: record {index} at byte {offset}: {exc.problem}", key)
            continue
        ep = _episode(shard, key, ex)
        if isinstance(ep, SourceProblem):
            result.problems.append(ep)
        else:
            result.episodes.append(ep)


def _declared_shard_length(info: dict, path: Path) -> int | None:
    """The shard length dataset_info.json declares for this file (split + shard index from its name)."""
    for split in info.get("splits", []):
        tag = f"-{split.get('name')}.tfrecord-"
        if tag in path.name:
            try:
                shard = int(path.name.rsplit("-", 3)[-3])
                return int(split["shardLengths"][shard])
            except (ValueError, IndexError, KeyError):
                return None
    return None


# ---------------------------------------------------------------------------------------------
# one episode


class _ShapeError(ValueError):
    pass


def _episode(shard: _Shard, key: str, ex: ExampleDict) -> RawEpisode | SourceProblem:
    path, src = shard.path, f"{shard.path} [{key}]"
    if STATE_KEY not in ex and ACTION_KEY not in ex:
        return SourceProblem(path, key, "missing_modality", f"{src}: no {STATE_KEY} or {ACTION_KEY} feature")
    n_steps = _n_steps(ex)
    if n_steps is None:
        return SourceProblem(path, key, "bad_shape", f"{src}: cannot tell the number of steps")
    t_ns = np.arange(n_steps, dtype=np.int64) * shard.period_ns
    notes = list(shard.notes)
    try:
        state = _step_tensor(ex, STATE_KEY, t_ns, shard.shapes, notes, src)
        action = _step_tensor(ex, ACTION_KEY, t_ns, shard.shapes, notes, src)
    except _ShapeError as exc:
        return SourceProblem(path, key, "bad_shape", str(exc))
    _name_state(state, notes)
    instruction = _instruction(ex, notes)
    meta = {k[len(METADATA_PREFIX) :]: v for k, v in ex.items() if k.startswith(METADATA_PREFIX)}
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
        control_rate_hz=shard.rate,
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
    ex: ExampleDict, t_ns: np.ndarray, shard: _Shard, meta: dict, notes: list[str], src: str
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
