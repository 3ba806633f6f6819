"""``whyte/days/1``: the store's list of the days it holds (`DayInfo`), answered on
``keys.shards(site)``.

Payload: msgpack map ``{"schema": "whyte/days/1", "days": [{"day", "detections",
"records", "coverage_spans", "coverage_s", "robots", "closed", "bytes",
"late_records", "rejected", "t_min", "t_max", "path"}, ...]}``, oldest day
first. `decode` raises `WireError` (only): a trainer that reads the list
from another machine trusts nothing in it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from datetime import date
from typing import Any

from whyte.core.bounded_msgpack import Bounds, pack
from whyte.core.errors import WireError
from whyte.formats import fields
from whyte.formats.fields import MAX_NAME_LEN, MAX_SEQ

__all__ = ["MAX_BYTES", "MAX_DAYS", "NAME", "SCHEMA", "VERSIONS", "DayInfo", "decode", "encode"]

NAME = "whyte/days"
VERSION = 1
VERSIONS = (1,)
SCHEMA = f"{NAME}/{VERSION}"
MAX_DAYS = 100_000  # 270 years of days
MAX_ROBOTS = 4096  # robots that contributed to one day
MAX_PATH = 4096
MAX_BYTES = 64 * 1024 * 1024
BOUNDS = Bounds(MAX_BYTES, max_str_len=MAX_PATH, max_array_len=MAX_DAYS, max_map_len=16)
COUNTS = ("detections", "records", "coverage_spans", "bytes", "late_records", "rejected")


@dataclass(frozen=True)
class DayInfo:
    """What the store holds of one day: its counts, span, robots, and whether it is closed."""

    day: str
    detections: int
    records: int
    coverage_spans: int
    coverage_s: float  # summed over robots (overlaps between robots counted twice)
    robots: tuple[str, ...]
    closed: bool
    bytes: int
    late_records: int  # appended after the day was closed and compacted (not yet recompacted)
    rejected: int  # tombstones of rejected seqs
    t_min: float | None
    t_max: float | None
    path: str


KEYS = tuple(f.name for f in dataclasses.fields(DayInfo))


def encode(days: list[DayInfo]) -> bytes:
    listing = [{**dataclasses.asdict(info), "robots": list(info.robots)} for info in days]
    return pack({"schema": SCHEMA, "days": listing}, WireError)


def decode(data: bytes, max_bytes: int = MAX_BYTES) -> list[DayInfo]:
    """The day list from bytes; raises WireError (only) on anything malformed."""
    bounds = dataclasses.replace(BOUNDS, max_bytes=max_bytes)
    doc, _ = fields.unpack_versioned(data, bounds, {NAME: VERSIONS}, WireError, "day list")
    fields.only_keys(doc, ("schema", "days"), WireError)
    days = doc.get("days")
    if not isinstance(days, list):
        raise WireError(f"days must be a list, got {fields.show(days)}")
    return [_day(entry) for entry in days]


def _day(entry: Any) -> DayInfo:
    if not isinstance(entry, dict) or set(entry) != set(KEYS):
        raise WireError(f"a day entry must be a map of {list(KEYS)}")
    robots = entry["robots"]
    if not isinstance(robots, list) or len(robots) > MAX_ROBOTS:
        raise WireError(f"robots must be a list of at most {MAX_ROBOTS} names")
    counts = {key: fields.integer(entry, key, 0, MAX_SEQ, WireError) for key in COUNTS}
    return DayInfo(
        day=_day_name(entry),
        coverage_s=fields.number(entry, "coverage_s", WireError),
        robots=tuple(fields.as_name(r, "robots", WireError) for r in robots),
        closed=_flag(entry, "closed"),
        t_min=_optional_number(entry, "t_min"),
        t_max=_optional_number(entry, "t_max"),
        path=fields.name(entry, "path", WireError, MAX_PATH),
        **counts,
    )


def _day_name(entry: dict[str, Any]) -> str:
    text = fields.name(entry, "day", WireError, MAX_NAME_LEN)
    try:
        date.fromisoformat(text)
    except ValueError:
        raise WireError(f"day {fields.show(text)} is not YYYY-MM-DD") from None
    return text


def _flag(entry: dict[str, Any], key: str) -> bool:
    value = entry[key]
    if not isinstance(value, bool):
        raise WireError(f"{key} must be true or false, got {fields.show(value)}")
    return value


def _optional_number(entry: dict[str, Any], key: str) -> float | None:
    return None if entry[key] is None else fields.number(entry, key, WireError)
