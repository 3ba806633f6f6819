"""The read-only view of a site's shards: never truncates, takes no lock."""

from __future__ import annotations

from datetime import date
from pathlib import Path

from whyte.formats.day import DayData
from whyte.formats.day_list import DayInfo
from whyte.store.day_data import read_day_file
from whyte.store.day_summary import VerifyReport
from whyte.store.errors import StoreError
from whyte.store.quarantine import Quarantine, QuarantinedShard
from whyte.store.shard_file import (
    SUFFIX,
    ShardFile,
    check_wire,
    header_mismatch,
    load_state,
    parse_day,
    shard_paths,
)

__all__ = ["ShardReader"]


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
        return shard_paths(self.directory)

    def _path(self, day: str | date) -> Path:
        day = parse_day(day) if isinstance(day, str) else day
        return self.directory / f"{day.isoformat()}{SUFFIX}"

    def days(self) -> list[DayInfo]:
        return self.survey()[0]

    def survey(self) -> tuple[list[DayInfo], dict[str, list[str]]]:
        """Every day's summary, and per damaged shard what could not be read.

        A torn last record is not damage (the store cuts it on open); anything
        else unreadable is, and the store will quarantine that shard.
        """
        days, damage = [], {}
        for path in self.paths():
            state, shard = load_state(path)
            days.append(state.info())
            if shard.damage():
                damage[path.stem] = shard.damage()
        return days, damage

    def quarantined(self) -> list[QuarantinedShard]:
        """Quarantined copies that no repair has dealt with yet."""
        return Quarantine(self.directory).entries()

    def verify(self) -> list[VerifyReport]:
        reports = []
        for path in self.paths():
            shard = ShardFile(path)
            try:
                count = 0
                wire_problems: list[str] = []
                for offset, _, record in shard.records():
                    count += 1
                    wire_problems.extend(check_wire(record, offset))
                problems = list(shard.problems) + wire_problems
                if shard.header is None:
                    problems.append("missing shard header")
                else:
                    problems.extend(header_mismatch(shard.header, path, self.site))
            finally:
                shard.close()
            reports.append(
                VerifyReport(
                    str(path),
                    path.stem,
                    count,
                    [*shard.scan.bad, *filter(None, [shard.scan.corrupt_tail])],
                    shard.scan.torn_bytes,
                    problems,
                )
            )
        return reports

    def read_day(self, day: str | date, expand_m: float | None = None) -> DayData:
        path = self._path(day)
        if not path.exists():
            raise StoreError(f"no shard for day {path.stem} in {self.directory}")
        return read_day_file(path, expand_m)
