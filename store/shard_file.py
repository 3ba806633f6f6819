"""One shard file: its name, its header and its data records (decoded outer maps).

The first record is a header (``k: "h"``: site, day, tz, closed, compacted).
A closed day's header is its integrity record, written at close: the number
of data records of the compacted day (``compacted``), their framed bytes
(``data_bytes``) and the SHA-256 of their payloads in order (``digest``). A
closed day holding fewer of them, or others, is damage (`ShardFile.damage`),
never a crash's torn tail: records are only appended after them (late
records), so a crash can only tear what follows.
Every other record is one part of one message: a detection batch or a
coverage report, split at local midnight when it spans two days (the parts of
a message share its (robot, seq) and carry ``p``/``np``), or a tombstone
(``k: "r"``) for a seq that ingest rejected. The wire bytes of the part are
kept verbatim (``w``).
"""

from __future__ import annotations

import hashlib
import os
import stat
from collections.abc import Iterable, Iterator
from datetime import date
from pathlib import Path
from typing import Any

from whyte.formats.wire import WireError, decode
from whyte.store.day_summary import DayState
from whyte.store.errors import CorruptShard, StoreError
from whyte.store.framing import FRAME, MAX_RECORD_BYTES, scan_file, unpack_record

__all__ = [
    "FORMAT_VERSION",
    "SUFFIX",
    "ShardFile",
    "check_data_record",
    "check_header",
    "check_wire",
    "closed_integrity",
    "header_mismatch",
    "load_state",
    "parse_day",
    "read_record",
    "shard_paths",
]

FORMAT_VERSION = 1
SUFFIX = ".shard"


def parse_day(text: str) -> date:
    try:
        return date.fromisoformat(text)
    except (TypeError, ValueError):
        raise StoreError(f"bad day {text!r}: expected YYYY-MM-DD") from None


def shard_paths(directory: Path) -> list[Path]:
    """The shard files of a site directory, sorted; StoreError for anything named like a
    shard that is not a regular file (a directory, a link, a device): never read as one."""
    found = []
    for path in directory.iterdir():
        if path.suffix != SUFFIX:
            continue
        if not stat.S_ISREG(path.lstat().st_mode):
            raise StoreError(f"{path} is named like a shard but is not a regular file: move it")
        found.append(path)
    return sorted(found)


def check_data_record(record: dict[str, Any]) -> None:
    kind = record.get("k")
    if kind not in ("d", "c", "r"):
        raise CorruptShard(f"unknown record kind {kind!r}")
    if not isinstance(record.get("robot"), str) or not isinstance(record.get("seq"), int):
        raise CorruptShard("record without robot/seq")
    if kind != "r" and not (
        isinstance(record.get("w"), bytes)
        and isinstance(record.get("p"), int)
        and isinstance(record.get("np"), int)
        and isinstance(record.get("t0"), int | float)
        and isinstance(record.get("t1"), int | float)
    ):
        raise CorruptShard("data record without wire bytes, part or span")
    if kind == "d" and not isinstance(record.get("n"), int):
        raise CorruptShard("detection record without n")


def check_header(record: dict[str, Any]) -> None:
    if record.get("v") != FORMAT_VERSION:
        raise CorruptShard(f"shard format version {record.get('v')!r}, expected {FORMAT_VERSION}")


def read_record(payload: bytes | memoryview, max_bytes: int = MAX_RECORD_BYTES) -> dict[str, Any]:
    """One record's map, checked as a header or a data record; CorruptShard (only) if neither."""
    record = unpack_record(payload, max_bytes)
    if record["k"] == "h":
        check_header(record)
    else:
        check_data_record(record)
    return record


