"""Times and durations as people type them, resolved in the site's time zone.

Accepted times (case does not matter)::

    2026-12-15T09:00+01:00     ISO 8601 with an offset (or ``Z``)
    2026-12-15T09:00           ISO 8601 without an offset: local time of the site
    2026-12-15                 midnight (site time) of that date
    now                        the current time
    now+2h, now - 30m          the current time plus or minus a duration
    today 14:00, today         today (site time) at 14:00, or at midnight
    tomorrow 09:00, yesterday 18:00
    14:00                      today at 14:00
    monday 08:30, mon 08:30    the next Monday at 08:30 strictly after now
                               (today is used if that time is still ahead)

Any of them may be followed by ``+ DURATION`` or ``- DURATION``
(``tomorrow 09:00 + 30m``). Durations are numbers with units ``w``, ``d``,
``h``, ``m``, ``s``, in decreasing order: ``30m``, ``1h30m``, ``2h``, ``1d``,
``1.5h``, ``90s``. Duration arithmetic is elapsed time (``1d`` = 24 h, also
across a daylight-saving change); day words (``tomorrow``) are calendar days.

Bad input raises ``ValueError`` with a message that says what was expected.
"""

from __future__ import annotations

import re
from datetime import UTC, date, datetime, time, timedelta, tzinfo
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

__all__ = ["format_duration", "parse_closed_hours", "parse_duration", "parse_time", "site_zone"]

_UNITS_S = {"w": 604_800.0, "d": 86_400.0, "h": 3_600.0, "m": 60.0, "s": 1.0}
_DURATION = re.compile(
    r"^(?:(\d+(?:\.\d+)?)w)?(?:(\d+(?:\.\d+)?)d)?(?:(\d+(?:\.\d+)?)h)?"
    r"(?:(\d+(?:\.\d+)?)m)?(?:(\d+(?:\.\d+)?)s)?$"
)
_OFFSET = re.compile(r"^(?P<base>.*?)\s*(?P<sign>[+-])\s*(?P<dur>[0-9][0-9.wdhms]*)$")
_CLOCK = re.compile(r"^(\d{1,2}):(\d{2})(?::(\d{2}))?$")
_WEEKDAYS = ("monday", "tuesday", "wednesday", "thursday", "friday", "saturday", "sunday")
_DAY_WORDS = {"yesterday": -1, "today": 0, "tomorrow": 1}
_HELP = (
    "expected ISO 8601 with a zone (2026-12-15T09:00+01:00), 'now', 'now+2h', "
    "'today 14:00', 'tomorrow 09:00' or 'monday 08:30'"
)


def site_zone(name: str | tzinfo) -> tzinfo:
    """The time zone of a site from its IANA name (``Europe/London``): the one check of a
    zone name, from settings, flags, snapshots or files, and its one wording."""
    if isinstance(name, tzinfo):
        return name
    try:
        return ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError, TypeError):
        raise ValueError(
            f"unknown time zone {name!r}: expected an IANA name such as 'Europe/London' or 'UTC'"
        ) from None


def parse_duration(text: str) -> float:
    """Seconds in a duration such as ``30m``, ``1h30m``, ``2h``, ``1d``; must be positive."""
    compact = re.sub(r"\s+", "", str(text).strip().lower())
    match = _DURATION.match(compact)
    if not compact or match is None or not any(match.groups()):
        raise ValueError(
            f"bad duration {text!r}: expected a number with units w, d, h, m, s "
            f"such as '30m', '1h30m', '2h' or '1d'"
        )
    seconds = sum(
        float(value) * _UNITS_S[unit]
        for value, unit in zip(match.groups(), "wdhms", strict=True)
        if value
    )
    if seconds <= 0:
        raise ValueError(f"bad duration {text!r}: must be longer than zero")
    return seconds


def parse_closed_hours(value) -> tuple[float, float]:
    """'19:00-07:00' or (19, 7) → (19.0, 7.0) local hours; start == end is rejected."""
    if isinstance(value, str):
        try:
            a, b = value.replace(" ", "").split("-")
            hours = tuple(int(p.split(":")[0]) + int(p.split(":")[1]) / 60.0 for p in (a, b))
        except (ValueError, IndexError):
            raise ValueError(f"closed hours must look like HH:MM-HH:MM, got {value!r}") from None
    else:
        try:
            hours = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise ValueError(
                f"closed hours must be 'HH:MM-HH:MM' or (start_h, end_h), got {value!r}"
            ) from None
        if len(hours) != 2:
            raise ValueError(f"closed hours need a start and an end, got {value!r}")
    start, end = hours
    if not (0 <= start <= 24 and 0 <= end <= 24) or start == end:
        raise ValueError(f"closed hours must be two different times of day, got {value!r}")
    return start, end


