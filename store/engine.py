"""The store's engine (``whyte-store serve``, no zenoh here).

`ShardStore` recovers on open (truncates a torn tail, quarantines a damaged
shard, rebuilds the (robot, seq) index), de-duplicates, buffers and syncs by
a `SyncPolicy` (`DayWriter`), reports acks of what is durable, closes days on
the robots' watermark (`Watermarks`) and compacts them. One shard per site
and local day (the site's time zone): ``<directory>/<site>/<YYYY-MM-DD>.shard``.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from datetime import date, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from whyte.core.local_days import LocalDays
from whyte.formats.day import DayData
from whyte.formats.day_list import DayInfo
from whyte.formats.wire import Ack, CoverageReport, DetectionBatch, encode
from whyte.store.day_data import read_shard
from whyte.store.day_summary import DayState
from whyte.store.dir_lock import DirectoryLock
from whyte.store.disk import rewrite_shard
from whyte.store.errors import CorruptShard, StoreError
from whyte.store.framing import FRAME, frame, pack_record
from whyte.store.quarantine import Quarantine, QuarantinedShard
from whyte.store.seq_index import SeqIndex
from whyte.store.shard_file import (
    FORMAT_VERSION,
    SUFFIX,
    ShardFile,
    closed_integrity,
    header_mismatch,
    parse_day,
    shard_paths,
)
from whyte.store.sync import SyncPolicy
from whyte.store.watermarks import Watermarks
from whyte.store.writer import DayWriter

__all__ = ["ShardStore"]


class ShardStore:
    """Append-only daily shards with de-duplication by (robot, seq), acks and day closing.

    Thread-safe (one lock). Only one ShardStore may hold a data directory at a
    time (`DirectoryLock`: an flock on the site directory). A shard with
    unreadable records is moved whole into the quarantine folder on open (its
    readable records still count as stored); `quarantined` lists them. Use as
    a context manager or call `close()`, which flushes.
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
        quorum: float = 0.5,
        idle_s: float = 3600.0,
    ) -> None:
        self.root = Path(directory)
        self.site = site
        self.directory = self.root / site
        self.days_of = LocalDays(tz, StoreError)
        self.tz = tz
        self.sync = sync or SyncPolicy()
        self.grace_s = float(grace_s)
        self.idle_s = float(idle_s)  # a past day with no record for this long closes by wall time
        self.watermarks = Watermarks(quorum)
        self.quarantine = Quarantine(self.directory)
        self.quarantined: list[QuarantinedShard] = []  # not yet repaired (this run and earlier)
        self._wall_clock = wall_clock
        self._lock = threading.RLock()
        self._seen: dict[str, SeqIndex] = {}  # appended (flushed or not): de-duplication
        self._durable: dict[str, SeqIndex] = {}  # flushed: acks
        self._partial: dict[tuple[str, int], tuple[int, set[int]]] = {}  # (robot, seq) -> parts
        self._pending: list[tuple[str, int]] = []
        self._writer = DayWriter(self.directory, self.sync, clock)
        self._states: dict[date, DayState] = {}
        self._left: dict[str, float] = {}  # robot -> wall time its liveliness token went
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
                "quarantined",
                "days_closed_idle",
                "days_closed_watchers_left",
                "flush_errors",
            ),
            0,
        )
        self.last_error = ""
        self._dir_lock = DirectoryLock(self.directory)
        try:
            self._recover()
        except BaseException:
            self._dir_lock.release()
            raise

    # -- opening and recovery -----------------------------------------------------------
    def _recover(self) -> None:
        for stale in self.directory.glob(f"*{SUFFIX}.tmp"):
            stale.unlink()  # an interrupted compaction: the original is intact
        self.quarantined = self.quarantine.entries()
        for path in shard_paths(self.directory):
            self._recover_file(path)
        for entry in self.quarantined:  # what is readable there is stored: not taken twice
            self._index_quarantined(Path(entry.path))
        ends = [state.t_max for state in self._states.values() if state.t_max > float("-inf")]
        self.event_time_max = max(ends) if ends else None

    def _recover_file(self, path: Path) -> None:
        state = DayState(parse_day(path.stem), path)
        shard = ShardFile(path)
        if not shard.scan.records and shard.scan.tail_torn:
            # a crash while the file was created: its only bytes are a record cut short
            shard.close()
            self.counters["torn_bytes_truncated"] += shard.scan.size
            path.unlink()
            return
        try:
            indexed = [  # without the wire bytes: memory stays small whatever the shard size
                ({k: v for k, v in record.items() if k != "w"}, length)
                for _, length, record in shard.records()
            ]
            damage = shard.damage()
            if not damage:
                self._check_header(shard, path)
        finally:
            shard.close()
        if damage:
            self._quarantine(path, shard, damage)
            return
        for record, length in indexed:
            state.count(record, FRAME.size + length)
            self._index_record(record)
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
        state.last_record_at = self._wall_clock()  # idle time counts from the restart
        self._states[state.day] = state

    def _check_header(self, shard: ShardFile, path: Path) -> None:
        if shard.header is None:
            raise CorruptShard(f"{path}: no valid shard header")
        problems = header_mismatch(shard.header, path, self.site)
        if shard.header.get("tz") != self.tz:
            problems.append(
                f"written with time zone {shard.header.get('tz')!r}, "
                f"the store is configured with {self.tz!r}"
            )
        if problems:
            raise StoreError(f"{path}: " + "; ".join(problems))

    def _quarantine(self, path: Path, shard: ShardFile, damage: list[str]) -> None:
        """Move a damaged shard aside whole; the store keeps running without it."""
        entry = self.quarantine.move_aside(path, damage, self._wall_clock())
        self.quarantined.append(entry)
        self.counters["quarantined"] += 1
        self.counters["corrupt_regions"] += len(shard.scan.bad) + bool(shard.scan.corrupt_tail)
        self.counters["unreadable_records"] += len(shard.problems)

    def _index_quarantined(self, path: Path) -> None:
        shard = ShardFile(path)
        try:
            for _, _, record in shard.records():
                self._index_record(record)
        finally:
            shard.close()

    def _index_record(self, record: dict[str, Any]) -> None:
        parts = int(record.get("np", 1))
        self._index(record["robot"], record["seq"], int(record.get("p", 0)), parts)
        timed = record["k"] == "c" or (record["k"] == "d" and record.get("n"))
        self.watermarks.note(record["robot"], record["seq"], float(record["t1"]) if timed else None)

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
            if isinstance(msg, CoverageReport):
                self.watermarks.note(msg.robot, msg.seq, msg.t1)
            else:
                self.watermarks.note(msg.robot, msg.seq, float(msg.t.max()) if len(msg) else None)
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
            self.watermarks.note(robot, seq, None)  # a rejected seq closes its robot's gap
            self.counters["tombstones"] += 1
            self._flush_after_append()
            return True

    def _make_room(self) -> None:
        """Refuse (StoreError) a new message while writes fail and the buffers are full."""
        self._writer.check()
        if self._writer.full():
            self.flush()  # raises while the disk is still full: the message is not taken

    def _flush_after_append(self) -> None:
        """The message is buffered either way; a failing flush is retried later."""
        try:
            self._flush_if_due()
        except StoreError as exc:
            self.counters["flush_errors"] += 1
            self.last_error = exc.reason
            if self._writer.failed:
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
        data = frame(pack_record(record))
        self._writer.add(day, state.path, data)
        state.count(record, len(data))
        state.last_record_at = self._wall_clock()
        self.counters["records"] += 1

    def _new_day(self, day: date) -> DayState:
        path = self.directory / f"{day.isoformat()}{SUFFIX}"
        state = DayState(day, path)
        header = frame(pack_record(self._header(day, closed=False, compacted=-1)))
        self._writer.add(day, path, header, counted=False)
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
        if self._writer.due():
            self.flush()

    def flush_if_due(self) -> bool:
        """Flush if the sync policy says so (call this from a timer); True if flushed."""
        with self._lock:
            before = self.counters["flushes"]
            if self._writer.buffered:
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
            self._writer.check()
            if not (self._writer.dirty or self._pending):
                return
            try:
                self._writer.write()
            finally:
                self.counters["fsyncs"] = self._writer.fsyncs
            for robot, seq in self._pending:
                self._durable.setdefault(robot, SeqIndex()).add(seq)
            self._pending.clear()
            self.counters["flushes"] += 1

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

        `event_time` defaults to the site's watermark (`Watermarks`: reached by
        a quorum of robots, never moved by one batch). Days closed earlier that
        received late records are compacted again whenever another day closes
        (so a straggler costs one rewrite, not one per late batch); only the
        newly closed days are returned.
        """
        with self._lock:
            if event_time is None:
                event_time = self.watermarks.site()
            if event_time is None:
                return []
            return self._close(
                [d for d in self._states if self.days_of.end(d) + self.grace_s <= event_time]
            )

    def robot_alive(self, robot: str, joined: bool) -> None:
        """A robot connected (counts in the closing quorum before its first message) or left."""
        with self._lock:
            if joined:
                self.watermarks.expect(robot)
                self._left.pop(robot, None)
            else:
                self.watermarks.forget_if_silent(robot)
                self._left[robot] = self._wall_clock()

    def close_due(self) -> list[str]:
        """Close the days the watermark has passed, the past days whose every watcher has
        left, and past days idle for `idle_s` (wall time).

        A robot leaving (its liveliness token gone: the publisher exits only
        once the store acknowledged everything) says its coverage ended, so a
        lone day of a replay closes at once instead of after `idle_s`. The
        wall-time rule closes the days of a site whose robots are gone while
        no store watched: the day ended more than the grace ago and no record
        for it arrived during the last `idle_s` seconds.
        """
        with self._lock:
            closed = self.close_days_before()
            now = self._wall_clock()
            left = [
                day
                for day, state in self._states.items()
                if not state.closed and self._watchers_left(day, state, now)
            ]
            closed += self._close_counted(left, "days_closed_watchers_left")
            idle = [
                day
                for day, state in self._states.items()
                if not state.closed
                and self.days_of.end(day) + self.grace_s <= now
                and now - state.last_record_at >= self.idle_s
            ]
            return closed + self._close_counted(idle, "days_closed_idle")

    def _watchers_left(self, day: date, state: DayState, now: float) -> bool:
        """The day is over and every robot with records in it left after its last record."""
        gone = [self._left.get(robot, float("-inf")) for robot in state.robots]
        return self.days_of.end(day) <= now and bool(gone) and min(gone) >= state.last_record_at

    def _close_counted(self, days: list[date], counter: str) -> list[str]:
        if not days:
            return []
        closed = self._close(days)
        self.counters[counter] += len(closed)
        return closed

    def open_days(self) -> list[dict[str, Any]]:
        """Every open day and what its closing waits for (for status)."""
        with self._lock:
            site_mark = self.watermarks.site()
            rows = []
            for day, state in sorted(self._states.items()):
                if state.closed:
                    continue
                connected = sorted(r for r in state.robots if r not in self._left)
                rows.append(
                    {
                        "day": day.isoformat(),
                        "robots_connected": connected,
                        "closes_at_watermark": self.days_of.end(day) + self.grace_s,
                        "watermark": site_mark,
                        "closes_idle_at": max(
                            state.last_record_at + self.idle_s, self.days_of.end(day) + self.grace_s
                        ),
                    }
                )
            return rows

    def _close(self, ended: list[date]) -> list[str]:
        ended = sorted(ended)
        closing = [day for day in ended if not self._states[day].closed]
        if not closing:  # late records wait for the next close (one rewrite, not one each)
            return []
        late = [d for d in ended if self._states[d].closed and self._states[d].late_records]
        self.flush()
        closed = []
        for day in sorted(closing + late):
            if self._compact(day) and day in closing:
                closed.append(day)
        self.counters["days_closed"] += len(closed)
        return [day.isoformat() for day in closed]

    def _compact(self, day: date) -> bool:
        """Rewrite a day sorted and de-duplicated, with a closed header; atomic rename.

        A shard found damaged here (the disk failed under a running store) is
        quarantined instead of rewritten without its unreadable records; False.
        """
        state = self._states[day]
        self._writer.close_day(day)
        shard = ShardFile(state.path)
        try:
            kept = _compaction_order(shard)
            damage = shard.damage()
            if not damage:
                spans = [(offset, length) for _, offset, length, _ in kept]
                header = self._header(day, closed=True, compacted=len(kept))
                header.update(closed_integrity(shard.payload(o, n) for o, n in spans))
                rewrite_shard(state.path, shard, header, spans)
        finally:
            shard.close()
        if damage:
            self._quarantine(state.path, shard, damage)
            del self._states[day]
            return False
        new_state = DayState(day, state.path, closed=True, compacted=len(kept))
        for _key, _offset, length, record in kept:
            new_state.count(record, FRAME.size + length)
        new_state.bytes = state.path.stat().st_size
        new_state.last_record_at = state.last_record_at
        self._states[day] = new_state
        self.counters["compactions"] += 1
        return True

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
            shard = ShardFile(path)  # opened under the lock: a compaction cannot swap it now
        return read_shard(shard, expand_m)

    # -- shutdown -------------------------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            if not self._dir_lock.held:
                return
            try:
                self.flush()
            finally:
                self._writer.close()
                self._dir_lock.release()

    def __enter__(self) -> ShardStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _compaction_order(shard: ShardFile) -> list[tuple[tuple, int, int, dict[str, Any]]]:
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
