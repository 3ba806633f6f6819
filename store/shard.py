"""Daily shards: append-only, framed, checksummed files of detections and coverage.

One shard per site and local day (the site's time zone):
``<directory>/<site>/<YYYY-MM-DD>.shard``. A shard is a sequence of records::

    record  = magic "WHR1" (4 bytes) | length u32 LE | crc32(payload) u32 LE | payload
    payload = msgpack map (see docs/datapath-formats.md)

The first record is a header (``k: "h"``: site, day, tz, closed, compacted).
Every other record is one part of one message: a detection batch or a
coverage report, split at local midnight when it spans two days (the parts of
a message share its (robot, seq) and carry ``p``/``np``), or a tombstone
(``k: "r"``) for a seq that ingest rejected, so acknowledgements can move past
it. The wire bytes of the part are kept verbatim (``w``): raw detections are
what is stored, always.

`ShardStore` is the engine of ``whyte-store serve`` (no zenoh here): it
recovers on open (truncates a torn tail, rebuilds the (robot, seq) index),
de-duplicates, buffers and syncs by a `SyncPolicy`, reports acks of what is
durable, closes and compacts days. `ShardReader` is the read-only view used
by the CLI (never truncates, takes no lock).
"""

from __future__ import annotations

import fcntl
import os
import struct
import threading
import time
import zlib
from bisect import bisect_right
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import date, datetime, timedelta
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import msgpack
import numpy as np

from whyte.ingest.wire import (
    MAX_ACK_EXTRA,
    Ack,
    CoverageReport,
    DetectionBatch,
    WireError,
    decode,
    encode,
)
from whyte.query.core.errors import DataError

__all__ = [
    "CorruptShard",
    "CoverageSpans",
    "DayData",
    "DayInfo",
    "SeqIndex",
    "ShardReader",
    "ShardStore",
    "StoreError",
    "SyncPolicy",
    "VerifyReport",
]

MAGIC = b"WHR1"
FRAME = struct.Struct("<4sII")  # magic, payload length, crc32 of payload
FORMAT_VERSION = 1
MAX_RECORD_BYTES = 64 * 1024 * 1024
SUFFIX = ".shard"


class StoreError(DataError):
    """A shard, data directory or store configuration problem."""


class CorruptShard(StoreError):
    """Framing or checksum failure inside a shard file."""


@dataclass(frozen=True)
class SyncPolicy:
    """When appended records are written and fsynced: whichever limit is reached first.

    Acks only ever cover flushed (and, with `fsync`, fsynced) data; the store
    process also flushes before it publishes acks and on shutdown.
    """

    every_records: int = 500
    every_bytes: int = 16 * 1024 * 1024
    every_s: float = 0.2
    fsync: bool = True

    @classmethod
    def from_config(cls, config: Any) -> SyncPolicy:
        return cls(
            every_records=int(config["store.sync_every_records"]),
            every_bytes=int(config["store.sync_every_bytes"]),
            every_s=float(config["store.sync_every_s"]),
            fsync=bool(config["store.fsync"]),
        )


# -- the (robot, seq) index -----------------------------------------------------


class SeqIndex:
    """A set of non-negative seqs as a contiguous prefix [0, through] plus sparse runs.

    Memory is O(number of gaps), not O(number of seqs).
    """

    __slots__ = ("_ends", "_starts", "through")

    def __init__(self) -> None:
        self.through = -1
        self._starts: list[int] = []  # runs [start, end] inclusive, sorted, start > through + 1
        self._ends: list[int] = []

    def __contains__(self, seq: int) -> bool:
        if seq <= self.through:
            return True
        i = bisect_right(self._starts, seq) - 1
        return i >= 0 and self._ends[i] >= seq

    def add(self, seq: int) -> bool:
        """Add `seq`; False if it was already present."""
        if seq in self:
            return False
        starts, ends = self._starts, self._ends
        if seq == self.through + 1:
            self.through = seq
            if starts and starts[0] == seq + 1:
                self.through = ends[0]
                del starts[0], ends[0]
            return True
        i = bisect_right(starts, seq)
        left = i > 0 and ends[i - 1] == seq - 1
        right = i < len(starts) and starts[i] == seq + 1
        if left and right:
            ends[i - 1] = ends[i]
            del starts[i], ends[i]
        elif left:
            ends[i - 1] = seq
        elif right:
            starts[i] = seq
        else:
            starts.insert(i, seq)
            ends.insert(i, seq)
        return True

    @property
    def gaps(self) -> int:
        return len(self._starts)

    def extra(self, limit: int = MAX_ACK_EXTRA) -> list[int]:
        """The highest `limit` seqs above the contiguous prefix, ascending.

        The highest, not the lowest: if a gap never fills (a record lost to
        disk corruption, a robot whose counter started high), the seqs a
        publisher still spools are its newest ones, and those are listed.
        """
        out: list[int] = []
        for start, end in zip(reversed(self._starts), reversed(self._ends), strict=True):
            take = min(end - start + 1, limit - len(out))
            out.extend(range(end, end - take, -1))
            if len(out) >= limit:
                break
        out.reverse()
        return out


