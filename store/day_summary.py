"""Per-day summaries: the running counts of one shard (`DayState`) and what `ls`/`verify` print."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import date
from pathlib import Path
from typing import Any

from whyte.formats.day_list import DayInfo

__all__ = ["DayState", "VerifyReport"]


@dataclass
class DayState:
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
    last_record_at: float = 0.0  # wall time of the latest record appended (the idle rule)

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


@dataclass(frozen=True)
class VerifyReport:
    """What `whyte-store verify` found in one shard: damaged regions, a torn tail, problems."""

    path: str
    day: str
    records: int
    bad_regions: list[str]
    torn_bytes: int
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not (self.bad_regions or self.torn_bytes or self.problems)
