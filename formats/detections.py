"""``whyte/detections/1``: one robot's people detections, columnar (`DetectionBatch`).

Payload: msgpack map ``{"schema", "site", "robot", "frame", "seq", "n", "t",
"x", "y", "c"}``; the columns are raw little-endian float64 ``bin`` (``c``,
the confidence, may be nil), so a 1000-detection batch encodes and decodes in
tens of microseconds. `decode` checks structure only and raises `WireError`
(only); what the numbers mean is checked by `formats.validation`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from whyte.core.bounded_msgpack import Bounds, pack
from whyte.core.errors import WireError
from whyte.formats import fields
from whyte.formats.fields import MAX_SEQ

__all__ = [
    "MAX_BYTES",
    "NAME",
    "SCHEMA",
    "VERSIONS",
    "DetectionBatch",
    "decode",
    "encode",
    "schema",
]

NAME = "whyte/detections"
VERSION = 1
VERSIONS = (1,)
SCHEMA = f"{NAME}/{VERSION}"
MAX_BYTES = 16 * 1024 * 1024  # ~700 k detections
COLUMNS = ("t", "x", "y")
KEYS = ("schema", "site", "robot", "frame", "seq", "n", *COLUMNS, "c")


@dataclass(frozen=True, eq=False)
class DetectionBatch:
    """People detections of one robot, columnar: t (Unix s), x, y (m, in `frame`)."""

    site: str
    robot: str
    frame: str
    seq: int
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    confidence: np.ndarray | None = None
    version: int = VERSION

    def __post_init__(self) -> None:
        for column in COLUMNS:
            object.__setattr__(self, column, np.asarray(getattr(self, column), dtype=np.float64))
        if self.confidence is not None:
            object.__setattr__(self, "confidence", np.asarray(self.confidence, dtype=np.float64))

    def __len__(self) -> int:
        return int(self.t.size)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, DetectionBatch):
            return NotImplemented
        return (
            (self.site, self.robot, self.frame, self.seq, self.version)
            == (other.site, other.robot, other.frame, other.seq, other.version)
            and _same(self.confidence, other.confidence)
            and all(_same(getattr(self, c), getattr(other, c)) for c in COLUMNS)
        )

    __hash__ = None  # type: ignore[assignment]


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return np.array_equal(a, b, equal_nan=True)


def schema(batch: DetectionBatch) -> str:
    """The schema string of `batch` (WireError for a version this build cannot write)."""
    return fields.schema_to_write(
        NAME, batch.version, VERSIONS, partial(WireError, robot=batch.robot, seq=batch.seq)
    )


def to_map(batch: DetectionBatch) -> dict[str, Any]:
    """The msgpack map of a batch (raises WireError if a column has the wrong shape)."""
    n = batch.t.size
    columns = {"t": batch.t, "x": batch.x, "y": batch.y, "c": batch.confidence}
    doc: dict[str, Any] = {
        "schema": schema(batch),
        "site": batch.site,
        "robot": batch.robot,
        "seq": int(batch.seq),
        "frame": batch.frame,
        "n": int(n),
    }
    for key, values in columns.items():
        if values is None:
            doc[key] = None
        elif values.ndim != 1 or values.size != n:
            raise WireError(
                f"column {key} has shape {values.shape}, expected ({n},)", batch.robot, batch.seq
            )
        else:
            doc[key] = np.ascontiguousarray(values, dtype="<f8").tobytes()
    return doc


def from_map(doc: dict[str, Any], version: int) -> DetectionBatch:
    """A batch from its (already unpacked, schema-checked) msgpack map."""
    fields.only_keys(doc, KEYS, WireError)
    n = fields.integer(doc, "n", 0, MAX_SEQ, WireError)
    columns = {key: fields.column(doc, key, n, WireError) for key in COLUMNS}
    confidence = None if doc.get("c") is None else fields.column(doc, "c", n, WireError)
    return DetectionBatch(
        site=fields.name(doc, "site", WireError),
        robot=fields.name(doc, "robot", WireError),
        frame=fields.name(doc, "frame", WireError),
        seq=fields.integer(doc, "seq", 0, MAX_SEQ, WireError),
        confidence=confidence,
        version=version,
        **columns,
    )


def encode(batch: DetectionBatch) -> bytes:
    return pack(to_map(batch), partial(WireError, robot=batch.robot, seq=batch.seq))


def decode(data: bytes, max_bytes: int = MAX_BYTES) -> DetectionBatch:
    """A batch from bytes; raises WireError (only) on anything malformed."""
    bounds = Bounds(max_bytes)
    return from_map(*fields.unpack_versioned(data, bounds, {NAME: VERSIONS}, WireError, "batch"))