# -- local days -----------------------------------------------------------------


class LocalDays:
    """Local calendar days of a time zone: day names and their [start, end) in Unix s."""

    def __init__(self, tz: str) -> None:
        try:
            self.zone = ZoneInfo(tz)
        except (ZoneInfoNotFoundError, ValueError) as exc:
            raise StoreError(f"unknown time zone {tz!r}: {exc}") from None
        self.tz = tz
        self._starts: dict[date, float] = {}

    def start(self, day: date) -> float:
        if day not in self._starts:
            midnight = datetime(day.year, day.month, day.day, tzinfo=self.zone)
            self._starts[day] = midnight.timestamp()
        return self._starts[day]

    def end(self, day: date) -> float:
        return self.start(day + timedelta(days=1))

    def day_of(self, t: float) -> date:
        try:
            day = datetime.fromtimestamp(t, self.zone).date()
        except (OverflowError, OSError, ValueError) as exc:
            raise StoreError(f"time {t!r} has no local day: {exc}") from None
        if t < self.start(day):
            day -= timedelta(days=1)
        elif t >= self.end(day):
            day += timedelta(days=1)
        return day


def parse_day(text: str) -> date:
    try:
        return date.fromisoformat(text)
    except (TypeError, ValueError):
        raise StoreError(f"bad day {text!r}: expected YYYY-MM-DD") from None


# -- framing ----------------------------------------------------------------------


def frame(payload: bytes) -> bytes:
    """One framed record: magic | length | crc32 | payload."""
    if len(payload) > MAX_RECORD_BYTES:
        raise StoreError(f"record of {len(payload)} bytes exceeds {MAX_RECORD_BYTES}")
    return FRAME.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload


def _pack(record: dict[str, Any]) -> bytes:
    return msgpack.packb(record, use_bin_type=True)


def _unpack(payload: bytes | memoryview) -> dict[str, Any]:
    try:
        record = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_RECORD_BYTES,
            max_str_len=1 << 16,
            max_array_len=64,
            max_map_len=32,
            max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise CorruptShard(f"record is not msgpack: {exc}") from None
    if not isinstance(record, dict) or not isinstance(record.get("k"), str):
        raise CorruptShard("record is not a whyte shard record")
    return record


@dataclass
class Scan:
    """The outcome of reading one shard file's framing."""

    path: Path
    size: int
    records: list[tuple[int, int]] = field(default_factory=list)  # (offset, payload length)
    valid_end: int = 0  # end of the last whole, valid record
    bad: list[str] = field(default_factory=list)  # mid-file corruption found (skipped)

    @property
    def torn_bytes(self) -> int:
        return self.size - self.valid_end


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
        if nxt is None:
            break  # nothing valid after pos: a torn (or garbage) tail
        scan.bad.append(f"bytes {pos}..{nxt} are not a valid record (skipped)")
        pos = nxt
    return scan, fd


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


# -- per-day summaries and read-back --------------------------------------------------


@dataclass(frozen=True)
class DayInfo:
    day: str
    detections: int
    records: int
    coverage_spans: int
    coverage_s: float  # summed over robots (overlaps between robots counted twice)
    robots: tuple[str, ...]
    closed: bool
    bytes: int
    late_records: int  # appended after the day was closed and compacted (not yet recompacted)
    rejected: int  # tombstones of rejected seqs
    t_min: float | None
    t_max: float | None
    path: str


@dataclass(frozen=True)
class CoverageSpans:
    """Watched spans of one day: robot codes (index into DayData.robots), t0, t1, area (n, 4)."""

    robot: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    area: np.ndarray


@dataclass(frozen=True, eq=False)
class DayData:
    """One day read back, sorted by t. Raw detections always; `expanded` only if asked."""

    day: str
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    confidence: np.ndarray  # NaN where a batch carried none
    robot: np.ndarray  # int32 codes into `robots`
    robots: tuple[str, ...]
    coverage: CoverageSpans
    rejected: int
    expanded: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None  # t, x, y, w
    expand_m: float | None = None
    tz: str = ""  # the time zone the shard was written with

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass(frozen=True)
class VerifyReport:
    path: str
    day: str
    records: int
    bad_regions: list[str]
    torn_bytes: int
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not (self.bad_regions or self.torn_bytes or self.problems)


