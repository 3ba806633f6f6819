"""LocalDays: the one local-day / local-midnight arithmetic, across DST changes."""

from __future__ import annotations

from datetime import date, datetime
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from whyte.core.local_days import LocalDays, WallClock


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


# -- WallClock: instants to the site's wall-clock seconds, vectorised ----------------
AUTUMN_2017 = 1_509_238_800.0  # 2017-10-29 01:00 UTC: London's clocks go back (02:00 BST)
SPRING_2017 = 1_490_490_000.0  # 2017-03-26 01:00 UTC: London's clocks go forward


def _scalar_local(t: float, tz: str) -> float:
    return t + datetime.fromtimestamp(t, ZoneInfo(tz)).utcoffset().total_seconds()


@pytest.mark.parametrize(
    "tz", ["Europe/London", "America/New_York", "Australia/Lord_Howe", "Asia/Kolkata", "UTC"]
)
def test_wall_clock_matches_zoneinfo_at_every_instant_across_both_changes(tz):
    rng = np.random.default_rng(3)
    # a year of random instants (both changes of each hemisphere), and each
    # change's neighbourhood to the second
    t = np.concatenate(
        [
            rng.uniform(1.483e9, 1.515e9, 3000),
            AUTUMN_2017 + np.arange(-5, 6) * 0.5,
            SPRING_2017 + np.arange(-5, 6) * 0.5,
        ]
    ).reshape(2, -1)
    got = WallClock(tz).local(t)
    want = np.vectorize(lambda v: _scalar_local(v, tz))(t)
    assert got.shape == t.shape
    np.testing.assert_array_equal(got, want)


def test_the_autumn_repeat_shows_one_wall_clock_hour_twice_and_utc_picks_the_first():
    clock = WallClock("Europe/London")
    before, after = AUTUMN_2017 - 1800.0, AUTUMN_2017 + 1800.0  # 01:30 BST, 01:30 GMT
    wall = clock.local(np.array([before, after]))
    assert wall[0] == wall[1]
    assert clock.utc(wall).tolist() == [before, before]


def test_the_spring_gap_is_a_wall_clock_hour_no_instant_has():
    clock = WallClock("Europe/London")
    wall = clock.local(np.array([SPRING_2017 - 1e-3, SPRING_2017]))
    assert wall[1] - wall[0] == pytest.approx(3600.0, abs=1e-2)  # 00:59:59.999 then 02:00
    in_gap = wall[0] + np.array([1.0, 1800.0, 3599.0])  # 01:00:01 .. 01:59:59 local
    assert clock.utc(in_gap).tolist() == [SPRING_2017] * 3


def test_utc_inverts_local_away_from_the_repeat_and_the_gap():
    clock = WallClock("America/New_York")
    t = np.random.default_rng(5).uniform(1.45e9, 1.55e9, 5000).round()
    wall = clock.local(t)
    repeated = np.abs(clock.local(t - 3600.0) - wall) < 3600.0  # within an hour of a repeat
    back = clock.utc(wall)
    np.testing.assert_array_equal(back[~repeated], t[~repeated])
    np.testing.assert_array_equal(clock.local(back), wall)


def test_wall_clock_far_apart_times_and_hostile_values():
    clock = WallClock("Europe/London")
    t = np.array([0.0, 1.5e9, 4.1e9, 1e18, -1e18, np.nan])
    wall = clock.local(t)
    assert wall[:3].tolist() == [_scalar_local(v, "Europe/London") for v in t[:3]]
    assert np.isfinite(wall[3:5]).all() and np.isnan(wall[5])
    assert clock.local(np.empty(0)).size == 0
    with pytest.raises(ValueError, match="unknown time zone"):
        WallClock("Mars/Olympus")


def test_wall_times_of_a_day_follow_the_clock_not_elapsed_hours():
    days = LocalDays("Europe/London")
    autumn, spring = date(2017, 10, 29), date(2017, 3, 26)
    assert days.wall(autumn, 19.0) == days.start(autumn) + 20 * 3600  # a 25-hour day
    assert days.wall(spring, 19.0) == days.start(spring) + 18 * 3600  # a 23-hour day
    assert days.wall(autumn, 1.5) == AUTUMN_2017 - 1800  # the first 01:30
    assert days.wall(spring, 1.5) == SPRING_2017  # no 01:30: the change
    assert days.wall(autumn, 24.0) == days.end(autumn)


def test_days_later_keeps_the_wall_clock_across_a_change():
    clock = WallClock("Europe/London")
    noon = np.array([AUTUMN_2017 - 13 * 3600.0])  # Saturday 28 Oct 2017 12:00 BST
    assert (clock.days_later(noon) - noon).tolist() == [25 * 3600.0]
    assert (clock.days_later(noon, 7) - noon).tolist() == [7 * 86_400.0 + 3600.0]
