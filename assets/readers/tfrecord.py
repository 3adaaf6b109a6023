"""TFRecord framing: records and their CRC32C checksums, without TensorFlow.

A TFRecord file is a sequence of records framed as::

    uint64 length (LE) | uint32 masked CRC32C(length bytes) | payload | uint32 masked CRC32C(payload)

CRC32C (Castagnoli) comes from ``google_crc32c``; its C extension is used when present
(``CRC32C_IMPLEMENTATION == "c"``), else the package's own pure-Python fallback (correct, slow).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import google_crc32c

CRC32C_IMPLEMENTATION: str = google_crc32c.implementation  # "c" or "python"
HEADER_BYTES = 12  # uint64 length + uint32 masked CRC of the length
FOOTER_BYTES = 4  # uint32 masked CRC of the payload
_MASK_DELTA = 0xA282EAD8


class TFRecordError(ValueError):
    """A TFRecord file cannot be read; names the file, the byte offset and the problem.

    ``reason`` is the ``SourceProblem`` reason: ``bad_crc``, ``truncated_tfrecord`` or
    ``corrupt_tfrecord``.
    """

    def __init__(self, path: Path | str, problem: str, reason: str = "corrupt_tfrecord", offset: int | None = None):
        self.path, self.problem, self.reason, self.offset = Path(path), problem, reason, offset
        where = f" at byte {offset}" if offset is not None else ""
        super().__init__(f"{path}: {problem}{where}")


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC32C of ``data`` (reflected polynomial 0x82F63B78, init and final xor 0xFFFFFFFF)."""
    return google_crc32c.value(bytes(data))


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """TFRecord's masked CRC: rotate the CRC32C right by 15 bits and add 0xA282EAD8."""
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def iter_tfrecord(path: Path | str, check_crc: bool = True) -> Iterator[tuple[int, bytes]]:
    """Yield ``(byte offset, payload)`` per record; raises ``TFRecordError`` naming the file."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        pos = 0
        while pos < size:
            payload = _read_record(f, path, pos, size, check_crc)
            yield pos, payload
            pos += HEADER_BYTES + len(payload) + FOOTER_BYTES


def _read_record(f: BinaryIO, path: Path, pos: int, size: int, check_crc: bool) -> bytes:
    """Read the record starting at ``pos`` (the file is positioned there) and check its CRCs."""
    head = f.read(HEADER_BYTES)
    if len(head) < HEADER_BYTES:
        raise TFRecordError(
            path, f"truncated record header ({len(head)} of {HEADER_BYTES} bytes)", "truncated_tfrecord", pos
        )
    (length,) = struct.unpack_from("<Q", head)
    (len_crc,) = struct.unpack_from("<I", head, 8)
    if check_crc and masked_crc32c(head[:8]) != len_crc:
        raise TFRecordError(path, "bad CRC32C of the record length", "bad_crc", pos)
    if pos + HEADER_BYTES + length + FOOTER_BYTES > size:
        raise TFRecordError(
            path,
            f"truncated record: length {length} runs past the end of the file ({size} bytes)",
            "truncated_tfrecord",
            pos,
        )
    payload = f.read(length)
    tail = f.read(FOOTER_BYTES)
    if len(payload) != length or len(tail) != FOOTER_BYTES:
        raise TFRecordError(path, "file ended inside a record", "truncated_tfrecord", pos)
    if check_crc and masked_crc32c(payload) != struct.unpack("<I", tail)[0]:
        raise TFRecordError(path, "bad CRC32C of the record payload", "bad_crc", pos)
    return payload