@dataclass
class _DayState:
    day: date
    path: Path
    closed: bool = False
    compacted: int = -1  # records in the compacted section (after the header); -1 = never
    records: int = 0  # data records (not the header)
    detections: int = 0
    coverage_spans: int = 0
    coverage_s: float = 0.0
    rejected: int = 0
    robots: set[str] = field(default_factory=set)
    t_min: float = float("inf")
    t_max: float = float("-inf")
    bytes: int = 0

    @property
    def late_records(self) -> int:
        return max(0, self.records - self.compacted) if self.closed else 0

    def count(self, record: dict[str, Any], size: int) -> None:
        self.records += 1
        self.bytes += size
        kind = record["k"]
        self.robots.add(record["robot"])
        if kind == "r":
            self.rejected += 1
            return
        if kind == "d":
            self.detections += int(record["n"])
        else:
            self.coverage_spans += 1
            self.coverage_s += float(record["t1"]) - float(record["t0"])
        if kind == "c" or record["n"]:
            self.t_min = min(self.t_min, float(record["t0"]))
            self.t_max = max(self.t_max, float(record["t1"]))

    def info(self) -> DayInfo:
        finite = self.t_min <= self.t_max
        return DayInfo(
            self.day.isoformat(),
            self.detections,
            self.records,
            self.coverage_spans,
            self.coverage_s,
            tuple(sorted(self.robots)),
            self.closed,
            self.bytes,
            self.late_records,
            self.rejected,
            self.t_min if finite else None,
            self.t_max if finite else None,
            str(self.path),
        )


def _check_data_record(record: dict[str, Any]) -> None:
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


class _ShardFile:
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
                record = _unpack(self.payload(offset, length))
                if record["k"] == "h":
                    self._take_header(record, i, offset)
                    continue
                _check_data_record(record)
            except CorruptShard as exc:
                self.problems.append(f"record at byte {offset}: {exc.reason}")
                continue
            if self.header is None and i == 0:
                self.problems.append("the first record is not a shard header")
            yield offset, length, record

    def _take_header(self, record: dict[str, Any], index: int, offset: int) -> None:
        if index != 0:
            raise CorruptShard("a second header record")
        if record.get("v") != FORMAT_VERSION:
            raise CorruptShard(
                f"shard format version {record.get('v')!r}, expected {FORMAT_VERSION}"
            )
        self.header = record


# -- the read-only view -------------------------------------------------------------------


class ShardReader:
    """Read-only view of a site's shards (what `whyte-store ls|verify|export` use)."""

    def __init__(self, directory: Path, site: str, tz: str | None = None) -> None:
        self.root = Path(directory)
        self.site = site
        self.directory = self.root / site
        self.tz = tz

    def paths(self) -> list[Path]:
        if not self.directory.is_dir():
            return []
        return sorted(p for p in self.directory.iterdir() if p.suffix == SUFFIX)

    def _path(self, day: str | date) -> Path:
        day = parse_day(day) if isinstance(day, str) else day
        return self.directory / f"{day.isoformat()}{SUFFIX}"

    def days(self) -> list[DayInfo]:
        return [_load_state(path)[0].info() for path in self.paths()]

    def verify(self) -> list[VerifyReport]:
        reports = []
        for path in self.paths():
            shard = _ShardFile(path)
            try:
                count = 0
                wire_problems: list[str] = []
                for offset, _, record in shard.records():
                    count += 1
                    wire_problems.extend(_check_wire(record, offset))
                problems = list(shard.problems) + wire_problems
                if shard.header is None:
                    problems.append("missing shard header")
                else:
                    problems.extend(_header_mismatch(shard.header, path, self.site))
            finally:
                shard.close()
            reports.append(
                VerifyReport(
                    str(path),
                    path.stem,
                    count,
                    list(shard.scan.bad),
                    shard.scan.torn_bytes,
                    problems,
                )
            )
        return reports

    def read_day(self, day: str | date, expand_m: float | None = None) -> DayData:
        path = self._path(day)
        if not path.exists():
            raise StoreError(f"no shard for day {path.stem} in {self.directory}")
        return _read_day(path, expand_m)


def _header_mismatch(header: dict[str, Any], path: Path, site: str) -> list[str]:
    problems = []
    if header.get("site") != site:
        problems.append(f"header site {header.get('site')!r} is not {site!r}")
    if header.get("day") != path.stem:
        problems.append(f"header day {header.get('day')!r} does not match the file name")
    return problems


def _check_wire(record: dict[str, Any], offset: int) -> list[str]:
    if record["k"] == "r":
        return []
    try:
        decode(record["w"], max_bytes=MAX_RECORD_BYTES)
    except WireError as exc:
        return [f"record at byte {offset}: bad wire bytes: {exc.reason}"]
    return []


