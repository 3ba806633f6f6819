"""Times and durations as typed on the command line (core/timeparse.py)."""

from datetime import UTC, datetime, timedelta
from zoneinfo import ZoneInfo

import pytest
from hypothesis import given
from hypothesis import strategies as st

from whyte.core.timeparse import format_duration, parse_duration, parse_time

PRAGUE = ZoneInfo("Europe/Prague")
# Monday 14 December 2026, 10:15 in Prague (UTC+1)
NOW = datetime(2026, 12, 14, 10, 15, tzinfo=PRAGUE)


def at(text: str, tz: str = "Europe/Prague") -> datetime:
    return parse_time(text, tz, now=NOW)


@pytest.mark.parametrize(
    ("text", "seconds"),
    [
        ("30m", 1800),
        ("1h30m", 5400),
        ("2h", 7200),
        ("1d", 86400),
        ("1w", 604800),
        ("90s", 90),
        ("1.5h", 5400),
        (" 1h 30m ", 5400),
        ("1D", 86400),
        ("2d12h", 216000),
    ],
)
def test_durations(text, seconds):
    assert parse_duration(text) == seconds


@pytest.mark.parametrize("text", ["", "30", "m", "-1h", "0m", "1x", "30m1h", "h1", "1h-"])
def test_bad_durations_say_what_is_expected(text):
    with pytest.raises(ValueError, match="duration"):
        parse_duration(text)


@given(st.integers(min_value=1, max_value=40 * 86400))
def test_format_duration_round_trips(seconds):
    assert parse_duration(format_duration(seconds)) == pytest.approx(seconds, rel=1e-3)


def test_iso_with_offset_keeps_its_offset():
    value = at("2026-12-15T09:00+01:00")
    assert value.utcoffset() == timedelta(hours=1)
    assert value.timestamp() == datetime(2026, 12, 15, 8, 0, tzinfo=UTC).timestamp()
    assert at("2026-12-15T08:00Z").timestamp() == value.timestamp()


def test_iso_without_offset_is_site_time():
    assert at("2026-12-15T09:00") == datetime(2026, 12, 15, 9, 0, tzinfo=PRAGUE)
    assert at("2026-12-15") == datetime(2026, 12, 15, 0, 0, tzinfo=PRAGUE)


def test_relative_times():
    assert at("now") == NOW
    assert at("now+2h") == NOW + timedelta(hours=2)
    assert at("now - 30m") == NOW - timedelta(minutes=30)
    assert at("+1h30m") == NOW + timedelta(minutes=90)
    assert at("today 14:00") == datetime(2026, 12, 14, 14, 0, tzinfo=PRAGUE)
    assert at("14:00") == datetime(2026, 12, 14, 14, 0, tzinfo=PRAGUE)
    assert at("Tomorrow 09:00") == datetime(2026, 12, 15, 9, 0, tzinfo=PRAGUE)
    assert at("yesterday 18:00") == datetime(2026, 12, 13, 18, 0, tzinfo=PRAGUE)
    assert at("today") == datetime(2026, 12, 14, 0, 0, tzinfo=PRAGUE)
    assert at("tomorrow 09:00 + 30m") == datetime(2026, 12, 15, 9, 30, tzinfo=PRAGUE)


def test_weekdays_mean_the_next_one():
    # NOW is a Monday at 10:15: Monday 08:30 has passed, so it is next week's.
    assert at("monday 08:30") == datetime(2026, 12, 21, 8, 30, tzinfo=PRAGUE)
    assert at("monday 11:00") == datetime(2026, 12, 14, 11, 0, tzinfo=PRAGUE)
    assert at("wed 07:00") == datetime(2026, 12, 16, 7, 0, tzinfo=PRAGUE)
    assert at("sunday") == datetime(2026, 12, 20, 0, 0, tzinfo=PRAGUE)


def test_relative_times_are_in_the_site_zone():
    london = parse_time("today 09:00", "Europe/London", now=NOW)
    assert london.utcoffset() == timedelta(0)
    assert london.hour == 9


def test_duration_arithmetic_is_elapsed_across_dst():
    # Prague leaves summer time on 2026-10-25 at 03:00 local.
    before = datetime(2026, 10, 24, 12, 0, tzinfo=PRAGUE)
    after = parse_time("now+1d", PRAGUE, now=before)
    assert after.timestamp() - before.timestamp() == 86400
    assert after.hour == 11  # wall clock moved back one hour


@pytest.mark.parametrize(
    "text",
    [
        "",
        "soon",
        "today 25:00",
        "today 9",
        "tomorrow at 9",
        "2026-13-01T09:00+01:00",
        "now+",
        "now+2",
        "mo 09:00",
        "now 14:00",
        "12:61",
    ],
)
def test_bad_times_raise_a_clear_value_error(text):
    with pytest.raises(ValueError) as info:
        at(text)
    assert "\n" not in str(info.value)
    assert len(str(info.value)) < 200


def test_unknown_zone():
    with pytest.raises(ValueError, match="time zone"):
        parse_time("now", "Mars/Olympus")


@given(
    st.datetimes(
        min_value=datetime(1990, 1, 1),
        max_value=datetime(2090, 1, 1),
        timezones=st.sampled_from([PRAGUE, ZoneInfo("America/New_York"), UTC]),
    )
)
def test_iso_output_parses_back_to_the_same_instant(moment):
    text = moment.isoformat()
    assert parse_time(text, "Asia/Tokyo").timestamp() == moment.timestamp()


@given(st.integers(min_value=1, max_value=10 * 86400), st.sampled_from(["+", "-"]))
def test_offsets_are_elapsed_seconds(seconds, sign):
    shifted = parse_time(f"now {sign} {format_duration(seconds)}", PRAGUE, now=NOW)
    delta = shifted.timestamp() - NOW.timestamp()
    assert delta == (seconds if sign == "+" else -seconds)
