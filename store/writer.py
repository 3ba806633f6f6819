"""The store's write path: per-day buffers and append descriptors, written and fsynced by a
`SyncPolicy`. Acks may cover what `write` returned from, never what is only buffered."""

from __future__ import annotations

import os
from collections.abc import Callable
from datetime import date
from pathlib import Path

from whyte.store.disk import fsync_dir, write_all
from whyte.store.errors import StoreError
from whyte.store.sync import SyncPolicy

__all__ = ["DayWriter"]


class DayWriter:
    """Buffers framed records per local day and appends them to that day's shard file.

    A write error (disk full) raises StoreError and keeps what was not written
    for the next `write`, which continues exactly where it stopped. An fsync
    error is final (`failed`): the page cache can no longer be trusted, every
    later `write` raises, and the process should restart.
    """

    def __init__(self, directory: Path, sync: SyncPolicy, clock: Callable[[], float]) -> None:
        self.directory = directory
        self.sync = sync
        self._clock = clock
        self._buffers: dict[date, bytearray] = {}
        self._paths: dict[date, Path] = {}
        self._fds: dict[date, int] = {}
        self._unsynced: set[date] = set()  # days written since the last fsync
        self._new_files = False  # a shard file was created: the directory needs an fsync
        self._first_at: float | None = None  # when the oldest buffered record came
        self.records = 0  # buffered records (headers do not count)
        self.bytes = 0  # buffered bytes of those records
        self.fsyncs = 0
        self.failed = ""  # set by an fsync error: the store must be restarted

    @property
    def dirty(self) -> bool:
        """Something is buffered, or written but not yet fsynced."""
        return bool(self._buffers or self._unsynced)

    @property
    def buffered(self) -> bool:
        return bool(self._buffers)

    def add(self, day: date, path: Path, data: bytes, counted: bool = True) -> None:
        """Buffer `data` for the shard of `day` at `path` (`counted`: a record, not a header)."""
        self._paths[day] = path
        self._buffers.setdefault(day, bytearray()).extend(data)
        if counted:
            self.records += 1
            self.bytes += len(data)
            if self._first_at is None:
                self._first_at = self._clock()

    def due(self) -> bool:
        """Whether the sync policy says to write now."""
        return (
            self.records >= self.sync.every_records
            or self.bytes >= self.sync.every_bytes
            or (self._first_at is not None and self._clock() - self._first_at >= self.sync.every_s)
        )

    def full(self) -> bool:
        """Buffers hold four times the byte limit: the store refuses new messages."""
        return self.bytes >= 4 * self.sync.every_bytes

    def check(self) -> None:
        if self.failed:
            raise StoreError(self.failed)

    def write(self) -> None:
        """Write every buffer, then fsync (per policy) what was written."""
        self.check()
        try:
            for day in list(self._buffers):
                write_all(self._fd(day), self._buffers[day])
                del self._buffers[day]
                self._unsynced.add(day)
        except OSError as exc:
            self.bytes = sum(len(b) for b in self._buffers.values())
            raise StoreError(f"cannot write shards in {self.directory}: {exc}") from None
        if self.sync.fsync:
            self._sync_written()
        self._unsynced.clear()
        self.records = self.bytes = 0
        self._first_at = None

    def _sync_written(self) -> None:
        try:
            for day in sorted(self._unsynced):
                os.fsync(self._fds[day])
                self.fsyncs += 1
            if self._new_files:
                fsync_dir(self.directory)
                self._new_files = False
        except OSError as exc:
            self.failed = f"fsync failed in {self.directory} ({exc}); restart the store"
            raise StoreError(self.failed) from None

    def _fd(self, day: date) -> int:
        fd = self._fds.get(day)
        if fd is None:
            path = self._paths[day]
            self._new_files |= not path.exists()
            try:
                fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            except OSError as exc:
                raise StoreError(f"cannot open shard {path}: {exc}") from None
            self._fds[day] = fd
        return fd

    def close_day(self, day: date) -> None:
        """Close the descriptor of `day` (its shard is about to be replaced by a rename)."""
        fd = self._fds.pop(day, None)
        if fd is not None:
            os.close(fd)

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()
