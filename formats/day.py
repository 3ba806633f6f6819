"""Wire formats the store answers with: one day of detections, and the list of days.

``whyte/day/1`` is a day as msgpack columns (`day_payload`, read back by
`read_day_payload`); ``whyte/days/1`` is ``{"schema", "days": [...]}``, the
store's day listing. Both are answered on ``keys.shards(site)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from whyte.core.errors import DataError

DAY_SCHEMA = "whyte/day/1"
DAYS_SCHEMA = "whyte/days/1"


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


def day_payload(data: DayData) -> bytes:
    """One day as msgpack columns: float64/int32 little-endian ``bin`` arrays.

    ``{"schema": "whyte/day/1", "day", "n", "t", "x", "y", "confidence" (NaN = none),
    "robot" (int32 codes into "robots"), "robots", "coverage": {"robot", "t0", "t1",
    "area" (n x 4 row-major)}, "rejected"}``
    """
    cov = data.coverage
    doc = {
        "schema": DAY_SCHEMA,
        "day": data.day,
        "n": len(data),
        "t": _f64(data.t),
        "x": _f64(data.x),
        "y": _f64(data.y),
        "confidence": _f64(data.confidence),
        "robot": np.ascontiguousarray(data.robot, dtype="<i4").tobytes(),
        "robots": list(data.robots),
        "coverage": {
            "robot": np.ascontiguousarray(cov.robot, dtype="<i4").tobytes(),
            "t0": _f64(cov.t0),
            "t1": _f64(cov.t1),
            "area": _f64(cov.area),
        },
        "rejected": int(data.rejected),
    }
    return msgpack.packb(doc, use_bin_type=True)


def read_day_payload(payload: bytes) -> dict[str, Any]:
    """Inverse of `day_payload` (for trainers and tests): numpy columns."""
    doc = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=1 << 30)
    if not isinstance(doc, dict) or doc.get("schema") != DAY_SCHEMA:
        raise DataError("not a whyte day payload")
    out = dict(doc)
    for name in ("t", "x", "y", "confidence"):
        out[name] = np.frombuffer(doc[name], dtype="<f8")
    out["robot"] = np.frombuffer(doc["robot"], dtype="<i4")
    cov = doc["coverage"]
    out["coverage"] = {
        "robot": np.frombuffer(cov["robot"], dtype="<i4"),
        "t0": np.frombuffer(cov["t0"], dtype="<f8"),
        "t1": np.frombuffer(cov["t1"], dtype="<f8"),
        "area": np.frombuffer(cov["area"], dtype="<f8").reshape(-1, 4),
    }
    return out
