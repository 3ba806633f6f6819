"""The messages of a robot's sequence space, decoded by their schema.

Detection batches (`formats.detections`), coverage reports
(`formats.coverage`) and acks (`formats.ack`) travel on a robot's keys;
ingest and the store learn which one arrived from the ``schema`` entry of
the msgpack map (the same string is the zenoh encoding schema). This module
only dispatches: each format, its dataclass, version and bound live in its
own module. Detections and coverage reports of one robot share ONE sequence
space (the robot increments ``seq`` per message, starting at 0), so
``(robot, seq)`` is the unique id used for de-duplication and acks.

`decode` raises `WireError` on anything malformed -- never another
exception -- naming the robot and seq when they could be read. Semantic
checks (finite numbers, bounds, times, site) live in `formats.validation`.
Field-by-field layout: docs/datapath-formats.md.
"""

from __future__ import annotations

from typing import Any

from whyte.core.bounded_msgpack import Bounds, unpack_map
from whyte.core.errors import WireError
from whyte.formats import ack, coverage, detections, fields
from whyte.formats.ack import MAX_ACK_EXTRA, Ack
from whyte.formats.coverage import CoverageReport
from whyte.formats.detections import DetectionBatch
from whyte.formats.fields import MAX_NAME_LEN, MAX_SEQ

__all__ = [
    "ACK_SCHEMA",
    "COVERAGE_SCHEMA",
    "DEFAULT_MAX_BYTES",
    "DETECTIONS_SCHEMA",
    "MAX_ACK_EXTRA",
    "Ack",
    "CoverageReport",
    "DetectionBatch",
    "Message",
    "WireError",
    "decode",
    "encode",
    "schema_of",
]

DETECTIONS_SCHEMA = detections.SCHEMA
COVERAGE_SCHEMA = coverage.SCHEMA
ACK_SCHEMA = ack.SCHEMA
DEFAULT_MAX_BYTES = detections.MAX_BYTES  # the largest of the three
MODULES: tuple[Any, ...] = (detections, coverage, ack)
BY_NAME = {module.NAME: module for module in MODULES}
READABLE = {module.NAME: module.VERSIONS for module in MODULES}
BY_TYPE = {DetectionBatch: detections, CoverageReport: coverage, Ack: ack}

Message = DetectionBatch | CoverageReport | Ack


def _module(msg: Message) -> Any:
    module = BY_TYPE.get(type(msg))
    if module is None:
        raise WireError(f"not a whyte message: {type(msg).__name__}")
    return module


def schema_of(msg: Message) -> str:
    """The schema string of a message, e.g. ``whyte/detections/1``."""
    return _module(msg).schema(msg)


def encode(msg: Message) -> bytes:
    """Serialise a message to msgpack bytes (raises WireError if it cannot be)."""
    return _module(msg).encode(msg)


def decode(data: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Message:
    """Parse message bytes; raises WireError (only) on anything malformed."""
    bounds = Bounds(max_bytes, max_array_len=MAX_ACK_EXTRA)
    doc = unpack_map(data, bounds, WireError, "message")
    robot, seq = _peek_id(doc)
    try:
        name, version = fields.schema_version(doc, READABLE, WireError)
        return BY_NAME[name].from_map(doc, version)
    except WireError as exc:
        raise WireError(exc.reason, robot, seq) from None


def _peek_id(doc: dict[str, Any]) -> tuple[str | None, int | None]:
    """Best-effort robot and seq of a message, for error reports."""
    robot, seq = doc.get("robot"), doc.get("seq")
    robot = robot[:MAX_NAME_LEN] if isinstance(robot, str) else None
    readable = isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq <= MAX_SEQ
    seq = seq if readable else None
    return robot, seq