class ShardFile:
    """Reads one shard: its header and its records (decoded outer maps)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.scan, self._fd = scan_file(path)
        self.header: dict[str, Any] | None = None
        self.problems: list[str] = []

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def payload(self, offset: int, length: int) -> bytes:
        return os.pread(self._fd, length, offset + FRAME.size)

    def records(self) -> Iterator[tuple[int, int, dict[str, Any]]]:
        """(offset, length, record) of every data record; the header is taken aside.

        Once all are read, a closed day that does not match its integrity
        record is one more problem."""
        self.problems = []
        closed = _ClosedCheck()
        for i, (offset, length) in enumerate(self.scan.records):
            try:
                payload = self.payload(offset, length)
                record = read_record(payload)
                if record["k"] == "h":
                    self._take_header(record, i)
                    closed = _ClosedCheck(record)
                    continue
            except CorruptShard as exc:
                self.problems.append(f"record at byte {offset}: {exc.reason}")
                continue
            if self.header is None and i == 0:
                self.problems.append("the first record is not a shard header")
            closed.add(payload, FRAME.size + length)
            yield offset, length, record
        self.problems.extend(closed.problems())

    def damage(self) -> list[str]:
        """What of this shard could not be read (call after `records()`); [] if healthy.

        A torn last record is not damage: it is what a crash leaves behind.
        """
        found = list(self.scan.bad)
        if self.scan.corrupt_tail:
            found.append(self.scan.corrupt_tail)
        found.extend(self.problems)
        if self.header is None and self.scan.records and not any("header" in p for p in found):
            found.append("no readable shard header")
        return found

    def _take_header(self, record: dict[str, Any], index: int) -> None:
        if index != 0:
            raise CorruptShard("a second header record")
        self.header = record


def closed_integrity(payloads: Iterable[bytes]) -> dict[str, Any]:
    """The integrity record of a closed day: its data records' count, framed bytes, digest."""
    digest, count, size = hashlib.sha256(), 0, 0
    for payload in payloads:
        digest.update(payload)
        count += 1
        size += FRAME.size + len(payload)
    return {"compacted": count, "data_bytes": size, "digest": digest.hexdigest()}


class _ClosedCheck:
    """Matches the first data records of a closed day against its header's integrity record."""

    def __init__(self, header: dict[str, Any] | None = None) -> None:
        header = header or {}
        self.closed = bool(header.get("closed"))
        self.expected = header.get("compacted", -1)
        self.expected_bytes = header.get("data_bytes")
        self.expected_digest = header.get("digest")
        self.digest, self.count, self.bytes = hashlib.sha256(), 0, 0

    def add(self, payload: bytes, framed: int) -> None:
        if self.closed and isinstance(self.expected, int) and self.count < self.expected:
            self.digest.update(payload)
            self.count += 1
            self.bytes += framed

    def problems(self) -> list[str]:
        if not (self.closed and isinstance(self.expected, int) and self.expected >= 0):
            return []
        if self.count < self.expected:
            return [
                f"closed day cut short: {self.count} of the {self.expected} records written "
                "at close are there (not a crash's torn tail: a closed day is never appended "
                "to mid-record)"
            ]
        if self.expected_bytes is not None and self.bytes != self.expected_bytes:
            return [
                f"closed day holds {self.bytes} bytes of records, {self.expected_bytes} at close"
            ]
        if self.expected_digest is not None and self.digest.hexdigest() != self.expected_digest:
            return ["closed day's records do not match the digest written at close"]
        return []


def header_mismatch(header: dict[str, Any], path: Path, site: str) -> list[str]:
    problems = []
    if header.get("site") != site:
        problems.append(f"header site {header.get('site')!r} is not {site!r}")
    if header.get("day") != path.stem:
        problems.append(f"header day {header.get('day')!r} does not match the file name")
    return problems


def check_wire(record: dict[str, Any], offset: int) -> list[str]:
    if record["k"] == "r":
        return []
    try:
        decode(record["w"], max_bytes=MAX_RECORD_BYTES)
    except WireError as exc:
        return [f"record at byte {offset}: bad wire bytes: {exc.reason}"]
    return []


def load_state(path: Path) -> tuple[DayState, ShardFile]:
    shard = ShardFile(path)
    state = DayState(parse_day(path.stem), path)
    try:
        for _offset, length, record in shard.records():
            state.count(record, FRAME.size + length)
        if shard.header is not None:
            state.closed = bool(shard.header.get("closed"))
            state.compacted = int(shard.header.get("compacted", -1))
        state.bytes = shard.scan.size
    finally:
        shard.close()
    return state, shard
