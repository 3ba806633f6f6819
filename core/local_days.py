"""Local calendar days of a site's IANA time zone, DST-correct.

The one place where whyte turns instants into local days and local days into
their [midnight, next midnight) in Unix seconds: store shards, the publisher's
re-timing, the simulator's watched hours, closed hours and the demo's replay
all use it. A local day is 23, 24 or 25 hours long across a DST change; never
add 86,400 s (or ``timedelta(days=1)`` to an aware datetime) to find the next
midnight.
"""

from __future__ import annotations

from collections.abc import Iterator
from datetime import date, datetime, timedelta

from whyte.core.timeparse import site_zone

__all__ = ["LocalDays"]

ONE_DAY = timedelta(days=1)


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
