"""Local calendar days of a site's IANA time zone, DST-correct.

The one place where whyte turns instants into local days and local days into
their [midnight, next midnight) in Unix seconds: store shards, the publisher's
re-timing, the simulator's watched hours, closed hours and the demo's replay
all use it. A local day is 23, 24 or 25 hours long across a DST change; never
add 86,400 s (or ``timedelta(days=1)`` to an aware datetime) to find the next
midnight.

`WallClock` is the same zone as a vectorised clock: Unix instants to the
site's wall-clock seconds (UTC + the zone's offset at that instant), which is
the time the model's circles keep, and back. The autumn repeat maps two
instants to one wall-clock time (`utc` picks the first); the spring gap is a
wall-clock hour no instant has (`utc` maps it to the change itself).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, date, datetime, timedelta

import numpy as np

from whyte.core.timeparse import site_zone

__all__ = ["LocalDays", "OffsetTable", "WallClock", "weekday_of"]

ONE_DAY = timedelta(days=1)
DAY_S = 86_400.0
# Instants datetime can place in any zone (years 1 and 9999 spared a day for offsets).
FIRST_S = datetime(1, 1, 3, tzinfo=UTC).timestamp()
LAST_S = datetime(9999, 12, 29, tzinfo=UTC).timestamp()
MAX_RANGE_DAYS = 400  # times within this many days: probe every day, else only theirs
FIRST_DAY, LAST_DAY = int(FIRST_S // DAY_S), int(LAST_S // DAY_S)
PAD_DAYS = 7  # days probed either side of a stretch, so that the next times find it kept


class LocalDays:
    """Local days of one time zone: day names and their [start, end) in Unix s.

    `error` is the exception class raised for an unknown zone or a time with
    no local day (each package raises its own; ValueError by default).
    """

    def __init__(self, tz: str, error: type[Exception] = ValueError) -> None:
        self._error = error
        try:
            self.zone = site_zone(tz)
        except ValueError as exc:
            raise error(str(exc)) from None
        self.tz = tz
        self.clock = WallClock(tz, error)  # keeps its offsets: `wall` day after day is cheap
        self._starts: dict[date, float] = {}

    def start(self, day: date) -> float:
        """Local midnight at the start of `day` (Unix s)."""
        if day not in self._starts:
            midnight = datetime(day.year, day.month, day.day, tzinfo=self.zone)
            self._starts[day] = midnight.timestamp()
        return self._starts[day]

    def end(self, day: date) -> float:
        """Local midnight at the end of `day` (the start of the next)."""
        return self.start(day + ONE_DAY)

    def at(self, day: date, hour: float) -> float:
        """`hour` hours after the local midnight of `day` (elapsed time, not wall clock)."""
        return self.start(day) + hour * 3600.0

    def wall(self, day: date, hour: float) -> float:
        """The instant the site's clocks show `hour` (0..24) on `day`.

        In the autumn repeat the first of the two instants; in the spring gap
        the change itself (the first instant the clocks show a later time).
        """
        naive = datetime(day.year, day.month, day.day, tzinfo=UTC).timestamp() + hour * 3600.0
        return float(self.clock.utc(np.array([naive]))[0])

    def day_of(self, t: float) -> date:
        """The local day holding instant `t`."""
        try:
            day = datetime.fromtimestamp(t, self.zone).date()
        except (OverflowError, OSError, ValueError) as exc:
            raise self._error(f"time {t!r} has no local day: {exc}") from None
        if t < self.start(day):
            day -= ONE_DAY
        elif t >= self.end(day):
            day += ONE_DAY
        return day

    def midnight(self, t: float) -> float:
        """The local midnight that starts the day holding `t`."""
        return self.start(self.day_of(t))

    def days(self, first: date, last: date) -> Iterator[date]:
        """Every local day from `first` to `last`, both included."""
        day = first
        while day <= last:
            yield day
            day += ONE_DAY


@dataclass(frozen=True)
class OffsetTable:
    """A zone's UTC offsets over a stretch of time: `offsets[i]` holds from `starts[i]` on.

    `starts[0]` is -inf; the other starts are the zone's changes (whole
    seconds) inside the stretch the table was built for.
    """

    starts: np.ndarray  # (n,) Unix s, increasing
    offsets: np.ndarray  # (n,) s east of UTC

    def offset(self, t: np.ndarray) -> np.ndarray:
        """The offset in force at each instant."""
        return self.offsets[np.searchsorted(self.starts, t, side="right") - 1]

    def utc(self, local: np.ndarray) -> np.ndarray:
        """Instants showing wall-clock time `local`: a repeat's first, a gap's change."""
        wall_starts = self.starts + self.offsets  # where each offset's wall-clock stretch starts
        wall_ends = np.append(self.starts[1:] + self.offsets[:-1], np.inf)
        i = np.maximum(np.searchsorted(wall_starts, local, side="right") - 1, 0)
        earlier = np.maximum(i - 1, 0)
        repeat = (i > 0) & (local < wall_ends[earlier])  # an earlier offset shows it too
        i = np.where(repeat, earlier, i)
        gap = local >= wall_ends[i]
        after = np.minimum(i + 1, self.starts.size - 1)
        return np.where(gap, self.starts[after], local - self.offsets[i])


class WallClock:
    """The wall-clock seconds of a zone (Unix seconds + its offset), vectorised.

    Offsets are looked up at the start of each UTC day the times asked
    about touch and of the day after (every day between, for times within
    `MAX_RANGE_DAYS`, and `PAD_DAYS` either side); a day whose two ends
    differ holds a change, found to the second by bisection. (Two changes
    within one day, which no zone has made, would be seen as one.) The last
    table is kept: a model answering about the coming hours, or a fit over
    its bins, looks the zone up once.
    """

    def __init__(self, tz: str, error: type[Exception] = ValueError) -> None:
        try:
            self.zone = site_zone(tz)
        except ValueError as exc:
            raise error(str(exc)) from None
        self.tz = tz
        self.fixed = str(tz) in ("UTC", "Etc/UTC")
        self._kept: tuple[float, float, OffsetTable] | None = None  # (first, last probe, table)

    def local(self, t) -> np.ndarray:
        """Wall-clock seconds of instants `t` (any shape)."""
        t = np.asarray(t, dtype=float)
        if self.fixed or t.size == 0:
            return t.copy()
        table = self.table(t)
        if table.offsets.size == 1:
            return t + table.offsets[0]
        return t + table.offset(t)

    def utc(self, local) -> np.ndarray:
        """Instants of wall-clock seconds `local` (any shape); see `OffsetTable.utc`."""
        local = np.asarray(local, dtype=float)
        if self.fixed or local.size == 0:
            return local.copy()
        near = np.concatenate([local.ravel() - DAY_S, local.ravel() + DAY_S])
        return self.table(near).utc(local)

    def days_later(self, t, days: float = 1.0) -> np.ndarray:
        """Instants showing the wall-clock times of `t` `days` later (23 or 25 h a day apart
        across a change)."""
        return self.utc(self.local(t) + days * DAY_S)

    def table(self, t: np.ndarray) -> OffsetTable:
        """The offsets in force at every instant of the UTC days holding `t`.

        The last table built over a stretch of days (padded by `PAD_DAYS`)
        is kept and serves any later times inside it: a peer answering about
        the coming hours looks nothing up again.
        """
        t = np.asarray(t, dtype=float)
        span = _finite_span(t)
        if span is None:
            return OffsetTable(np.array([-np.inf]), np.zeros(1))
        kept = self._kept
        if kept is not None and kept[0] <= span[0] and span[1] < kept[1]:
            return kept[2]
        probes = self._probes(t, *span)
        table = self._build(probes)
        if probes[-1] - probes[0] <= (MAX_RANGE_DAYS + 2 * PAD_DAYS + 1) * DAY_S:
            self._kept = (probes[0], probes[-1], table)  # every day between was probed
        return table

    def _build(self, probes: list[float]) -> OffsetTable:
        offsets = [self._offset(p) for p in probes]
        starts, values = [-np.inf], [offsets[0]]
        for k in range(len(probes) - 1):
            if offsets[k + 1] != offsets[k]:
                a, b = probes[k], probes[k + 1]
                # days apart: no time asked about lies between, so change at the later probe
                starts.append(self._change(a, b) if b - a <= DAY_S else b)
                values.append(offsets[k + 1])
        return OffsetTable(np.array(starts), np.array(values))

    @staticmethod
    def _probes(t: np.ndarray, lo: float, hi: float) -> list[float]:
        """Starts of the UTC days holding `t` and of the days after them (plain floats)."""
        first = int(np.floor(min(max(lo, FIRST_S), LAST_S) / DAY_S))
        last = int(np.floor(min(max(hi, FIRST_S), LAST_S) / DAY_S))
        if last - first <= MAX_RANGE_DAYS:  # every day between (and around): no sort
            days = range(max(first - PAD_DAYS, FIRST_DAY), min(last + 2 + PAD_DAYS, LAST_DAY + 2))
            return [day * DAY_S for day in days]
        finite = t[np.isfinite(t)]
        days = np.unique(np.floor(np.clip(finite, FIRST_S, LAST_S) / DAY_S))
        return (np.union1d(days, days + 1) * DAY_S).tolist()

    def _offset(self, t: float) -> float:
        offset = datetime.fromtimestamp(t, self.zone).utcoffset()
        return offset.total_seconds() if offset is not None else 0.0

    def _change(self, a: float, b: float) -> float:
        """The first whole second in (a, b] with the offset in force at b."""
        after = self._offset(b)
        lo, hi = int(a), int(b)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self._offset(mid) == after:
                hi = mid
            else:
                lo = mid
        return float(hi)


def weekday_of(wall: np.ndarray) -> np.ndarray:
    """Weekday (0 = Monday) of wall-clock seconds (`WallClock.local`); 1970-01-01 was a
    Thursday."""
    return (np.floor(np.asarray(wall, dtype=float) / DAY_S).astype(np.int64) + 3) % 7


def _finite_span(t: np.ndarray) -> tuple[float, float] | None:
    """(min, max) of the finite values of `t`; None if there are none."""
    if t.size == 0:
        return None
    lo, hi = float(t.min()), float(t.max())
    if math.isfinite(lo) and math.isfinite(hi):
        return lo, hi
    finite = t[np.isfinite(t)]
    return (float(np.min(finite)), float(np.max(finite))) if finite.size else None