def _load_state(path: Path) -> tuple[_DayState, _ShardFile]:
    shard = _ShardFile(path)
    state = _DayState(parse_day(path.stem), path)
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


def _read_day(path: Path, expand_m: float | None) -> DayData:
    return _read_shard(_ShardFile(path), expand_m)


def _read_shard(shard: _ShardFile, expand_m: float | None) -> DayData:
    path = shard.path
    robots: dict[str, int] = {}
    columns: dict[str, list[np.ndarray]] = {"t": [], "x": [], "y": [], "c": [], "r": []}
    spans: list[tuple[int, float, float, tuple[float, ...]]] = []
    rejected = 0
    try:
        for _, _, record in shard.records():
            code = robots.setdefault(record["robot"], len(robots))
            if record["k"] == "r":
                rejected += 1
                continue
            msg = decode(record["w"], max_bytes=MAX_RECORD_BYTES)
            if isinstance(msg, DetectionBatch):
                _add_columns(columns, msg, code)
            elif isinstance(msg, CoverageReport):
                spans.append((code, msg.t0, msg.t1, msg.area))
    except WireError as exc:
        raise CorruptShard(f"{path}: bad wire bytes in a record: {exc.reason}") from None
    finally:
        shard.close()
    tz = str(shard.header.get("tz", "")) if shard.header else ""
    return _day_data(path.stem, columns, robots, spans, rejected, expand_m, tz)


def _add_columns(columns: dict[str, list[np.ndarray]], msg: DetectionBatch, code: int) -> None:
    n = len(msg)
    columns["t"].append(msg.t)
    columns["x"].append(msg.x)
    columns["y"].append(msg.y)
    columns["c"].append(msg.confidence if msg.confidence is not None else np.full(n, np.nan))
    columns["r"].append(np.full(n, code, dtype=np.int32))


def _day_data(
    day: str,
    columns: dict[str, list[np.ndarray]],
    robots: dict[str, int],
    spans: list[tuple[int, float, float, tuple[float, ...]]],
    rejected: int,
    expand_m: float | None,
    tz: str,
) -> DayData:
    empty = {
        "t": np.empty(0),
        "x": np.empty(0),
        "y": np.empty(0),
        "c": np.empty(0),
        "r": np.empty(0, np.int32),
    }
    arrays = {k: np.concatenate(v) if v else empty[k] for k, v in columns.items()}
    order = np.argsort(arrays["t"], kind="stable")
    arrays = {k: v[order] for k, v in arrays.items()}
    spans.sort(key=lambda s: (s[1], s[0]))
    coverage = CoverageSpans(
        np.array([s[0] for s in spans], dtype=np.int32),
        np.array([s[1] for s in spans], dtype=float),
        np.array([s[2] for s in spans], dtype=float),
        np.array([s[3] for s in spans], dtype=float).reshape(-1, 4),
    )
    expanded = None
    if expand_m is not None:
        expanded = _expand(arrays["t"], arrays["x"], arrays["y"], float(expand_m))
    return DayData(
        day,
        arrays["t"],
        arrays["x"],
        arrays["y"],
        arrays["c"],
        arrays["r"],
        tuple(robots),
        coverage,
        rejected,
        expanded,
        None if expand_m is None else float(expand_m),
        tz,
    )


def _expand(t: np.ndarray, x: np.ndarray, y: np.ndarray, diameter_m: float):
    try:
        from whyte.store.expansion import expand
    except ImportError as exc:
        raise StoreError(f"neighbourhood expansion is not available: {exc}") from None
    try:
        return expand(t, x, y, None, diameter_m=diameter_m)
    except ValueError as exc:
        raise StoreError(f"cannot expand by {diameter_m} m: {exc}") from None


# -- the engine ---------------------------------------------------------------------------


