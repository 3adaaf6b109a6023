"""TFRecord framing: records and their CRC32C checksums, without TensorFlow.

A TFRecord file is a sequence of records framed as::

    uint64 length (LE) | uint32 masked CRC32C(length bytes) | payload | uint32 masked CRC32C(payload)

CRC32C (Castagnoli) comes from ``google_crc32c``; its C extension is used when present
(``CRC32C_IMPLEMENTATION == "c"``), else the package's own pure-Python fallback (correct, slow).

Damage is told apart by what it leaves readable (``iter_records``):

- a bad payload CRC (or a damaged payload CRC field) spoils that record only: its length was
  good (its own CRC matched), so the next record starts at a known offset. The record is
  yielded with ``error`` set and reading goes on;
- an unreadable length (bad length CRC, a header cut short, a length running past the end of
  the file) leaves no next offset: ``TFRecordError`` is raised there, after the records before
  it were yielded.

``count_records`` counts a file's records from the framing alone (headers read, payloads
skipped): how many episodes an RLDS shard holds, known without parsing one.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import google_crc32c

CRC32C_IMPLEMENTATION: str = google_crc32c.implementation  # "c" or "python"
HEADER_BYTES = 12  # uint64 length + uint32 masked CRC of the length
FOOTER_BYTES = 4  # uint32 masked CRC of the payload
_MASK_DELTA = 0xA282EAD8


class TFRecordError(ValueError):
    """A TFRecord file (or one record of it) cannot be read; names the file, the byte offset and the problem.

    ``reason`` is the ``SourceProblem`` reason: ``bad_crc``, ``truncated_tfrecord`` or
    ``corrupt_tfrecord``. ``index`` is the record's number in the file (0-based) where known;
    it is not part of the message.
    """

    def __init__(
        self,
        path: Path | str,
        problem: str,
        reason: str = "corrupt_tfrecord",
        offset: int | None = None,
        index: int | None = None,
    ):
        self.path, self.problem, self.reason, self.offset, self.index = Path(path), problem, reason, offset, index
        where = f" at byte {offset}" if offset is not None else ""
        super().__init__(f"{path}: {problem}{where}")


@dataclass(frozen=True)
class TFRecord:
    """One framed record: its number in the file, its byte offset and its payload.

    ``error`` is set (reason ``bad_crc``) when the payload's CRC32C does not match: the payload
    is then the bytes as found, not to be trusted, and the next record was still reachable.
    """

    index: int
    offset: int
    payload: bytes
    error: TFRecordError | None = None

    @property
    def end(self) -> int:
        """Byte offset of the next record."""
        return self.offset + HEADER_BYTES + len(self.payload) + FOOTER_BYTES


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC32C of ``data`` (reflected polynomial 0x82F63B78, init and final xor 0xFFFFFFFF)."""
    return google_crc32c.value(bytes(data))


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """TFRecord's masked CRC: rotate the CRC32C right by 15 bits and add 0xA282EAD8."""
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def iter_records(path: Path | str, check_crc: bool = True) -> Iterator[TFRecord]:
    """Yield every record of the file, a record whose payload CRC fails included (``error`` set).

    Raises ``TFRecordError`` (naming the file, the byte offset and the record index) where the
    framing itself cannot be read: a header cut short, a bad length CRC, a length running past
    the end of the file. The records before it have been yielded by then.
    """
    yield from _walk(path, check_crc, read_payload=True)


def count_records(path: Path | str, check_crc: bool = True) -> int:
    """The number of records in the file, from the framing alone: each record's 12-byte header is
    read (its length CRC checked) and its payload skipped, never read or parsed.

    Raises ``TFRecordError`` (naming the file, the byte offset and the record index) where
    ``iter_records`` would: a header cut short, a bad length CRC, a length running past the end
    of the file. A bad payload CRC is not seen (the payload is not read).
    """
    return sum(1 for _ in _walk(path, check_crc, read_payload=False))


def _walk(path: Path | str, check_crc: bool, read_payload: bool) -> Iterator[TFRecord | int]:
    """Each record of the file in order: the record (``read_payload``) or, from its header alone, the
    byte offset where the next one starts. Framing damage raises ``TFRecordError`` as ``_read_length`` does."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        pos, index = 0, 0
        while pos < size:
            f.seek(pos)
            if read_payload:
                rec = _read_record(f, path, pos, size, check_crc, index)
                yield rec
                pos = rec.end
            else:
                pos += HEADER_BYTES + _read_length(f, path, pos, size, check_crc, index) + FOOTER_BYTES
                yield pos
            index += 1


def iter_tfrecord(path: Path | str, check_crc: bool = True) -> Iterator[tuple[int, bytes]]:
    """Yield ``(byte offset, payload)`` per record; raises ``TFRecordError`` naming the file at the
    first damaged record (a bad payload CRC included: ``iter_records`` reads past those)."""
    for rec in iter_records(path, check_crc=check_crc):
        if rec.error is not None:
            raise rec.error
        yield rec.offset, rec.payload


def _read_length(f: BinaryIO, path: Path, pos: int, size: int, check_crc: bool, index: int) -> int:
    """The payload length of the record at ``pos`` (the file is positioned there), its CRC checked
    and the whole record within the file; raises ``TFRecordError`` where the framing is damaged."""
    head = f.read(HEADER_BYTES)
    if len(head) < HEADER_BYTES:
        raise TFRecordError(
            path,
            f"truncated record header ({len(head)} of {HEADER_BYTES} bytes)",
            "truncated_tfrecord",
            pos,
            index,
        )
    (length,) = struct.unpack_from("<Q", head)
    (len_crc,) = struct.unpack_from("<I", head, 8)
    if check_crc and masked_crc32c(head[:8]) != len_crc:
        raise TFRecordError(path, "bad CRC32C of the record length", "bad_crc", pos, index)
    if pos + HEADER_BYTES + length + FOOTER_BYTES > size:
        raise TFRecordError(
            path,
            f"truncated record: length {length} runs past the end of the file ({size} bytes)",
            "truncated_tfrecord",
            pos,
            index,
        )
    return length


def _read_record(f: BinaryIO, path: Path, pos: int, size: int, check_crc: bool, index: int) -> TFRecord:
    """Read the record starting at ``pos`` (the file is positioned there) and check its CRCs."""
    length = _read_length(f, path, pos, size, check_crc, index)
    payload = f.read(length)
    tail = f.read(FOOTER_BYTES)
    if len(payload) != length or len(tail) != FOOTER_BYTES:
        raise TFRecordError(path, "file ended inside a record", "truncated_tfrecord", pos, index)
    error = None
    if check_crc and masked_crc32c(payload) != struct.unpack("<I", tail)[0]:
        error = TFRecordError(path, "bad CRC32C of the record payload", "bad_crc", pos, index)
    return TFRecord(index, pos, payload, error)
