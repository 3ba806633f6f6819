"""``whyte/deadletter/1``: the file of refused messages (`DeadLetter`, `DeadLetters`).

One append-only msgpack stream per process and UTC day,
``<directory>/<YYYY-MM-DD>-<host>-<pid>.deadletters``; each record is a map
``{"schema", "time", "key", "reason", "robot", "seq", "raw_len", "raw"}``
holding the (cut) raw bytes of one rejected message, why, and whose it was
when known. Records written before the ``schema`` field existed read as
version 1. `decode` raises `DataError` (only); `read_dead_letters` skips
what does not decode (a torn last record, damage).
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from whyte.core.bounded_msgpack import Bounds, pack, unpack_map
from whyte.core.errors import DataError, Rejected
from whyte.core.settings import IngestSettings
from whyte.formats import fields
from whyte.formats.detections import MAX_BYTES as MAX_RAW_BYTES
from whyte.formats.fields import MAX_NAME_LEN, MAX_SEQ

__all__ = [
    "MAX_BYTES",
    "NAME",
    "SCHEMA",
    "VERSIONS",
    "DeadLetter",
    "DeadLetters",
    "decode",
    "encode",
    "read_dead_letters",
]

NAME = "whyte/deadletter"
VERSION = 1
VERSIONS = (1,)
SCHEMA = f"{NAME}/{VERSION}"
MAX_KEY = 512
MAX_REASON = 1024
MAX_BYTES = MAX_RAW_BYTES + 8192  # the raw bytes (at most a whole message), key and reason
KEYS = ("schema", "time", "key", "reason", "robot", "seq", "raw_len", "raw")
BOUNDS = Bounds(MAX_BYTES, max_str_len=4 * MAX_REASON)


@dataclass(frozen=True)
class DeadLetter:
    """One refused message: when (Unix s), on which key, why, whose, and its first bytes."""

    time: float
    key: str
    reason: str
    robot: str | None
    seq: int | None
    raw_len: int
    raw: bytes
    version: int = VERSION


def letter_of(raw: bytes, rejected: Rejected, key: str, now: float, max_raw: int) -> DeadLetter:
    """The dead letter of `raw`, refused for `rejected`, cut to the bounds of the format."""
    return DeadLetter(
        time=float(now),
        key=str(key)[:MAX_KEY],
        reason=rejected.reason[:MAX_REASON],
        robot=rejected.robot[:MAX_NAME_LEN] if rejected.robot else None,
        seq=rejected.seq,
        raw_len=len(raw),
        raw=bytes(raw[: min(max_raw, MAX_RAW_BYTES)]),
    )


def encode(letter: DeadLetter) -> bytes:
    doc: dict[str, Any] = {
        "schema": fields.schema_to_write(NAME, letter.version, VERSIONS, DataError),
        "time": letter.time,
        "key": letter.key,
        "reason": letter.reason,
        "robot": letter.robot,
        "seq": letter.seq,
        "raw_len": letter.raw_len,
        "raw": letter.raw,
    }
    return pack(doc, DataError)


def decode(data: bytes, max_bytes: int = MAX_BYTES) -> DeadLetter:
    """A dead letter from bytes; raises DataError (only) on anything malformed."""
    bounds = Bounds(max_bytes, BOUNDS.max_str_len)
    return from_map(unpack_map(data, bounds, DataError, "dead letter"))


def from_map(doc: dict[str, Any]) -> DeadLetter:
    version = 1  # no schema: written before the field existed
    if "schema" in doc:
        _, version = fields.schema_version(doc, {NAME: VERSIONS}, DataError)
    fields.only_keys(doc, KEYS, DataError)
    raw, robot, seq = doc.get("raw"), doc.get("robot"), doc.get("seq")
    if not isinstance(raw, bytes):
        raise DataError(f"raw must be bin, got {fields.show(raw)}")
    return DeadLetter(
        time=fields.number(doc, "time", DataError),
        key=fields.text(doc, "key", MAX_KEY, DataError),
        reason=fields.text(doc, "reason", MAX_REASON, DataError),
        robot=None if robot is None else fields.name(doc, "robot", DataError),
        seq=None if seq is None else fields.integer(doc, "seq", 0, MAX_SEQ, DataError),
        raw_len=fields.integer(doc, "raw_len", len(raw), MAX_SEQ, DataError),
        raw=raw,
        version=version,
    )


class DeadLetters:
    """Append-only dead-letter files: one record per rejected message.

    Files are ``<directory>/<YYYY-MM-DD>-<host>-<pid>.deadletters`` (UTC day),
    so several ingest processes never share a file. `raw` is cut to
    `max_raw_bytes`. After `max_total_bytes` written by this object, further
    letters are counted in `dropped` but not written (disk stays bounded).
    Each record is written with one ``write`` and flushed (not fsynced).
    """

    def __init__(
        self,
        directory: Path,
        max_raw_bytes: int = 65_536,
        max_total_bytes: int = 256 * 1024 * 1024,
        ident: str | None = None,
    ) -> None:
        self.directory = Path(directory)
        self.max_raw_bytes = int(max_raw_bytes)
        self.max_total_bytes = int(max_total_bytes)
        self.ident = ident or f"{socket.gethostname()}-{os.getpid()}"
        self.recorded = 0
        self.dropped = 0
        self.bytes_written = 0

    @classmethod
    def from_settings(cls, ingest: IngestSettings, ident: str | None = None) -> DeadLetters:
        """The dead letters of ingest as the `[ingest] dead_letter_*` settings say."""
        return cls(
            Path(ingest.dead_letter_dir),
            max_raw_bytes=ingest.dead_letter_max_raw_bytes,
            max_total_bytes=ingest.dead_letter_max_total_bytes,
            ident=ident,
        )

    def record(self, raw: bytes, rejected: Rejected, key: str, now: float | None = None) -> None:
        """Write one dead letter (or count it in `dropped` when the byte budget is spent)."""
        now = time.time() if now is None else float(now)
        packed = encode(letter_of(raw, rejected, key, now, self.max_raw_bytes))
        if self.bytes_written + len(packed) > self.max_total_bytes:
            self.dropped += 1
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        day = time.strftime("%Y-%m-%d", time.gmtime(now))
        path = self.directory / f"{day}-{self.ident}.deadletters"
        with open(path, "ab") as handle:
            handle.write(packed)
        self.bytes_written += len(packed)
        self.recorded += 1


def read_dead_letters(directory: Path) -> Iterator[DeadLetter]:
    """Every readable dead letter under `directory`, file by file."""
    for path in sorted(Path(directory).glob("*.deadletters")):
        yield from _read_file(path)


def _read_file(path: Path) -> Iterator[DeadLetter]:
    unpacker = msgpack.Unpacker(
        raw=False,
        strict_map_key=True,
        max_buffer_size=MAX_BYTES,
        max_str_len=BOUNDS.max_str_len,
        max_array_len=BOUNDS.max_array_len,
        max_map_len=BOUNDS.max_map_len,
        max_ext_len=0,
    )
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            unpacker.feed(chunk)
            for doc in unpacker:
                if isinstance(doc, dict):
                    yield from _readable(doc)


def _readable(doc: dict[str, Any]) -> Iterator[DeadLetter]:
    try:
        yield from_map(doc)
    except DataError:
        return  # a damaged record: the letters around it still read
