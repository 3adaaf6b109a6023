"""Reader for RLDS / TFDS TFRecord episodes, without TensorFlow.

A TFRecord file is a sequence of records framed as::

    uint64 length (LE) | uint32 masked CRC32C(length bytes) | payload | uint32 masked CRC32C(payload)

Both CRCs are checked. Each payload of an RLDS file is one ``tf.train.Example`` protobuf (one
episode) whose feature keys are the flattened TFDS feature paths (``steps/observation/state``
holds ``n_steps * 7`` floats); ``features.json`` beside the file gives the per-step shapes.
The wire format is decoded by hand (there is no compiled ``Example`` descriptor here)::

    Example  { Features features = 1; }
    Features { map<string, Feature> feature = 1; }     // entries: key = 1, value = 2
    Feature  { oneof { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
    *List    { repeated <bytes | float | int64> value = 1; }   // floats / int64s packed or not

RLDS has no timestamps: they are synthesized from the step index at the dataset's control
rate (``KNOWN_DATASETS``; BridgeData V2 is recorded at 5 Hz), and every episode says so in
``RawEpisode.problems``.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Iterator

import numpy as np

from assets.core.files import sha256_file
from assets.core.types import RawEpisode, ReadResult, SourceProblem, TimedArray, TimedImages

STEPS = "steps/"
STATE_KEY = "steps/observation/state"
ACTION_KEY = "steps/action"
INSTRUCTION_KEY = "steps/language_instruction"
IMAGE_PREFIX = "steps/observation/"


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
        robot="widowx_250", control_rate_hz=5.0,
        note="BridgeData V2 (WidowX 250) is recorded at 5 Hz (Walke et al. 2023; Open X-Embodiment table)",
        action_convention="ee_delta",
        action_note="action taken as end-effector delta (dx, dy, dz, droll, dpitch, dyaw, gripper): the rotation "
                    "part is a roll-pitch-yaw delta, not a rotation vector",
    ),
}
BLANK_PTP = 2  # a camera whose decoded frames vary by at most this many grey levels is "blank"


class TFRecordError(ValueError):
    """A TFRecord file cannot be read; names the file, the byte offset and the problem."""

    def __init__(self, path: Path | str, problem: str, reason: str = "corrupt_tfrecord", offset: int | None = None):
        self.path, self.problem, self.reason, self.offset = Path(path), problem, reason, offset
        where = f" at byte {offset}" if offset is not None else ""
        super().__init__(f"{path}: {problem}{where}")


# ---------------------------------------------------------------------------------------------
# CRC32C (Castagnoli), reflected polynomial 0x82F63B78, init and final xor 0xFFFFFFFF.

_POLY = 0x82F63B78


def _make_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ _POLY if c & 1 else c >> 1
        table[i] = c
    return table


_TABLE = _make_table()
_TABLE_LIST = [int(v) for v in _TABLE]
_LANE = 256  # bytes per lane of the vectorized CRC


def _crc_register_py(data: bytes, reg: int) -> int:
    t = _TABLE_LIST
    for b in data:
        reg = t[(reg ^ b) & 0xFF] ^ (reg >> 8)
    return reg


def _gf2_apply(mat: list[int], vec: int) -> int:
    out, i = 0, 0
    while vec:
        if vec & 1:
            out ^= mat[i]
        vec >>= 1
        i += 1
    return out


def _gf2_square(mat: list[int]) -> list[int]:
    return [_gf2_apply(mat, mat[i]) for i in range(32)]


@lru_cache(maxsize=64)
def _shift_tables(n_bytes: int) -> np.ndarray:
    """(4, 256) tables of the linear map 'advance the CRC register over n zero bytes'."""
    # Operator for one zero bit, then square up to n_bytes * 8 bits.
    one_bit = [_POLY] + [1 << (i - 1) for i in range(1, 32)]
    result: list[int] | None = None
    power, n_bits = one_bit, n_bytes * 8
    while n_bits:
        if n_bits & 1:
            result = power if result is None else [_gf2_apply(power, result[i]) for i in range(32)]
        n_bits >>= 1
        if n_bits:
            power = _gf2_square(power)
    assert result is not None
    tables = np.zeros((4, 256), dtype=np.uint32)
    for k in range(4):
        for v in range(256):
            tables[k, v] = _gf2_apply(result, v << (8 * k))
    return tables


def _shift(regs: np.ndarray, tables: np.ndarray) -> np.ndarray:
    return (tables[0][regs & 0xFF] ^ tables[1][(regs >> 8) & 0xFF]
            ^ tables[2][(regs >> 16) & 0xFF] ^ tables[3][regs >> 24])


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC32C of ``data`` (pure numpy: lanes of 256 bytes in parallel, combined in a tree)."""
    data = bytes(data)
    n = len(data)
    if n < 4 * _LANE:
        return _crc_register_py(data, 0xFFFFFFFF) ^ 0xFFFFFFFF
    # An initial register of 0xFFFFFFFF equals a zero register with the first 4 bytes inverted.
    buf = np.frombuffer(data, dtype=np.uint8).copy()
    buf[:4] ^= 0xFF
    n_lanes = 1 << int(np.ceil(np.log2(-(-n // _LANE))))
    padded = np.zeros(n_lanes * _LANE, dtype=np.uint8)
    padded[n_lanes * _LANE - n:] = buf  # leading zeros leave a zero register unchanged
    cols = np.ascontiguousarray(padded.reshape(n_lanes, _LANE).T)  # (LANE, n_lanes)
    regs = np.zeros(n_lanes, dtype=np.uint32)
    for j in range(_LANE):
        regs = _TABLE[(regs ^ cols[j]) & 0xFF] ^ (regs >> 8)
    width = _LANE
    while regs.size > 1:
        regs = _shift(regs[0::2], _shift_tables(width)) ^ regs[1::2]
        width *= 2
    return int(regs[0]) ^ 0xFFFFFFFF


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """TFRecord's masked CRC: rotate right by 15 bits and add 0xA282EAD8."""
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


# ---------------------------------------------------------------------------------------------
# TFRecord framing


def iter_tfrecord(path: Path | str, check_crc: bool = True) -> Iterator[tuple[int, bytes]]:
    """Yield ``(byte offset, payload)`` per record; raises ``TFRecordError`` naming the file."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        pos = 0
        while pos < size:
            head = f.read(12)
            if len(head) < 12:
                raise TFRecordError(path, f"truncated record header ({len(head)} of 12 bytes)", "truncated_tfrecord", pos)
            (length,) = struct.unpack_from("<Q", head)
            (len_crc,) = struct.unpack_from("<I", head, 8)
            if check_crc and masked_crc32c(head[:8]) != len_crc:
                raise TFRecordError(path, "bad CRC32C of the record length", "bad_crc", pos)
            if pos + 12 + length + 4 > size:
                raise TFRecordError(path, f"truncated record: length {length} runs past the end of the file "
                                          f"({size} bytes)", "truncated_tfrecord", pos)
            payload = f.read(length)
            tail = f.read(4)
            if len(payload) != length or len(tail) != 4:
                raise TFRecordError(path, "file ended inside a record", "truncated_tfrecord", pos)
            if check_crc and masked_crc32c(payload) != struct.unpack("<I", tail)[0]:
                raise TFRecordError(path, "bad CRC32C of the record payload", "bad_crc", pos)
            yield pos, payload
            pos += 12 + length + 4


def write_tfrecord(path: Path | str, payloads: list[bytes]) -> None:
    """Write payloads with TFRecord framing (for tests and fixtures)."""
    with open(path, "wb") as f:
        for p in payloads:
            header = struct.pack("<Q", len(p))
            f.write(header + struct.pack("<I", masked_crc32c(header)) + p + struct.pack("<I", masked_crc32c(p)))


# ---------------------------------------------------------------------------------------------
# Protobuf wire format (tf.train.Example)


class ProtoError(ValueError):
    """A payload is not a well-formed tf.train.Example."""


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise ProtoError("varint runs past the end of the message")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ProtoError("varint longer than 10 bytes")


def _fields(buf: bytes) -> Iterator[tuple[int, int, object]]:
    """Yield (field number, wire type, value) for each field of one message."""
    pos, n = 0, len(buf)
    while pos < n:
        key, pos = _varint(buf, pos)
        num, wt = key >> 3, key & 7
        if wt == 0:
            val, pos = _varint(buf, pos)
        elif wt == 1:
            if pos + 8 > n:
                raise ProtoError("fixed64 runs past the end of the message")
            val, pos = buf[pos:pos + 8], pos + 8
        elif wt == 2:
            ln, pos = _varint(buf, pos)
            if pos + ln > n:
                raise ProtoError(f"length-delimited field {num} ({ln} bytes) runs past the end of the message")
            val, pos = buf[pos:pos + ln], pos + ln
        elif wt == 5:
            if pos + 4 > n:
                raise ProtoError("fixed32 runs past the end of the message")
            val, pos = buf[pos:pos + 4], pos + 4
        else:
            raise ProtoError(f"unsupported wire type {wt} (field {num})")
        yield num, wt, val


def _to_int64(u: int) -> int:
    return u - (1 << 64) if u >= 1 << 63 else u


def _parse_feature(buf: bytes) -> np.ndarray | list[bytes]:
    kind = None
    out_bytes: list[bytes] = []
    floats: list[np.ndarray] = []
    ints: list[int] = []
    for num, wt, val in _fields(buf):
        if num not in (1, 2, 3) or wt != 2:
            raise ProtoError(f"Feature has unexpected field {num} (wire type {wt})")
        kind = num
        for inum, iwt, ival in _fields(val):  # type: ignore[arg-type]
            if inum != 1:
                continue
            if num == 1:
                out_bytes.append(bytes(ival))  # type: ignore[arg-type]
            elif num == 2:
                if iwt == 2:  # packed
                    if len(ival) % 4:  # type: ignore[arg-type]
                        raise ProtoError("packed float list length is not a multiple of 4")
                    floats.append(np.frombuffer(ival, dtype="<f4"))  # type: ignore[arg-type]
                elif iwt == 5:
                    floats.append(np.frombuffer(ival, dtype="<f4"))  # type: ignore[arg-type]
                else:
                    raise ProtoError(f"float list value with wire type {iwt}")
            else:
                if iwt == 2:  # packed varints
                    p = 0
                    while p < len(ival):  # type: ignore[arg-type]
                        v, p = _varint(ival, p)  # type: ignore[arg-type]
                        ints.append(_to_int64(v))
                elif iwt == 0:
                    ints.append(_to_int64(ival))  # type: ignore[arg-type]
                else:
                    raise ProtoError(f"int64 list value with wire type {iwt}")
    if kind == 1:
        return out_bytes
    if kind == 2:
        return np.concatenate(floats).astype(np.float32) if floats else np.zeros(0, np.float32)
    if kind == 3:
        return np.asarray(ints, dtype=np.int64)
    return np.zeros(0, np.float32)  # a Feature with no kind set: an empty list


def parse_example(payload: bytes) -> dict[str, np.ndarray | list[bytes]]:
    """Decode a serialized ``tf.train.Example`` into {feature key: float32 / int64 array or list of bytes}."""
    out: dict[str, np.ndarray | list[bytes]] = {}
    for num, wt, features in _fields(payload):
        if num != 1 or wt != 2:
            continue
        for fnum, fwt, entry in _fields(features):  # type: ignore[arg-type]
            if fnum != 1 or fwt != 2:
                continue
            key, value = None, b""
            for enum, ewt, ev in _fields(entry):  # type: ignore[arg-type]
                if enum == 1 and ewt == 2:
                    key = bytes(ev).decode("utf-8")  # type: ignore[arg-type]
                elif enum == 2 and ewt == 2:
                    value = ev
            if key is None:
                raise ProtoError("feature map entry without a key")
            out[key] = _parse_feature(value)  # type: ignore[arg-type]
    return out


def _len_delim(num: int, data: bytes) -> bytes:
    return _enc_varint((num << 3) | 2) + _enc_varint(len(data)) + data


def _enc_varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def encode_example(features: dict[str, list[bytes] | np.ndarray | list[float] | list[int]]) -> bytes:
    """Serialize {key: bytes list | float array | int array} as a ``tf.train.Example`` (packed lists)."""
    entries = b""
    for key, value in features.items():
        if isinstance(value, list) and (not value or isinstance(value[0], (bytes, bytearray))):
            inner = b"".join(_len_delim(1, bytes(v)) for v in value)
            feat = _len_delim(1, inner)
        else:
            arr = np.asarray(value)
            if arr.dtype.kind == "f":
                feat = _len_delim(2, _len_delim(1, arr.astype("<f4").tobytes()))
            else:
                feat = _len_delim(3, _len_delim(1, b"".join(_enc_varint(int(v)) for v in arr.ravel())))
        entries += _len_delim(1, _len_delim(1, key.encode()) + _len_delim(2, feat))
    return _len_delim(1, entries)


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
            key = prefix.rstrip("/")
            if "image" in node:
                dims = [int(d) for d in node["image"]["shape"]["dimensions"]]
                out[key] = {"kind": "image", "shape": dims, "dtype": node["image"].get("dtype"),
                            "encoding": node["image"].get("encodingFormat", "png")}
            elif "tensor" in node:
                dims = [int(d) for d in node["tensor"].get("shape", {}).get("dimensions", [])]
                out[key] = {"kind": "tensor" if dims else "scalar", "shape": dims, "dtype": node["tensor"].get("dtype")}
            elif node.get("pythonClassName", "").endswith("Text") or "text" in node:
                out[key] = {"kind": "text", "shape": [], "dtype": "string"}
            else:
                out[key] = {"kind": "unknown", "shape": [], "dtype": None}

    walk(features_json, "")
    return out


# ---------------------------------------------------------------------------------------------
# Episodes






def _load_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def _decode_image(data: bytes) -> np.ndarray:
    from assets.core.image_codec import decode_rgb

    return decode_rgb(data)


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

    def problem(reason: str, detail: str, key: str | None = None) -> ReadResult:
        result.problems.append(SourceProblem(path, key, reason, detail))
        return result

    if not path.is_file():
        return problem("missing_file", f"{path}: file not found")
    if path.stat().st_size == 0:
        return problem("empty_file", f"{path}: empty file")
    try:
        features = _load_json(path.parent / "features.json")
        info = _load_json(path.parent / "dataset_info.json") or {}
        shapes = step_shapes(features) if features else {}
    except (json.JSONDecodeError, OSError, UnicodeDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        return problem("bad_metadata", f"{path}: unreadable features.json / dataset_info.json beside it "
                                       f"({type(exc).__name__}: {exc})")
    name = str(info.get("name", ""))
    known = KNOWN_DATASETS.get(name)
    notes: list[str] = []
    if not features:
        notes.append(f"no features.json beside {path.name}: state/action widths are inferred from the step count")
    rate = control_rate_hz or (known.control_rate_hz if known else None)
    if rate is None:
        notes.append("control rate unknown (not in the file, dataset not in KNOWN_DATASETS, none given): "
                     "timestamps are the step index in seconds (1 Hz placeholder)")
        period_ns = 1_000_000_000
    else:
        period_ns = int(round(1e9 / rate))
        why = known.note if (known and not control_rate_hz) else "rate given by the caller"
        notes.append(f"RLDS carries no timestamps: synthesized from the step index at {rate:g} Hz ({why})")
    robot = robot or (known.robot if known else None)
    sha = sha256_file(path)

    try:
        for index, (offset, payload) in enumerate(iter_tfrecord(path, check_crc=check_crc)):
            key = f"episode_{index:06d}"
            try:
                ex = parse_example(payload)
            except ProtoError as exc:
                problem("bad_protobuf", f"{path}: record {index} at byte {offset} is not a tf.train.Example ({exc})", key)
                continue
            ep = _episode(path, sha, key, ex, shapes, rate, period_ns, robot, list(notes), check_images, known)
            if isinstance(ep, SourceProblem):
                result.problems.append(ep)
            else:
                result.episodes.append(ep)
    except TFRecordError as exc:
        problem(exc.reason, str(exc))
    except OSError as exc:
        problem("unreadable_file", f"{path}: cannot read ({exc})")
    declared = _declared_shard_length(info, path)
    if declared is not None and not result.problems and declared != len(result.episodes):
        problem("count_mismatch", f"{path}: dataset_info.json declares {declared} episodes in this shard, "
                                  f"the file holds {len(result.episodes)}")
    return result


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


def _per_step(values: np.ndarray, n_steps: int, shape: list[int] | None) -> np.ndarray:
    width = int(np.prod(shape)) if shape else (values.size // n_steps if n_steps else 0)
    if n_steps == 0 or width == 0 or values.size != n_steps * width:
        raise ValueError(f"{values.size} values do not split into {n_steps} steps of {width}")
    return values.reshape(n_steps, width).astype(np.float64)


def _episode(path, sha, key, ex, shapes, rate, period_ns, robot, notes, check_images, known) -> RawEpisode | SourceProblem:
    src = f"{path} [{key}]"
    if STATE_KEY not in ex and ACTION_KEY not in ex:
        return SourceProblem(path, key, "missing_modality", f"{src}: no {STATE_KEY} or {ACTION_KEY} feature")
    n_steps = _n_steps(ex)
    if n_steps is None:
        return SourceProblem(path, key, "bad_shape", f"{src}: cannot tell the number of steps")
    t_ns = np.arange(n_steps, dtype=np.int64) * period_ns

    def tensor(k: str) -> TimedArray | None:
        if k not in ex:
            notes.append(f"feature {k} missing")
            return None
        try:
            return TimedArray(t_ns.copy(), _per_step(np.asarray(ex[k]), n_steps, shapes.get(k, {}).get("shape")))
        except ValueError as exc:
            raise _ShapeError(f"{src}: feature {k}: {exc}") from exc

    try:
        state, action = tensor(STATE_KEY), tensor(ACTION_KEY)
    except _ShapeError as exc:
        return SourceProblem(path, key, "bad_shape", str(exc))
    if state is not None:
        # BridgeData V2's features.json describes a joint-space state, but the 7 values are the
        # end-effector pose (x, y, z, roll, pitch, yaw) and the gripper; we say which we assume.
        state.names = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"] if state.values.shape[1] == 7 else None
        if state.values.shape[1] == 7:
            notes.append("state taken as 7-D end-effector state (xyz, rpy, gripper), not joint angles as features.json says")

    instruction = ""
    if INSTRUCTION_KEY in ex:
        texts = [b.decode("utf-8", errors="replace") for b in ex[INSTRUCTION_KEY]]  # type: ignore[union-attr]
        instruction = texts[0] if texts else ""
        if len(set(texts)) > 1:
            notes.append(f"language_instruction varies within the episode ({len(set(texts))} distinct); the first is used")
    else:
        notes.append(f"no {INSTRUCTION_KEY} feature")

    meta = {k[len("episode_metadata/"):]: v for k, v in ex.items() if k.startswith("episode_metadata/")}
    images: dict[str, TimedImages] = {}
    for k in sorted(ex):
        kind = shapes.get(k, {}).get("kind")
        if not k.startswith(IMAGE_PREFIX) or (kind != "image" and not (kind is None and k.split("/")[-1].startswith("image"))):
            continue
        cam = k[len(IMAGE_PREFIX):].replace("/", ".")
        frames = list(ex[k])  # type: ignore[arg-type]
        spec = shapes.get(k, {})
        images[cam] = _camera(cam, frames, t_ns, spec, meta, notes, check_images, src)

    extras: dict[str, TimedArray] = {}
    for k, v in ex.items():
        if not k.startswith(STEPS) or k in (STATE_KEY, ACTION_KEY) or isinstance(v, list):
            continue
        spec = shapes.get(k, {})
        if spec.get("kind") in ("image", "text"):
            continue
        leaf = k[len(STEPS):].replace("/", ".")
        if leaf == "language_embedding":
            continue  # a 512-D sentence embedding per step; not a signal to sync
        try:
            extras[leaf] = TimedArray(t_ns.copy(), _per_step(np.asarray(v), n_steps, spec.get("shape")))
        except ValueError as exc:
            notes.append(f"feature {k} skipped: {exc}")
    for flag in ("is_last", "is_terminal"):
        if flag in extras and not extras[flag].values.any():
            notes.append(f"{flag} is never set in this episode")
    if "reward" in extras and not extras["reward"].values.any():
        notes.append("reward is 0 at every step: no success label in the source")

    if known and known.action_note and action is not None:
        notes.append(known.action_note)
    declared = {"n_ticks": n_steps}
    if "episode_id" in meta and np.size(meta["episode_id"]):
        declared["episode_id"] = int(np.asarray(meta["episode_id"]).ravel()[0])
    if "file_path" in meta and meta["file_path"]:
        declared["original_file"] = meta["file_path"][0].decode("utf-8", errors="replace")  # type: ignore[union-attr]
    return RawEpisode(
        source=path, source_sha256=sha, episode_key=key, robot=robot, control_rate_hz=rate,
        instruction=instruction, state=state, action=action, images=images, extras=extras,
        declared=declared, embodiment=None, labels=None,
        action_convention=known.action_convention if (known and action is not None) else None,
        problems=notes,
    )


class _ShapeError(ValueError):
    pass


def _n_steps(ex: dict) -> int | None:
    for k in ("steps/is_first", "steps/reward", "steps/discount", "steps/is_last"):
        if k in ex and not isinstance(ex[k], list):
            return int(np.asarray(ex[k]).size)
    if INSTRUCTION_KEY in ex:
        return len(ex[INSTRUCTION_KEY])
    for k, v in ex.items():
        if k.startswith(IMAGE_PREFIX) and isinstance(v, list):
            return len(v)
    return None


def _camera(cam, frames, t_ns, spec, meta, notes, check_images, src) -> TimedImages:
    fmt = str(spec.get("encoding", "")).lower() or None
    shape = spec.get("shape") or [None, None]
    flag = meta.get(f"has_{cam}")
    if flag is not None and np.size(flag) and not int(np.asarray(flag).ravel()[0]) and frames:
        notes.append(f"episode_metadata/has_{cam} says 0 but {len(frames)} {cam} frames are present (kept)")
    keep = np.ones(len(frames), dtype=bool)
    decoded_ptp, first = [], None
    if check_images:
        for i, fr in enumerate(frames):
            try:
                arr = _decode_image(fr)
            except Exception as exc:  # PIL raises several types for corrupt data
                keep[i] = False
                notes.append(f"{cam}: frame {i} undecodable ({type(exc).__name__}: {exc}); dropped")
                continue
            first = arr if first is None else first
            decoded_ptp.append((int(arr.min()), int(arr.max())))
        if decoded_ptp:
            lo = min(a for a, _ in decoded_ptp)
            hi = max(b for _, b in decoded_ptp)
            if hi - lo <= BLANK_PTP:
                notes.append(f"camera {cam} is blank: every frame is a constant image (value {lo}..{hi}); kept")
    if len(frames) != len(t_ns):
        notes.append(f"{cam} has {len(frames)} frames for {len(t_ns)} steps")
    n = min(len(frames), len(t_ns))
    idx = np.where(keep[:n])[0]
    enc = "jpeg" if fmt in ("jpeg", "jpg") else ("png" if fmt == "png" else (fmt or "jpeg"))
    if first is not None:
        height, width = int(first.shape[0]), int(first.shape[1])
    else:
        height, width = shape[0], shape[1]
    return TimedImages(t_ns=t_ns[idx].copy(), frames=[bytes(frames[i]) for i in idx], encoding=enc,
                       height=height, width=width, frame_indices=idx.astype(np.int64))
