"""The robot-side disk spool: every message stays on disk until the store acks it.

Layout of a spool directory (one per site and robot)::

    state.json            {"acked_through", "next_seq", "source", "seq_base", "start"}
    seg-<first seq>.log   append-only records, one per message

A record is ``magic(4) length(4) crc32(4) seq(8)`` (little endian) followed by
``length`` body bytes: one leaf byte (``d`` detections, ``c`` coverage) and the
encoded wire message. A torn tail (a kill during a write) is cut back to the
last whole record when the spool is opened; the message it held was never
published (the publisher spools first, then publishes), so it is regenerated
with the same seq.

`state.json` is replaced atomically (write, fsync, rename). It remembers the
ack watermark, the next free seq and which source (and its seq base and
re-timed start) is being replayed, so a restarted robot resumes after what it
already spooled and never republishes what was acked. A segment file is
deleted once every seq in it is acknowledged; the spool is bounded by
`max_bytes` of unacknowledged payload (the publisher waits when it is full).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import struct
import time
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

from whyte.core.errors import WhyteError

MAGIC = b"WSP1"
HEADER = struct.Struct("<4sIIq")
LEAVES = {b"d": "detections", b"c": "coverage"}
LEAF_BYTE = {v: k for k, v in LEAVES.items()}
MAX_RECORD = 64 * 1024 * 1024


class SpoolError(WhyteError, OSError):
    """The spool directory cannot be used (permissions, a foreign file, a full disk)."""


@dataclass
class Pending:
    """An unacknowledged message: what to resend and when it was last sent."""

    seq: int
    leaf: str
    payload: bytes
    sent_at: float = 0.0  # monotonic time of the last send, 0 = never
    attempts: int = 0


@dataclass
class _Segment:
    path: Path
    seqs: set[int] = field(default_factory=set)
    size: int = 0


class Spool:
    """Append-only, acknowledged, bounded message spool of one robot."""

    def __init__(
        self,
        directory: str | Path,
        max_bytes: int = 64 << 20,
        segment_bytes: int = 4 << 20,
        fsync: bool = True,
    ) -> None:
        self.directory = Path(directory)
        self.max_bytes = int(max_bytes)
        self.segment_bytes = int(segment_bytes)
        self.fsync = fsync
        self.pending: OrderedDict[int, Pending] = OrderedDict()
        self.pending_bytes = 0
        self.in_flight_bytes = 0  # pending bytes sent at least once (the flow-control window)
        self.acked_through = -1
        self.next_seq = 0
        self.source = ""
        self.seq_base = 0
        self.start: float | None = None
        self.torn_bytes = 0  # bytes cut from torn tails when opened
        self.acked = 0  # messages acknowledged since opened
        self._segments: list[_Segment] = []
        self._file = None
        self._state_dirty = False
        self._lock_fd = -1
        self._open()

    # -- opening and recovery -------------------------------------------------
    def _open(self) -> None:
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._lock_fd = os.open(self.directory / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(self._lock_fd)
                self._lock_fd = -1
                raise SpoolError(f"spool {self.directory} is in use by another publisher") from None
            self._load_state()
            for path in sorted(self.directory.glob("seg-*.log")):
                self._load_segment(path)
        except SpoolError:
            raise
        except OSError as exc:
            raise SpoolError(f"spool {self.directory}: {exc}") from None
        self._trim_segments()

    def _load_state(self) -> None:
        path = self.directory / "state.json"
        if not path.exists():
            return
        try:
            state = json.loads(path.read_text())
            self.acked_through = int(state["acked_through"])
            self.next_seq = int(state["next_seq"])
            self.source = str(state.get("source", ""))
            self.seq_base = int(state.get("seq_base", 0))
            start = state.get("start")
            self.start = None if start is None else float(start)
        except (ValueError, KeyError, TypeError) as exc:
            raise SpoolError(f"spool state {path} is unreadable: {exc}") from None

    def _load_segment(self, path: Path) -> None:
        segment = _Segment(path)
        data = path.read_bytes()
        offset = 0
        while offset + HEADER.size <= len(data):
            magic, length, crc, seq = HEADER.unpack_from(data, offset)
            end = offset + HEADER.size + length
            if magic != MAGIC or length > MAX_RECORD or end > len(data):
                break
            body = data[offset + HEADER.size : end]
            if zlib.crc32(body) != crc or body[:1] not in LEAVES:
                break
            offset = end
            segment.seqs.add(seq)
            self.next_seq = max(self.next_seq, seq + 1)
            if seq > self.acked_through and seq not in self.pending:
                self._add_pending(Pending(seq, LEAVES[body[:1]], body[1:]))
        if offset < len(data):
            self.torn_bytes += len(data) - offset
            with path.open("r+b") as handle:
                handle.truncate(offset)
                os.fsync(handle.fileno())
        segment.size = offset
        self._segments.append(segment)

    def _add_pending(self, item: Pending) -> None:
        self.pending[item.seq] = item
        self.pending_bytes += len(item.payload)

    # -- the source being replayed ---------------------------------------------
    def begin_source(self, source: str, start: float) -> tuple[int, float]:
        """Attach a source; returns (seq of its first message, its re-timed start).

        The same source as before resumes with the seq base and start it had;
        another source starts at the next free seq.
        """
        if source != self.source or self.start is None:
            self.source, self.seq_base, self.start = source, self.next_seq, float(start)
            self.write_state()
        return self.seq_base, self.start

    # -- appending ----------------------------------------------------------------
    def full(self, incoming: int = 0) -> bool:
        return bool(self.pending) and self.pending_bytes + incoming > self.max_bytes

    def append(self, seq: int, leaf: str, payload: bytes) -> Pending:
        """Write one message durably (per the fsync policy) before it is published."""
        if seq < self.next_seq:
            raise SpoolError(f"seq {seq} already spooled (next is {self.next_seq})")
        body = LEAF_BYTE[leaf] + payload
        record = HEADER.pack(MAGIC, len(body), zlib.crc32(body), seq) + body
        try:
            handle = self._current(len(record))
            handle.write(record)
            handle.flush()
            if self.fsync:
                os.fsync(handle.fileno())
        except OSError as exc:
            raise SpoolError(f"spool {self.directory}: cannot write: {exc}") from None
        self._segments[-1].seqs.add(seq)
        self._segments[-1].size += len(record)
        self.next_seq = seq + 1
        item = Pending(seq, leaf, payload)
        self._add_pending(item)
        return item

    def _current(self, incoming: int):
        last = self._segments[-1] if self._segments else None
        if self._file is None or last is None or last.size + incoming > self.segment_bytes:
            if self._file is not None:
                self._file.close()
            path = self.directory / f"seg-{self.next_seq:020d}.log"
            if last is not None and last.path == path:  # resume appending to the last one
                self._file = path.open("ab")
            else:
                self._file = path.open("ab")
                self._segments.append(_Segment(path))
                self._fsync_directory()
        return self._file

    # -- acknowledgements ---------------------------------------------------------
    def ack(self, stored_through: int, stored: list[int] | tuple[int, ...] = ()) -> int:
        """Forget what the store holds durably; returns how many pending messages it freed."""
        freed = 0
        if stored_through > self.acked_through:
            self.acked_through = min(stored_through, self.next_seq - 1)
            self._state_dirty = True
        while self.pending:
            seq = next(iter(self.pending))
            if seq > self.acked_through:
                break
            freed += self._drop(seq)
        for seq in stored:
            if seq in self.pending:
                freed += self._drop(seq)
        self.acked += freed
        if freed:
            self._trim_segments()
        return freed

    def _drop(self, seq: int) -> int:
        item = self.pending.pop(seq)
        self.pending_bytes -= len(item.payload)
        if item.attempts:
            self.in_flight_bytes -= len(item.payload)
        return 1

    def mark_sent(self, item: Pending, now: float) -> None:
        """Record one send of `item` (the first one puts its bytes in flight)."""
        if not item.attempts:
            self.in_flight_bytes += len(item.payload)
        item.attempts += 1
        item.sent_at = now

    def _trim_segments(self) -> None:
        """Delete segments whose every message is acknowledged (never the one being written)."""
        keep = []
        removable = []
        for index, segment in enumerate(self._segments):
            writing = self._file is not None and index == len(self._segments) - 1
            if not writing and not any(s in self.pending for s in segment.seqs):
                removable.append(segment)
            else:
                keep.append(segment)
        if not removable:
            return
        self.write_state()  # next_seq must survive the deletion of the segments holding it
        for segment in removable:
            with contextlib.suppress(FileNotFoundError):
                segment.path.unlink()
        self._segments = keep

    def write_state(self) -> None:
        state = {
            "acked_through": self.acked_through,
            "next_seq": self.next_seq,
            "source": self.source,
            "seq_base": self.seq_base,
            "start": self.start,
            "written": time.time(),
        }
        path = self.directory / "state.json"
        tmp = path.with_suffix(".tmp")
        try:
            with tmp.open("w") as handle:
                json.dump(state, handle)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, path)
            self._fsync_directory()
        except OSError as exc:
            raise SpoolError(f"spool {self.directory}: cannot write state: {exc}") from None
        self._state_dirty = False

    def sync_state(self) -> None:
        """Persist the ack watermark if it moved (called now and then, and at close)."""
        if self._state_dirty:
            self.write_state()

    def _fsync_directory(self) -> None:
        fd = os.open(self.directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    # -- retransmission -------------------------------------------------------
    def overdue(
        self,
        now: float,
        timeout_s: float,
        limit: int,
        backoff: bool = True,
        below: int | None = None,
    ) -> list[Pending]:
        """Sent messages unacknowledged past their timeout (never-sent ones are not due).

        With `backoff` the timeout doubles with every attempt (up to 16x). With
        `below`, only seqs lower than it are considered (holes under what the
        store already acknowledged, i.e. lost rather than still in flight).
        """
        due = []
        for item in self.pending.values():
            if below is not None and item.seq >= below:
                break
            if not item.attempts:
                break  # never sent: the publisher's window sends these, in order
            factor = 2 ** min(max(item.attempts - 1, 0), 4) if backoff else 1
            wait_s = timeout_s * factor
            if now - item.sent_at >= wait_s:
                due.append(item)
                if len(due) >= limit:
                    break
        return due

    def close(self) -> None:
        if self._file is not None:
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
            self._file.close()
            self._file = None
        if self._lock_fd < 0:
            return
        try:
            self.sync_state()
            self._trim_segments()
        finally:
            os.close(self._lock_fd)  # releases the lock
            self._lock_fd = -1
