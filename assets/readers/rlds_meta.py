"""What an RLDS shard's metadata says: per-step shapes, the dataset, the control rate.

Beside a shard, ``features.json`` gives the per-step shape and kind of each flattened feature
key (``step_shapes``), ``dataset_info.json`` names the dataset (``KNOWN_DATASETS``: robot,
action convention, published rate) and its shard lengths, and ``dataset_info.json`` or TFDS's
``metadata.json`` may record the control rate under one of ``RATE_KEYS``. ``shard_meta`` gathers
what every episode of one file shares (``ShardMeta``); ``episode_rate`` resolves an episode's
rate: its own ``episode_metadata/<key>``, else the dataset's recorded rate, else the caller's
``--control-rate``, else none (``no_rate_detail``: the ``no_control_rate`` message). A rate is
never taken from ``KNOWN_DATASETS``: its published rate is only a hint.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from assets.core.files import sha256_file
from assets.readers.tf_example import FeatureValue

# Keys under which a dataset may record its control rate (Hz): episode_metadata/<key>, or a
# top-level / "metadata" key of dataset_info.json or metadata.json beside the shard.
RATE_KEYS = ("control_rate_hz", "control_frequency_hz", "control_frequency", "control_rate", "fps")
RATE_FILES = ("dataset_info.json", "metadata.json")


@dataclass(frozen=True)
class DatasetDefaults:
    """What the files of a known dataset do not carry themselves.

    ``published_rate_hz`` is only a hint in the ``no_control_rate`` message: a rate is never
    taken from here, it comes from the files or the caller.
    """

    robot: str
    title: str
    published_rate_hz: float
    rate_reference: str
    action_convention: str | None = None
    action_note: str | None = None

    @property
    def rate_hint(self) -> str:
        return f"{self.title} is published at {self.published_rate_hz:g} Hz ({self.rate_reference})"


# Keyed by dataset_info.json's "name".
KNOWN_DATASETS: dict[str, DatasetDefaults] = {
    "bridge_dataset": DatasetDefaults(
        robot="widowx_250",
        title="BridgeData V2",
        published_rate_hz=5.0,
        rate_reference="WidowX 250; Walke et al. 2023, Open X-Embodiment table",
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
# one shard's metadata


@dataclass(frozen=True)
class ShardMeta:
    """What every episode of one file shares."""

    path: Path
    sha256: str
    shapes: dict[str, dict]
    rate: float | None  # the dataset's recorded rate, else the caller's; None: neither
    rate_origin: str | None  # where ``rate`` came from ("--control-rate", "dataset_info.json (fps)")
    caller_rate: float | None
    robot: str | None
    known: DatasetDefaults | None
    notes: tuple[str, ...]  # repeated in every episode's problems
    check_images: bool


class MetadataError(ValueError):
    pass


def _load_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def read_metadata(path: Path) -> tuple[dict | None, dict, dict]:
    """``features.json`` (or None), ``dataset_info.json`` and TFDS's ``metadata.json`` (or {}) beside the shard."""
    try:
        return (
            _load_json(path.parent / "features.json"),
            _load_json(path.parent / "dataset_info.json") or {},
            _load_json(path.parent / "metadata.json") or {},
        )
    except (json.JSONDecodeError, OSError, UnicodeDecodeError) as exc:
        raise MetadataError(
            f"{path}: unreadable features.json / dataset_info.json / metadata.json beside it "
            f"({type(exc).__name__}: {exc})"
        ) from exc


def _recorded_rate(path: Path, files: dict[str, dict]) -> tuple[float, str] | None:
    """The control rate a metadata file beside the shard records, and where; raises on a bad value."""
    for name, doc in files.items():
        if not isinstance(doc, dict):
            continue
        scopes = [("", doc)] + ([("metadata.", doc["metadata"])] if isinstance(doc.get("metadata"), dict) else [])
        for scope, node in scopes:
            for key in RATE_KEYS:
                if key in node:
                    rate = positive_rate(node[key])
                    if rate is None:
                        raise MetadataError(
                            f"{path}: {name} beside it records {scope}{key}={node[key]!r}, not a positive rate"
                        )
                    return rate, f"{name} ({scope}{key})"
    return None


def shard_meta(
    path: Path,
    features: dict | None,
    info: dict,
    extra: dict,
    control_rate_hz: float | None,
    robot: str | None,
    check_images: bool,
) -> ShardMeta:
    try:
        shapes = step_shapes(features) if features else {}
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise MetadataError(
            f"{path}: unreadable features.json / dataset_info.json beside it ({type(exc).__name__}: {exc})"
        ) from exc
    known = KNOWN_DATASETS.get(str(info.get("name", "")))
    notes: list[str] = []
    if not features:
        notes.append(f"no features.json beside {path.name}: state/action widths are inferred from the step count")
    recorded = _recorded_rate(path, {"dataset_info.json": info, "metadata.json": extra})
    caller = float(control_rate_hz) if control_rate_hz is not None else None
    rate, origin = recorded if recorded else (caller, "--control-rate" if caller else None)
    return ShardMeta(
        path=path,
        sha256=sha256_file(path),
        shapes=shapes,
        rate=rate,
        rate_origin=origin,
        caller_rate=caller,
        robot=robot or (known.robot if known else None),
        known=known,
        notes=tuple(notes),
        check_images=check_images,
    )


def positive_rate(value) -> float | None:
    """``value`` as a positive finite float, else None."""
    try:
        v = float(np.asarray(value, dtype=np.float64).ravel()[0]) if not isinstance(value, str) else float(value)
    except (TypeError, ValueError, IndexError):
        return None
    return v if np.isfinite(v) and v > 0 else None


def declared_shard_length(info: dict, path: Path) -> int | None:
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
# an episode's control rate


def episode_rate(shard: ShardMeta, meta: dict[str, FeatureValue], notes: list[str]) -> float | None:
    """The episode's control rate (its own episode_metadata, the dataset's, the caller's), noted; None: none."""
    rate, origin = shard.rate, shard.rate_origin
    for k in RATE_KEYS:
        if k in meta and not isinstance(meta[k], list):
            own = positive_rate(meta[k])
            if own is None:
                notes.append(f"episode_metadata/{k} is not a positive rate ({np.asarray(meta[k]).tolist()!r}); ignored")
                continue
            rate, origin = own, f"episode_metadata/{k}"
            break
    if rate is None:
        return None
    notes.append(
        f"control rate {rate:g} Hz from {origin}: "
        f"RLDS carries no timestamps, synthesized from the step index at {rate:g} Hz"
    )
    if origin != "--control-rate" and shard.caller_rate is not None and shard.caller_rate != rate:
        notes.append(f"--control-rate {shard.caller_rate:g} Hz ignored: the dataset records {rate:g} Hz")
    known = shard.known
    if known and rate != known.published_rate_hz:
        notes.append(f"control rate {rate:g} Hz differs from the published one: {known.rate_hint}")
    return rate


def no_rate_detail(shard: ShardMeta, n: int) -> str:
    hint = f"; {shard.known.rate_hint}" if shard.known else ""
    return (
        f"{shard.path}: no control rate for {n} episode(s), so no timestamps: the dataset records none "
        f"({'/'.join(RATE_KEYS)} looked for in {', '.join(RATE_FILES)} and episode_metadata) and none was "
        f"given; pass --control-rate HZ{hint}"
    )
