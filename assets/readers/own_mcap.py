"""Reader for recordings in the project's own MCAP schema (see ``mcap_schema``)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import CRCValidationError
from zstandard import ZstdError

from assets.core import mcap_schema as S


class RecordingError(ValueError):
    """A recording file cannot be read as an xembody MCAP; names the file and the problem.

    ``reason`` is the ``SourceProblem`` reason: ``missing_file``, ``empty_file``,
    ``unknown_format``, ``missing_topic``, ``missing_metadata``, ``undecodable_image``,
    ``bad_crc``, ``corrupt_mcap`` (which ``sources`` tells apart from ``truncated_mcap`` by the
    file's closing magic) or ``bad_recording``.
    """

    def __init__(self, path: Path | str, problem: str, reason: str = "bad_recording"):
        self.path, self.problem, self.reason = Path(path), problem, reason
        super().__init__(f"{path}: {problem}")


@dataclass
class Stream:
    log_time_ns: np.ndarray
    messages: list


@dataclass
class Recording:
    path: Path
    episode: dict[str, str]
    labels: dict  # ground truth (decoded); never feed it to a model
    embodiment: dict
    instruction: dict
    calibration: dict
    streams: dict[str, Stream] = field(default_factory=dict)
    channel_metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    def stream(self, topic: str) -> Stream:
        if topic not in self.streams:
            raise RecordingError(self.path, f"missing topic {topic}", "missing_topic")
        return self.streams[topic]

    def array(self, topic: str, key: str) -> np.ndarray:
        """Stack one field of a JSON topic into a float array (None becomes NaN)."""
        rows = [m[key] for m in self.stream(topic).messages]
        return np.array([[np.nan if v is None else v for v in np.atleast_1d(r)] for r in rows], dtype=float)


def read_recording(path: str | Path, decode_images: bool = False, validate_crcs: bool = True) -> Recording:
    """Read a whole xembody MCAP; corrupt or truncated files raise ``RecordingError``."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(path, "file not found", "missing_file")
    if path.stat().st_size == 0:
        raise RecordingError(path, "empty file", "empty_file")
    streams: dict[str, tuple[list[int], list]] = {}
    chan_md: dict[str, dict[str, str]] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=validate_crcs)
            header = reader.get_header()
            if header.profile != S.PROFILE:
                raise RecordingError(
                    path, f"unknown MCAP profile '{header.profile}' (expected '{S.PROFILE}')", "unknown_format"
                )
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                topic = channel.topic
                chan_md.setdefault(topic, dict(channel.metadata))
                times, msgs = streams.setdefault(topic, ([], []))
                times.append(message.log_time)
                if channel.message_encoding == "json":
                    msgs.append(json.loads(message.data))
                elif channel.message_encoding == S.JPEG_ENCODING:
                    hdr, jpeg = S.decode_frame(message.data)
                    msgs.append((hdr, _decode_jpeg(path, jpeg) if decode_images else jpeg))
                else:
                    raise RecordingError(path, f"topic {topic}: unknown message encoding '{channel.message_encoding}'")
    except RecordingError:
        raise
    except (McapError, EOFError, OSError, ValueError, KeyError, json.JSONDecodeError, ZstdError) as exc:
        crc = isinstance(exc, CRCValidationError) or "crc validation failed" in str(exc).lower()
        raise RecordingError(
            path, f"corrupt or truncated MCAP ({type(exc).__name__}: {exc})", "bad_crc" if crc else "corrupt_mcap"
        ) from exc
    if S.METADATA_EPISODE not in metadata:
        raise RecordingError(path, f"missing '{S.METADATA_EPISODE}' metadata record", "missing_metadata")
    labels = {k: json.loads(v) for k, v in metadata.get(S.METADATA_LABELS, {}).items()}

    def latched(topic: str) -> dict:
        if topic not in streams or not streams[topic][1]:
            raise RecordingError(path, f"missing topic {topic}", "missing_topic")
        return streams[topic][1][0]

    rec = Recording(
        path=path,
        episode=metadata[S.METADATA_EPISODE],
        labels=labels,
        embodiment=latched(S.TOPIC_EMBODIMENT),
        instruction=latched(S.TOPIC_INSTRUCTION),
        calibration=latched(S.TOPIC_CALIBRATION),
        channel_metadata=chan_md,
    )
    for topic, (times, msgs) in streams.items():
        order = np.argsort(np.asarray(times, dtype=np.int64), kind="stable")
        rec.streams[topic] = Stream(np.asarray(times, dtype=np.int64)[order], [msgs[i] for i in order])
    return rec


def _decode_jpeg(path: Path, data: bytes) -> np.ndarray:
    from PIL import UnidentifiedImageError

    from assets.core.image_codec import decode_rgb

    try:
        return decode_rgb(data)
    except (UnidentifiedImageError, OSError) as exc:
        raise RecordingError(path, f"undecodable camera image ({exc})", "undecodable_image") from exc
