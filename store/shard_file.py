"""One shard file: its name, its header and its data records (decoded outer maps).

The first record is a header (``k: "h"``: site, day, tz, closed, compacted).
Every other record is one part of one message: a detection batch or a
coverage report, split at local midnight when it spans two days (the parts of
a message share its (robot, seq) and carry ``p``/``np``), or a tombstone
(``k: "r"``) for a seq that ingest rejected. The wire bytes of the part are
kept verbatim (``w``).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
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
    "header_mismatch",
    "load_state",
    "parse_day",
    "read_record",
]

FORMAT_VERSION = 1
SUFFIX = ".shard"


def parse_day(text: str) -> date:
    try:
        return date.fromisoformat(text)
    except (TypeError, ValueError):
        raise StoreError(f"bad day {text!r}: expected YYYY-MM-DD") from None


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
        """(offset, length, record) of every data record; the header is taken aside."""
        self.problems = []
        for i, (offset, length) in enumerate(self.scan.records):
            try:
                record = read_record(self.payload(offset, length))
                if record["k"] == "h":
                    self._take_header(record, i)
                    continue
            except CorruptShard as exc:
                self.problems.append(f"record at byte {offset}: {exc.reason}")
                continue
            if self.header is None and i == 0:
                self.problems.append("the first record is not a shard header")
            yield offset, length, record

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
