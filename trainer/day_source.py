"""Where the trainer reads closed days from: local shard files or the store over zenoh."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np
import zenoh

from whyte.core import keys
from whyte.core.errors import WhyteError, WireError
from whyte.formats import day as day_format
from whyte.formats import day_list
from whyte.formats.day import DayData
from whyte.store.reader import ShardReader
from whyte.trainer.jobs import TrainingDay


class DaySource(Protocol):
    def closed_days(self) -> list[str]:
        """Closed days (YYYY-MM-DD), oldest first."""
        ...

    def read(self, day: str) -> TrainingDay: ...


def training_day(data: DayData) -> TrainingDay:
    """The trainer's view of a stored day: raw detections and the watched spans."""
    spans = np.column_stack([data.coverage.t0, data.coverage.t1]).astype(float)
    return TrainingDay(data.day, data.t, data.x, data.y, spans.reshape(-1, 2))


class LocalSource:
    """Shard files on this machine (read-only: the store process owns writing)."""

    def __init__(self, directory: Path, site: str, tz: str) -> None:
        self._reader = ShardReader(Path(directory), site, tz)

    def closed_days(self) -> list[str]:
        return sorted(info.day for info in self._reader.days() if info.closed)

    def read(self, day: str) -> TrainingDay:
        return training_day(self._reader.read_day(day))


class BusSource:
    """The store's shard queryable, so the trainer may run on another machine."""

    def __init__(self, session: zenoh.Session, site: str, timeout_s: float = 30.0) -> None:
        self._session = session
        self._root = keys.shards(site)
        self._timeout_s = timeout_s

    def _get(self, key: str) -> bytes:
        for reply in self._session.get(key, timeout=self._timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise SourceError(
                f"store answered {key} with an error: "
                f"{reply.err.payload.to_bytes()[:200].decode(errors='replace')}"
            )
        raise SourceError(f"no store answered {key} (is whyte-store serve running?)")

    def closed_days(self) -> list[str]:
        try:
            days = day_list.decode(self._get(self._root))
        except WireError as exc:
            raise SourceError(f"the store's day list is malformed: {exc.reason}") from None
        return sorted(info.day for info in days if info.closed)

    def read(self, day: str) -> TrainingDay:
        try:
            data = day_format.decode(self._get(f"{self._root}/{day}"))
        except WireError as exc:
            raise SourceError(f"the store's answer for {day} is malformed: {exc.reason}") from None
        if data.day != day:
            raise SourceError(f"asked the store for {day}, it answered {data.day}")
        return training_day(data)


class SourceError(WhyteError, RuntimeError):
    """The shards could not be read (store unreachable, malformed answer)."""
