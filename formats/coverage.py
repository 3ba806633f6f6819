"""``whyte/coverage/1``: a robot watched an area over a span of time (`CoverageReport`).

Payload: msgpack map ``{"schema", "site", "robot", "seq", "t0", "t1", "area":
[xmin, xmax, ymin, ymax]}``. A report shares its robot's sequence space with
the detection batches. `decode` checks structure only and raises `WireError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

from whyte.core.bounded_msgpack import Bounds, pack
from whyte.core.errors import WireError
from whyte.formats import fields
from whyte.formats.fields import MAX_SEQ

__all__ = [
    "MAX_BYTES",
    "NAME",
    "SCHEMA",
    "VERSIONS",
    "CoverageReport",
    "decode",
    "encode",
    "schema",
]

NAME = "whyte/coverage"
VERSION = 1
VERSIONS = (1,)
SCHEMA = f"{NAME}/{VERSION}"
MAX_BYTES = 4096  # a report is ~100 bytes
KEYS = ("schema", "site", "robot", "seq", "t0", "t1", "area")


@dataclass(frozen=True)
class CoverageReport:
    """Robot `robot` watched `area` (xmin, xmax, ymin, ymax, m) from t0 to t1 (Unix s)."""

    site: str
    robot: str
    seq: int
    t0: float
    t1: float
    area: tuple[float, float, float, float]
    version: int = VERSION

    def __post_init__(self) -> None:
        object.__setattr__(self, "area", tuple(float(v) for v in self.area))
        object.__setattr__(self, "t0", float(self.t0))
        object.__setattr__(self, "t1", float(self.t1))


def schema(report: CoverageReport) -> str:
    """The schema string of `report` (WireError for a version this build cannot write)."""
    return fields.schema_to_write(
        NAME, report.version, VERSIONS, partial(WireError, robot=report.robot, seq=report.seq)
    )


def to_map(report: CoverageReport) -> dict[str, Any]:
    head = {"schema": schema(report), "site": report.site, "robot": report.robot}
    return {
        **head,
        "seq": int(report.seq),
        "t0": report.t0,
        "t1": report.t1,
        "area": [*report.area],
    }


def from_map(doc: dict[str, Any], version: int) -> CoverageReport:
    """A report from its (already unpacked, schema-checked) msgpack map."""
    fields.only_keys(doc, KEYS, WireError)
    area = doc.get("area")
    if not isinstance(area, list) or len(area) != 4:
        raise WireError("area must be a list [xmin, xmax, ymin, ymax]")
    site, robot = fields.name(doc, "site", WireError), fields.name(doc, "robot", WireError)
    seq = fields.integer(doc, "seq", 0, MAX_SEQ, WireError)
    t0, t1 = fields.number(doc, "t0", WireError), fields.number(doc, "t1", WireError)
    xmin, xmax, ymin, ymax = (fields.as_number(v, "area", WireError) for v in area)
    return CoverageReport(site, robot, seq, t0, t1, (xmin, xmax, ymin, ymax), version)


def encode(report: CoverageReport) -> bytes:
    return pack(to_map(report), partial(WireError, robot=report.robot, seq=report.seq))


def decode(data: bytes, max_bytes: int = MAX_BYTES) -> CoverageReport:
    """A report from bytes; raises WireError (only) on anything malformed."""
    bounds = Bounds(max_bytes)
    return from_map(*fields.unpack_versioned(data, bounds, {NAME: VERSIONS}, WireError, "report"))
