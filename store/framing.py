"""Record framing of a shard file and the scan that finds its whole, valid records.

record  = magic "WHR1" (4 bytes) | length u32 LE | crc32(payload) u32 LE | payload
payload = msgpack map (see docs/datapath-formats.md)
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import msgpack

from whyte.core.bounded_msgpack import Bounds, unpack_map
from whyte.store.errors import CorruptShard, StoreError

__all__ = [
    "FRAME",
    "MAGIC",
    "MAX_RECORD_BYTES",
    "Scan",
    "frame",
    "pack_record",
    "scan_file",
    "unpack_record",
]

MAGIC = b"WHR1"
FRAME = struct.Struct("<4sII")  # magic, payload length, crc32 of payload
MAX_RECORD_BYTES = 64 * 1024 * 1024
RECORD_BOUNDS = Bounds(MAX_RECORD_BYTES, max_str_len=1 << 16, max_array_len=64, max_map_len=32)


# -- framing ----------------------------------------------------------------------


def frame(payload: bytes) -> bytes:
    """One framed record: magic | length | crc32 | payload."""
    if len(payload) > MAX_RECORD_BYTES:
        raise StoreError(f"record of {len(payload)} bytes exceeds {MAX_RECORD_BYTES}")
    return FRAME.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload


def pack_record(record: dict[str, Any]) -> bytes:
    return msgpack.packb(record, use_bin_type=True)


def unpack_record(payload: bytes | memoryview, max_bytes: int = MAX_RECORD_BYTES) -> dict[str, Any]:
    """The msgpack map of one record's payload; CorruptShard (only) if it is not one."""
    record = unpack_map(
        payload, replace(RECORD_BOUNDS, max_bytes=max_bytes), CorruptShard, "record"
    )
    if not isinstance(record.get("k"), str):
        raise CorruptShard("record is not a whyte shard record (no kind 'k')")
    return record


@dataclass
class Scan:
    """The outcome of reading one shard file's framing."""

    path: Path
    size: int
    records: list[tuple[int, int]] = field(default_factory=list)  # (offset, payload length)
    valid_end: int = 0  # end of the last whole, valid record
    bad: list[str] = field(default_factory=list)  # mid-file corruption found (skipped)
    tail_torn: bool = True  # what follows valid_end (if anything) is a record cut short

    @property
    def torn_bytes(self) -> int:
        """Bytes of a torn last record (a crash mid-write); 0 when the tail is damage."""
        return self.size - self.valid_end if self.tail_torn else 0

    @property
    def corrupt_tail(self) -> str:
        """Why the bytes after the last whole record are damage, not a torn write; else ''."""
        if self.tail_torn or self.valid_end >= self.size:
            return ""
        return f"bytes {self.valid_end}..{self.size} at the end are not a record cut short"


def _valid_at(fd: int, pos: int, size: int) -> int | None:
    """Payload length of a whole valid record at `pos`, else None."""
    if pos + FRAME.size > size:
        return None
    magic, length, crc = FRAME.unpack(os.pread(fd, FRAME.size, pos))
    if magic != MAGIC or length > MAX_RECORD_BYTES or pos + FRAME.size + length > size:
        return None
    if zlib.crc32(os.pread(fd, length, pos + FRAME.size)) != crc:
        return None
    return length


def scan_file(path: Path) -> tuple[Scan, int]:
    """Walk the framing of a shard; corrupt regions are skipped by resynchronising on MAGIC.

    Returns the scan and an open read-only descriptor (the caller closes it).
    Reads with pread, no mmap: memory stays small whatever the file size.
    """
    fd = os.open(path, os.O_RDONLY)
    size = os.fstat(fd).st_size
    scan = Scan(path, size)
    pos = 0
    while pos < size:
        length = _valid_at(fd, pos, size)
        if length is not None:
            scan.records.append((pos, length))
            pos += FRAME.size + length
            scan.valid_end = pos
            continue
        nxt = _resync(fd, pos + 1, size)
        if nxt is None:  # nothing valid after pos: a torn tail, or damage at the end
            scan.tail_torn = _cut_short(fd, pos, size)
            break
        scan.bad.append(f"bytes {pos}..{nxt} are not a valid record (skipped)")
        pos = nxt
    return scan, fd


def _cut_short(fd: int, pos: int, size: int) -> bool:
    """Whether the bytes from `pos` to the end are the start of a record a crash cut short.

    Records are appended whole, so a crash leaves a prefix of one: the magic
    (or part of it), then a length that runs past the end of the file. Any
    other tail (zeros, a complete frame with a bad checksum) is damage.
    """
    tail = os.pread(fd, FRAME.size, pos)
    if not MAGIC.startswith(tail[: len(MAGIC)]):
        return False
    if len(tail) < FRAME.size:
        return True
    _, length, _ = FRAME.unpack(tail)
    return length <= MAX_RECORD_BYTES and pos + FRAME.size + length > size


def _resync(fd: int, pos: int, size: int, chunk: int = 1 << 20) -> int | None:
    """The next offset >= pos holding a whole valid record, or None."""
    while pos < size:
        block = os.pread(fd, chunk + len(MAGIC) - 1, pos)
        at = block.find(MAGIC)
        while at >= 0:
            if _valid_at(fd, pos + at, size) is not None:
                return pos + at
            at = block.find(MAGIC, at + 1)
        pos += chunk
    return None
