"""Where the trainer reads closed days from: local shard files or the store over zenoh."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from store.shard import DayData, ShardReader
from trainer.jobs import TrainingDay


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