def format_duration(seconds: float) -> str:
    """A short human form: ``1d``, ``7d``, ``12h``, ``1h30m``, ``1d2h``, ``45s`` (whole seconds)."""
    days, rest = divmod(round(float(seconds)), 86_400)
    hours, rest = divmod(rest, 3600)
    minutes, secs = divmod(rest, 60)
    parts = [
        f"{value}{unit}"
        for value, unit in zip((days, hours, minutes, secs), "dhms", strict=True)
        if value
    ]
    return "".join(parts) or "0s"


def parse_time(
    text: str, tz: str | tzinfo = "UTC", now: datetime | float | None = None
) -> datetime:
    """An aware datetime from `text` (see the module docstring), in zone `tz` unless explicit.

    `now` (an aware datetime or Unix seconds) makes relative forms reproducible.
    """
    zone = site_zone(tz)
    current = _as_now(now, zone)
    raw = str(text).strip()
    if not raw:
        raise ValueError(f"empty time: {_HELP}")
    value = _parse_base(raw, zone, current)
    if value is not None:
        return value
    match = _OFFSET.match(raw)
    if match:
        base = _parse_base(match["base"].strip() or "now", zone, current)
        if base is not None:
            seconds = parse_duration(match["dur"])
            delta = timedelta(seconds=seconds if match["sign"] == "+" else -seconds)
            return (base.astimezone(UTC) + delta).astimezone(base.tzinfo)
    raise ValueError(f"bad time {text!r}: {_HELP}")


def _as_now(now: datetime | float | None, zone: tzinfo) -> datetime:
    if now is None:
        return datetime.now(zone)
    if isinstance(now, datetime):
        if now.tzinfo is None:
            raise ValueError("now must be an aware datetime")
        return now.astimezone(zone)
    return datetime.fromtimestamp(float(now), zone)


def _parse_base(text: str, zone: tzinfo, now: datetime) -> datetime | None:
    """A time without a trailing offset, or None if `text` is not one."""
    lowered = " ".join(text.lower().split())
    if lowered == "now":
        return now
    words = lowered.split(" ")
    if len(words) > 2:
        return None
    clock = _clock(words[1]) if len(words) == 2 else None
    if len(words) == 2 and clock is None:
        return None
    head = words[0]
    if head in _DAY_WORDS:
        day = now.date() + timedelta(days=_DAY_WORDS[head])
        return _local(day, clock or time(0, 0), zone)
    weekday = _weekday(head)
    if weekday is not None:
        return _next_weekday(weekday, clock or time(0, 0), zone, now)
    if len(words) == 1 and _clock(head) is not None:
        return _local(now.date(), _clock(head), zone)  # type: ignore[arg-type]
    if len(words) == 1:
        return _iso(text, zone)
    return None


def _clock(word: str) -> time | None:
    match = _CLOCK.match(word)
    if match is None:
        return None
    hour, minute, second = int(match[1]), int(match[2]), int(match[3] or 0)
    if hour > 23 or minute > 59 or second > 59:
        raise ValueError(f"bad clock time {word!r}: expected HH:MM between 00:00 and 23:59")
    return time(hour, minute, second)


def _weekday(word: str) -> int | None:
    if len(word) < 3:
        return None
    for index, name in enumerate(_WEEKDAYS):
        if name.startswith(word):
            return index
    return None


def _next_weekday(weekday: int, clock: time, zone: tzinfo, now: datetime) -> datetime:
    days_ahead = (weekday - now.weekday()) % 7
    candidate = _local(now.date() + timedelta(days=days_ahead), clock, zone)
    if candidate <= now:
        candidate = _local(now.date() + timedelta(days=days_ahead + 7), clock, zone)
    return candidate


def _local(day: date, clock: time, zone: tzinfo) -> datetime:
    return datetime.combine(day, clock, tzinfo=zone)


def _iso(text: str, zone: tzinfo) -> datetime | None:
    candidate = text.strip()
    if not re.match(r"^\d{4}-\d{2}-\d{2}", candidate):
        return None
    if candidate.endswith(("z", "Z")):
        candidate = candidate[:-1] + "+00:00"
    try:
        value = datetime.fromisoformat(candidate.replace(" ", "T", 1))
    except ValueError:
        raise ValueError(
            f"bad ISO 8601 time {text!r}: expected e.g. 2026-12-15T09:00+01:00"
        ) from None
    return value.replace(tzinfo=zone) if value.tzinfo is None else value
