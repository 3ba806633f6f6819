"""``whyte/day/1``: one day of detections and watched spans as the store answers it
(`DayData`), on ``keys.shards(site) + "/<day>"``.

Payload: msgpack map ``{"schema": "whyte/day/1", "day", "n", "t", "x", "y",
"confidence" (NaN = none), "robot" (int32 codes into "robots"), "robots",
"coverage": {"robot", "t0", "t1", "area" (n x 4 row-major)}, "rejected"}``;
columns are float64/int32 little-endian ``bin``. `decode` raises `WireError`
(only) and checks every length and robot code, so a trainer on another
machine never indexes out of bounds on what it was sent.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from whyte.core.bounded_msgpack import Bounds, pack
from whyte.core.errors import WireError
from whyte.formats import fields
from whyte.formats.day_list import MAX_ROBOTS
from whyte.formats.fields import MAX_SEQ

__all__ = [
    "MAX_BYTES",
    "NAME",
    "SCHEMA",
    "VERSIONS",
    "CoverageSpans",
    "DayData",
    "decode",
    "encode",
]

NAME = "whyte/day"
VERSION = 1
VERSIONS = (1,)
SCHEMA = f"{NAME}/{VERSION}"
MAX_BYTES = 1 << 30  # ~29 M detections in one day
BOUNDS = Bounds(MAX_BYTES, max_array_len=MAX_ROBOTS, max_map_len=16)
KEYS = (
    "schema",
    "day",
    "n",
    "t",
    "x",
    "y",
    "confidence",
    "robot",
    "robots",
    "coverage",
    "rejected",
)
COVERAGE_KEYS = ("robot", "t0", "t1", "area")


@dataclass(frozen=True)
class CoverageSpans:
    """Watched spans of one day: robot codes (index into DayData.robots), t0, t1, area (n, 4)."""

    robot: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    area: np.ndarray


@dataclass(frozen=True, eq=False)
class DayData:
    """One day read back, sorted by t. Raw detections always; `expanded` only if asked."""

    day: str
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    confidence: np.ndarray  # NaN where a batch carried none
    robot: np.ndarray  # int32 codes into `robots`
    robots: tuple[str, ...]
    coverage: CoverageSpans
    rejected: int
    expanded: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None  # t, x, y, w
    expand_m: float | None = None
    tz: str = ""  # the time zone the shard was written with

    def __len__(self) -> int:
        return int(self.t.size)


def _f64(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _i32(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<i4").tobytes()


def encode(data: DayData) -> bytes:
    """The day's raw detections and spans (the expansion and zone stay on the store)."""
    cov = data.coverage
    doc = {
        "schema": SCHEMA,
        "day": data.day,
        "n": len(data),
        "t": _f64(data.t),
        "x": _f64(data.x),
        "y": _f64(data.y),
        "confidence": _f64(data.confidence),
        "robot": _i32(data.robot),
        "robots": list(data.robots),
        "coverage": {
            "robot": _i32(cov.robot),
            "t0": _f64(cov.t0),
            "t1": _f64(cov.t1),
            "area": _f64(cov.area),
        },
        "rejected": int(data.rejected),
    }
    return pack(doc, WireError)


def decode(payload: bytes, max_bytes: int = MAX_BYTES) -> DayData:
    """One day from bytes; raises WireError (only) on anything malformed."""
    bounds = dataclasses.replace(BOUNDS, max_bytes=max_bytes)
    doc, _ = fields.unpack_versioned(payload, bounds, {NAME: VERSIONS}, WireError, "day")
    fields.only_keys(doc, KEYS, WireError)
    robots = _robots(doc)
    n = fields.integer(doc, "n", 0, MAX_SEQ, WireError)
    return DayData(
        day=fields.name(doc, "day", WireError),
        t=fields.column(doc, "t", n, WireError),
        x=fields.column(doc, "x", n, WireError),
        y=fields.column(doc, "y", n, WireError),
        confidence=fields.column(doc, "confidence", n, WireError),
        robot=_codes(doc, "robot", n, len(robots)),
        robots=robots,
        coverage=_coverage(doc.get("coverage"), len(robots)),
        rejected=fields.integer(doc, "rejected", 0, MAX_SEQ, WireError),
    )


def _robots(doc: dict[str, Any]) -> tuple[str, ...]:
    robots = doc.get("robots")
    if not isinstance(robots, list):
        raise WireError(f"robots must be a list of names, got {fields.show(robots)}")
    return tuple(fields.as_name(r, "robots", WireError) for r in robots)


def _codes(doc: dict[str, Any], key: str, n: int, robots: int) -> np.ndarray:
    codes = fields.column(doc, key, n, WireError, fields.I32)
    if codes.size and not (int(codes.min()) >= 0 and int(codes.max()) < robots):
        raise WireError(f"{key} codes must index the {robots} robots")
    return codes


def _coverage(doc: Any, robots: int) -> CoverageSpans:
    if not isinstance(doc, dict) or set(doc) != set(COVERAGE_KEYS):
        raise WireError(f"coverage must be a map of {list(COVERAGE_KEYS)}")
    t0 = doc["t0"]
    spans = len(t0) // 8 if isinstance(t0, bytes) else 0
    return CoverageSpans(
        robot=_codes(doc, "robot", spans, robots),
        t0=fields.column(doc, "t0", spans, WireError),
        t1=fields.column(doc, "t1", spans, WireError),
        area=fields.column(doc, "area", 4 * spans, WireError).reshape(-1, 4),
    )
