"""LocalDays: the one local-day / local-midnight arithmetic, across DST changes."""

from __future__ import annotations

from datetime import date, datetime
from zoneinfo import ZoneInfo

import pytest

from whyte.core.local_days import LocalDays


@pytest.mark.parametrize(
    ("tz", "day", "hours"),
    [
        ("Europe/London", date(2026, 3, 29), 23),  # clocks forward
        ("Europe/London", date(2026, 10, 25), 25),  # clocks back
        ("America/New_York", date(2026, 3, 8), 23),
        ("UTC", date(2026, 3, 29), 24),
    ],
)
def test_a_local_day_lasts_23_24_or_25_hours(tz, day, hours):
    days = LocalDays(tz)
    assert days.end(day) - days.start(day) == hours * 3600
    assert (
        days.start(day) == datetime(day.year, day.month, day.day, tzinfo=ZoneInfo(tz)).timestamp()
    )


def test_day_of_and_midnight_at_the_boundaries():
    days = LocalDays("Europe/London")
    day = date(2026, 10, 25)
    start, end = days.start(day), days.end(day)
    assert days.day_of(start) == day and days.midnight(start) == start
    assert days.day_of(end - 1e-3) == day and days.midnight(end - 1e-3) == start
    assert days.day_of(end) == date(2026, 10, 26)
    assert days.at(day, 24.0) == start + 86_400 < end  # elapsed hours, not wall clock


def test_days_lists_every_day_once():
    days = LocalDays("Europe/London")
    got = list(days.days(date(2026, 3, 28), date(2026, 3, 30)))
    assert got == [date(2026, 3, 28), date(2026, 3, 29), date(2026, 3, 30)]
    assert list(days.days(date(2026, 3, 30), date(2026, 3, 28))) == []


def test_errors_use_the_callers_exception_class():
    class Mine(ValueError):
        pass

    with pytest.raises(Mine, match="unknown time zone 'Mars/Olympus'"):
        LocalDays("Mars/Olympus", Mine)
    with pytest.raises(ValueError, match="has no local day"):
        LocalDays("UTC").day_of(1e300)