class ShardStore:
    """Append-only daily shards with de-duplication by (robot, seq), acks and day closing.

    Thread-safe (one lock). Only one ShardStore may hold a data directory at a
    time (an flock on ``<directory>/<site>/.lock``). Use as a context manager
    or call `close()`, which flushes.
    """

    def __init__(
        self,
        directory: Path,
        site: str,
        tz: str,
        sync: SyncPolicy | None = None,
        grace_s: float = 3600.0,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.root = Path(directory)
        self.site = site
        self.directory = self.root / site
        self.days_of = LocalDays(tz)
        self.tz = tz
        self.sync = sync or SyncPolicy()
        self.grace_s = float(grace_s)
        self._clock = clock
        self._wall_clock = wall_clock
        self._lock = threading.RLock()
        self._seen: dict[str, SeqIndex] = {}  # appended (flushed or not): de-duplication
        self._durable: dict[str, SeqIndex] = {}  # flushed: acks
        self._partial: dict[tuple[str, int], tuple[int, set[int]]] = {}  # (robot, seq) -> parts
        self._pending: list[tuple[str, int]] = []
        self._buffers: dict[date, bytearray] = {}
        self._buffered_records = 0
        self._buffered_bytes = 0
        self._first_buffered_at: float | None = None
        self._fds: dict[date, int] = {}
        self._states: dict[date, _DayState] = {}
        self._new_files = False
        self._unsynced: set[date] = set()  # days written since the last fsync
        self._failed = ""  # set by an fsync error: the store must be restarted
        self.event_time_max: float | None = None
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "appended",
                "appended_detections",
                "duplicates",
                "records",
                "flushes",
                "fsyncs",
                "late_records",
                "tombstones",
                "torn_bytes_truncated",
                "corrupt_regions",
                "unreadable_records",
                "days_closed",
                "compactions",
                "headers_repaired",
                "flush_errors",
            ),
            0,
        )
        self.last_error = ""
        self._lock_fd = self._take_lock()
        try:
            self._recover()
        except BaseException:
            os.close(self._lock_fd)
            raise

    # -- opening and recovery -----------------------------------------------------------
    def _take_lock(self) -> int:
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.directory / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"cannot use data directory {self.directory}: {exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            busy = f"data directory {self.directory} is in use by another store"
            raise StoreError(busy) from None
        return fd

    def _recover(self) -> None:
        for stale in self.directory.glob(f"*{SUFFIX}.tmp"):
            stale.unlink()  # an interrupted compaction: the original is intact
        for path in sorted(p for p in self.directory.iterdir() if p.suffix == SUFFIX):
            self._recover_file(path)
        ends = [state.t_max for state in self._states.values() if state.t_max > float("-inf")]
        self.event_time_max = max(ends) if ends else None

    def _recover_file(self, path: Path) -> None:
        state = _DayState(parse_day(path.stem), path)
        shard = _ShardFile(path)
        if not shard.scan.records:  # torn before its header was whole: nothing to keep
            shard.close()
            self.counters["torn_bytes_truncated"] += shard.scan.size
            path.unlink()
            return
        try:
            indexed: list[tuple[str, int, int, int]] = []
            spans: list[tuple[int, int]] = []
            for offset, length, record in shard.records():
                state.count(record, FRAME.size + length)
                spans.append((offset, length))
                indexed.append(
                    (
                        record["robot"],
                        record["seq"],
                        int(record.get("p", 0)),
                        int(record.get("np", 1)),
                    )
                )
            bad_regions, unreadable = len(shard.scan.bad), len(shard.problems)
            if shard.header is None:  # header lost to corruption: write a fresh one
                header = self._header(state.day, closed=False, compacted=-1)
                _rewrite(path, shard, header, spans)
                self.counters["headers_repaired"] += 1
                shard.close()
                shard = _ShardFile(path)
                list(shard.records())
            self._check_header(shard, path)
            for ident in indexed:
                self._index(*ident)
        finally:
            shard.close()
        self.counters["corrupt_regions"] += bad_regions
        self.counters["unreadable_records"] += unreadable
        if shard.scan.torn_bytes:
            with open(path, "r+b") as handle:
                handle.truncate(shard.scan.valid_end)
                os.fsync(handle.fileno())
            self.counters["torn_bytes_truncated"] += shard.scan.torn_bytes
        with open(path, "rb") as handle:
            os.fsync(handle.fileno())  # what survived a kill is made durable before acking it
        assert shard.header is not None
        state.closed = bool(shard.header.get("closed"))
        state.compacted = int(shard.header.get("compacted", -1))
        state.bytes = shard.scan.valid_end
        self._states[state.day] = state

    def _check_header(self, shard: _ShardFile, path: Path) -> None:
        if shard.header is None:
            raise CorruptShard(f"{path}: no valid shard header")
        problems = _header_mismatch(shard.header, path, self.site)
        if shard.header.get("tz") != self.tz:
            problems.append(
                f"written with time zone {shard.header.get('tz')!r}, "
                f"the store is configured with {self.tz!r}"
            )
        if problems:
            raise StoreError(f"{path}: " + "; ".join(problems))

    def _index(self, robot: str, seq: int, part: int, parts: int) -> None:
        if parts > 1:
            key = (robot, seq)
            _, have = self._partial.setdefault(key, (parts, set()))
            have.add(part)
            if len(have) < parts:
                return
            del self._partial[key]
        self._seen.setdefault(robot, SeqIndex()).add(seq)
        self._durable.setdefault(robot, SeqIndex()).add(seq)

    # -- appending ------------------------------------------------------------------------
    def append(
        self, msg: DetectionBatch | CoverageReport, receive_time: float | None = None
    ) -> bool:
        """Buffer one message; False (and counted) if its (robot, seq) is already stored.

        A message spanning local midnight is split into one part per day; all
        parts share (robot, seq). A detection batch with no detections goes
        to the day of its receive time.
        """
        if not isinstance(msg, DetectionBatch | CoverageReport):
            raise StoreError(f"cannot store a {type(msg).__name__}")
        if msg.site != self.site:
            raise StoreError(f"message of site {msg.site!r} given to the store of {self.site!r}")
        with self._lock:
            seen = self._seen.setdefault(msg.robot, SeqIndex())
            if msg.seq in seen:
                self.counters["duplicates"] += 1
                return False
            self._make_room()
            rt = self._wall_clock() if receive_time is None else float(receive_time)
            parts = self._split(msg, rt)
            self._write_parts(msg, parts, rt)
            seen.add(msg.seq)
            self._pending.append((msg.robot, msg.seq))
            self.counters["appended"] += 1
            if isinstance(msg, DetectionBatch):
                self.counters["appended_detections"] += len(msg)
            self._flush_after_append()
            return True

    def append_rejected(
        self, robot: str, seq: int, reason: str, receive_time: float | None = None
    ) -> bool:
        """Store a tombstone for a seq that ingest rejected, so acks can move past it."""
        with self._lock:
            seen = self._seen.setdefault(robot, SeqIndex())
            if seq in seen:
                self.counters["duplicates"] += 1
                return False
            self._make_room()
            rt = self._wall_clock() if receive_time is None else float(receive_time)
            record = {"k": "r", "rt": rt, "robot": robot, "seq": int(seq), "why": str(reason)[:512]}
            # a rejected message has no trusted event time: file it with the stream's latest
            # day (a replay of the past must not open a shard for today)
            when = self.event_time_max if self.event_time_max is not None else rt
            self._buffer(self.days_of.day_of(when), record)
            seen.add(seq)
            self._pending.append((robot, seq))
            self.counters["tombstones"] += 1
            self._flush_after_append()
            return True

    def _make_room(self) -> None:
        """Refuse (StoreError) a new message while writes fail and the buffers are full."""
        if self._failed:
            raise StoreError(self._failed)
        if self._buffered_bytes >= 4 * self.sync.every_bytes:
            self.flush()  # raises while the disk is still full: the message is not taken

    def _flush_after_append(self) -> None:
        """The message is buffered either way; a failing flush is retried later."""
        try:
            self._flush_if_due()
        except StoreError as exc:
            self.counters["flush_errors"] += 1
            self.last_error = exc.reason
            if self._failed:
                raise

    def _split(
        self, msg: DetectionBatch | CoverageReport, rt: float
    ) -> list[tuple[date, DetectionBatch | CoverageReport]]:
        if isinstance(msg, CoverageReport):
            return self._split_span(msg)
        if len(msg) == 0:
            return [(self.days_of.day_of(rt), msg)]
        t_lo, t_hi = float(msg.t.min()), float(msg.t.max())
        first = self.days_of.day_of(t_lo)
        if t_hi < self.days_of.end(first):
            return [(first, msg)]
        days = [first]
        while self.days_of.end(days[-1]) <= t_hi:
            days.append(days[-1] + timedelta(days=1))
        starts = np.array([self.days_of.start(d) for d in days[1:]])
        which = np.searchsorted(starts, msg.t, side="right")
        parts = []
        for k, day in enumerate(days):
            keep = which == k
            if keep.any():
                conf = None if msg.confidence is None else msg.confidence[keep]
                parts.append(
                    (
                        day,
                        DetectionBatch(
                            msg.site,
                            msg.robot,
                            msg.frame,
                            msg.seq,
                            msg.t[keep],
                            msg.x[keep],
                            msg.y[keep],
                            conf,
                        ),
                    )
                )
        return parts

    def _split_span(self, msg: CoverageReport) -> list[tuple[date, CoverageReport]]:
        day = self.days_of.day_of(msg.t0)
        parts = []
        t0 = msg.t0
        while True:
            end = self.days_of.end(day)
            t1 = min(msg.t1, end)
            if t1 > t0 or not parts:
                parts.append((day, CoverageReport(msg.site, msg.robot, msg.seq, t0, t1, msg.area)))
            if msg.t1 <= end:
                return parts
            day, t0 = day + timedelta(days=1), end

    def _write_parts(
        self,
        msg: DetectionBatch | CoverageReport,
        parts: list[tuple[date, DetectionBatch | CoverageReport]],
        rt: float,
    ) -> None:
        key = (msg.robot, msg.seq)
        have = self._partial.pop(key, (len(parts), set()))[1]
        kind = "d" if isinstance(msg, DetectionBatch) else "c"
        for i, (day, part) in enumerate(parts):
            if i in have:
                continue  # written before a crash; the replay completes the message
            if isinstance(part, DetectionBatch):
                n = len(part)
                t0, t1 = (float(part.t.min()), float(part.t.max())) if n else (rt, rt)
            else:
                n, t0, t1 = 0, part.t0, part.t1
            record = {
                "k": kind,
                "rt": rt,
                "robot": msg.robot,
                "seq": int(msg.seq),
                "p": i,
                "np": len(parts),
                "n": n,
                "t0": t0,
                "t1": t1,
                "w": encode(part),
            }
            self._buffer(day, record)
            if n or kind == "c":
                self.event_time_max = (
                    t1 if self.event_time_max is None else max(self.event_time_max, t1)
                )

    def _buffer(self, day: date, record: dict[str, Any]) -> None:
        state = self._states.get(day)
        if state is None:
            state = self._new_day(day)
        if state.closed:
            self.counters["late_records"] += 1
        data = frame(_pack(record))
        self._buffers.setdefault(day, bytearray()).extend(data)
        state.count(record, len(data))
        self._buffered_records += 1
        self._buffered_bytes += len(data)
        self.counters["records"] += 1
        if self._first_buffered_at is None:
            self._first_buffered_at = self._clock()

    def _new_day(self, day: date) -> _DayState:
        path = self.directory / f"{day.isoformat()}{SUFFIX}"
        state = _DayState(day, path)
        header = frame(_pack(self._header(day, closed=False, compacted=-1)))
        self._buffers.setdefault(day, bytearray()).extend(header)
        state.bytes = len(header)
        self._states[day] = state
        return state

    def _header(self, day: date, closed: bool, compacted: int) -> dict[str, Any]:
        return {
            "k": "h",
            "v": FORMAT_VERSION,
            "site": self.site,
            "day": day.isoformat(),
            "tz": self.tz,
            "closed": closed,
            "compacted": compacted,
            "written": self._wall_clock(),
        }

    # -- flushing and acks -------------------------------------------------------------------
    def _flush_if_due(self) -> None:
        if (
            self._buffered_records >= self.sync.every_records
            or (self._buffered_bytes >= self.sync.every_bytes)
            or (
                self._first_buffered_at is not None
                and self._clock() - self._first_buffered_at >= self.sync.every_s
            )
        ):
            self.flush()

    def flush_if_due(self) -> bool:
        """Flush if the sync policy says so (call this from a timer); True if flushed."""
        with self._lock:
            before = self.counters["flushes"]
            if self._buffers:
                self._flush_if_due()
            return self.counters["flushes"] != before

    def flush(self) -> None:
        """Write every buffered record and fsync (per policy); then acks cover them.

        A write error (disk full) raises StoreError and keeps what was not
        written for the next flush, which continues exactly where the write
        stopped. An fsync error is final: the page cache can no longer be
        trusted, every later flush raises, and the process should restart
        (recovery then reads what really is on disk).
        """
        with self._lock:
            if self._failed:
                raise StoreError(self._failed)
            if not (self._buffers or self._pending or self._unsynced):
                return
            try:
                for day in list(self._buffers):
                    _write_all(self._fd(day), self._buffers[day])
                    del self._buffers[day]
                    self._unsynced.add(day)
            except OSError as exc:
                self._buffered_bytes = sum(len(b) for b in self._buffers.values())
                raise StoreError(f"cannot write shards in {self.directory}: {exc}") from None
            if self.sync.fsync:
                self._sync_written()
            self._unsynced.clear()
            self._buffered_records = self._buffered_bytes = 0
            self._first_buffered_at = None
            for robot, seq in self._pending:
                self._durable.setdefault(robot, SeqIndex()).add(seq)
            self._pending.clear()
            self.counters["flushes"] += 1

    def _sync_written(self) -> None:
        try:
            for day in sorted(self._unsynced):
                os.fsync(self._fds[day])
                self.counters["fsyncs"] += 1
            if self._new_files:
                _fsync_dir(self.directory)
                self._new_files = False
        except OSError as exc:
            self._failed = f"fsync failed in {self.directory} ({exc}); restart the store"
            raise StoreError(self._failed) from None

    def _fd(self, day: date) -> int:
        fd = self._fds.get(day)
        if fd is None:
            path = self._states[day].path
            self._new_files |= not path.exists()
            try:
                fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            except OSError as exc:
                raise StoreError(f"cannot open shard {path}: {exc}") from None
            self._fds[day] = fd
        return fd

    def acks(self) -> dict[str, Ack]:
        """Per robot, what is durably stored (flushed data only)."""
        with self._lock:
            return {
                robot: Ack(self.site, robot, index.through, index.extra())
                for robot, index in sorted(self._durable.items())
            }

    def ack(self, robot: str) -> Ack:
        with self._lock:
            index = self._durable.get(robot) or SeqIndex()
            return Ack(self.site, robot, index.through, index.extra())

    # -- closing and compaction ------------------------------------------------------------
    def close_days_before(self, event_time: float | None = None) -> list[str]:
        """Close (and compact) every day whose local end + grace is <= `event_time`.

        `event_time` defaults to the latest event time appended. Days closed
        earlier that received late records are compacted again whenever another
        day closes (so a straggler costs one rewrite, not one per late batch);
        only the newly closed days are returned.
        """
        with self._lock:
            if event_time is None:
                event_time = self.event_time_max
            if event_time is None:
                return []
            ended = [
                day
                for day, state in sorted(self._states.items())
                if self.days_of.end(day) + self.grace_s <= event_time
            ]
            closing = [day for day in ended if not self._states[day].closed]
            if not closing:  # late records wait for the next close (one rewrite, not one each)
                return []
            late = [
                day for day in ended if self._states[day].closed and self._states[day].late_records
            ]
            self.flush()
            for day in sorted(closing + late):
                self._compact(day)
            self.counters["days_closed"] += len(closing)
            return [day.isoformat() for day in closing]

    def _compact(self, day: date) -> None:
        """Rewrite a day sorted and de-duplicated, with a closed header; atomic rename."""
        state = self._states[day]
        fd = self._fds.pop(day, None)
        if fd is not None:
            os.close(fd)
        shard = _ShardFile(state.path)
        try:
            kept = _compaction_order(shard)
            header = self._header(day, closed=True, compacted=len(kept))
            _rewrite(state.path, shard, header, [(offset, length) for _, offset, length, _ in kept])
        finally:
            shard.close()
        new_state = _DayState(day, state.path, closed=True, compacted=len(kept))
        for _key, _offset, length, record in kept:
            new_state.count(record, FRAME.size + length)
        new_state.bytes = state.path.stat().st_size
        self._states[day] = new_state
        self.counters["compactions"] += 1

    # -- reading ------------------------------------------------------------------------------
    def days(self) -> list[DayInfo]:
        with self._lock:
            return [state.info() for _, state in sorted(self._states.items())]

    def read_day(self, day: str | date, expand_m: float | None = None) -> DayData:
        """One day's detections and coverage (flushes first so that nothing is missing)."""
        day = parse_day(day) if isinstance(day, str) else day
        with self._lock:
            if day not in self._states:
                raise StoreError(f"no shard for day {day.isoformat()}")
            self.flush()
            path = self._states[day].path
            shard = _ShardFile(path)  # opened under the lock: a compaction cannot swap it now
        return _read_shard(shard, expand_m)

    # -- shutdown -------------------------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            if self._lock_fd < 0:
                return
            try:
                self.flush()
            finally:
                for fd in self._fds.values():
                    os.close(fd)
                self._fds.clear()
                os.close(self._lock_fd)
                self._lock_fd = -1

    def __enter__(self) -> ShardStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _compaction_order(shard: _ShardFile) -> list[tuple[tuple, int, int, dict[str, Any]]]:
    """Records sorted by (first event time, robot, seq, part), each (robot, seq, part) once."""
    unique: dict[tuple, tuple[tuple, int, int, dict[str, Any]]] = {}
    for offset, length, record in shard.records():
        ident = (record["robot"], record["seq"], record.get("p", 0))
        if ident in unique:
            continue
        t_first = float(record.get("t0", record.get("rt", 0.0)))
        sort_key = (t_first, record["robot"], record["seq"], record.get("p", 0))
        record = {k: v for k, v in record.items() if k != "w"}  # keep memory per record small
        unique[ident] = (sort_key, offset, length, record)
    return sorted(unique.values(), key=lambda item: item[0])


def _rewrite(
    path: Path, shard: _ShardFile, header: dict[str, Any], records: list[tuple[int, int]]
) -> None:
    """Atomically replace `path` by `header` + the given records of `shard` (fsynced)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as out:
            out.write(frame(_pack(header)))
            for offset, length in records:
                out.write(frame(shard.payload(offset, length)))
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise StoreError(f"cannot rewrite {path}: {exc}") from None


def _write_all(fd: int, data: bytearray) -> None:
    """Write `data`, removing from it what was written (so a failed write can resume)."""
    while data:
        written = os.write(fd, data)
        del data[:written]


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
