"""Wire formats of the data path: detection batches, coverage reports, acks.

Each message is one msgpack map whose ``schema`` entry names the format and
its version (``whyte/detections/1``, ``whyte/coverage/1``, ``whyte/ack/1``);
the same string is the zenoh encoding schema (``query.bus.encoding``).
Columns travel as raw little-endian float64 bytes (msgpack ``bin``) so that a
1000-detection batch encodes and decodes in tens of microseconds.

Detections and coverage reports of one robot share ONE sequence space (the
robot increments ``seq`` per message, starting at 0), so ``(robot, seq)`` is
the unique id used for de-duplication and acknowledgements.

`decode` checks structure only (types, lengths, schema, version) and raises
`WireError` on anything malformed -- never another exception. Semantic
checks (finite numbers, bounds, times, site) live in `formats.validation`.
Field-by-field layout: docs/datapath-formats.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from whyte.core.errors import WireError

__all__ = [
    "ACK_SCHEMA",
    "COVERAGE_SCHEMA",
    "DEFAULT_MAX_BYTES",
    "DETECTIONS_SCHEMA",
    "Ack",
    "CoverageReport",
    "DetectionBatch",
    "WireError",
    "decode",
    "encode",
    "schema_of",
]

VERSION = 1
DETECTIONS = "whyte/detections"
COVERAGE = "whyte/coverage"
ACK = "whyte/ack"
DETECTIONS_SCHEMA = f"{DETECTIONS}/{VERSION}"
COVERAGE_SCHEMA = f"{COVERAGE}/{VERSION}"
ACK_SCHEMA = f"{ACK}/{VERSION}"
SUPPORTED_VERSIONS = {DETECTIONS: (1,), COVERAGE: (1,), ACK: (1,)}

DEFAULT_MAX_BYTES = 16 * 1024 * 1024  # 16 MiB: ~700 k detections
MAX_NAME_LEN = 128  # site, robot, frame
MAX_ACK_EXTRA = 4096  # seqs listed above stored_through in one ack
MAX_SEQ = 2**63 - 1
_F64 = np.dtype("<f8")
_ITEM = _F64.itemsize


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
        for name in ("t", "x", "y"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        if self.confidence is not None:
            object.__setattr__(self, "confidence", np.asarray(self.confidence, dtype=np.float64))

    def __len__(self) -> int:
        return int(self.t.size)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, DetectionBatch):
            return NotImplemented
        same_conf = (self.confidence is None and other.confidence is None) or (
            self.confidence is not None
            and other.confidence is not None
            and np.array_equal(self.confidence, other.confidence, equal_nan=True)
        )
        return (
            (self.site, self.robot, self.frame, self.seq, self.version)
            == (other.site, other.robot, other.frame, other.seq, other.version)
            and same_conf
            and all(
                np.array_equal(getattr(self, c), getattr(other, c), equal_nan=True)
                for c in ("t", "x", "y")
            )
        )

    __hash__ = None  # type: ignore[assignment]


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


@dataclass(frozen=True)
class Ack:
    """What the store holds durably for one robot.

    Every seq <= `stored_through` is durably stored (-1: none yet); `stored`
    lists further durably stored seqs above it (ascending, at most
    MAX_ACK_EXTRA; the store lists the highest ones), so a publisher may trim
    those from its spool too.
    """

    site: str
    robot: str
    stored_through: int
    stored: list[int] = field(default_factory=list)
    version: int = VERSION

    def covers(self, seq: int) -> bool:
        """True if this ack says `seq` is durably stored."""
        return seq <= self.stored_through or seq in set(self.stored)


Message = DetectionBatch | CoverageReport | Ack


# -- encoding -----------------------------------------------------------------


def schema_of(msg: Message) -> str:
    """The schema string of a message, e.g. ``whyte/detections/1``."""
    name = {DetectionBatch: DETECTIONS, CoverageReport: COVERAGE, Ack: ACK}.get(type(msg))
    if name is None:
        raise WireError(f"not a whyte message: {type(msg).__name__}")
    if msg.version not in SUPPORTED_VERSIONS[name]:
        raise WireError(f"{name}: unsupported version {msg.version!r}")
    return f"{name}/{msg.version}"


def encode(msg: Message) -> bytes:
    """Serialise a message to msgpack bytes (raises WireError if it cannot be)."""
    schema = schema_of(msg)
    if isinstance(msg, DetectionBatch):
        body = _detections_body(msg)
    elif isinstance(msg, CoverageReport):
        body = {"t0": msg.t0, "t1": msg.t1, "area": list(msg.area)}
    else:
        body = {"through": int(msg.stored_through), "stored": [int(s) for s in msg.stored]}
    head: dict[str, Any] = {"schema": schema, "site": msg.site, "robot": msg.robot}
    if not isinstance(msg, Ack):
        head["seq"] = int(msg.seq)
    head.update(body)
    try:
        return msgpack.packb(head, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"cannot encode {schema}: {exc}", msg.robot, None) from None


def _detections_body(msg: DetectionBatch) -> dict[str, Any]:
    n = msg.t.size
    columns = {"t": msg.t, "x": msg.x, "y": msg.y}
    if msg.confidence is not None:
        columns["c"] = msg.confidence
    body: dict[str, Any] = {"frame": msg.frame, "n": int(n)}
    for name, column in columns.items():
        if column.ndim != 1 or column.size != n:
            raise WireError(
                f"column {name} has shape {column.shape}, expected ({n},)", msg.robot, msg.seq
            )
        body[name] = np.ascontiguousarray(column, dtype=_F64).tobytes()
    if "c" not in body:
        body["c"] = None
    return body


# -- decoding -----------------------------------------------------------------


def decode(data: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Message:
    """Parse message bytes; raises WireError (only) on anything malformed."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"expected bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise WireError(f"message of {len(data)} bytes exceeds the limit of {max_bytes}")
    head = _unpack_map(data, max_bytes)
    robot, seq = _peek_id(head)
    try:
        name, version = _schema(head)
        if name == DETECTIONS:
            return _decode_detections(head, version)
        if name == COVERAGE:
            return _decode_coverage(head, version)
        return _decode_ack(head, version)
    except WireError as exc:
        raise WireError(exc.reason, robot, seq) from None


def _unpack_map(data: bytes, max_bytes: int) -> dict[str, Any]:
    try:
        head = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_bin_len=max_bytes,
            max_str_len=64 * 1024,
            max_array_len=MAX_ACK_EXTRA + 16,
            max_map_len=32,
            max_ext_len=0,
        )
    except (ValueError, TypeError, OverflowError, msgpack.UnpackException) as exc:
        raise WireError(f"not valid msgpack: {type(exc).__name__}: {exc}"[:200]) from None
    if not isinstance(head, dict):
        raise WireError(f"expected a msgpack map, got {type(head).__name__}")
    return head


def _peek_id(head: dict[str, Any]) -> tuple[str | None, int | None]:
    """Best-effort robot and seq of a message, for error reports."""
    robot = head.get("robot")
    seq = head.get("seq")
    robot = robot[:MAX_NAME_LEN] if isinstance(robot, str) else None
    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) else None
    return robot, seq


def _schema(head: dict[str, Any]) -> tuple[str, int]:
    schema = head.get("schema")
    if not isinstance(schema, str):
        raise WireError("missing schema")
    name, _, version_text = schema.rpartition("/")
    if name not in SUPPORTED_VERSIONS:
        raise WireError(f"unknown schema {schema[:80]!r}")
    digits = version_text.isascii() and version_text.isdigit()
    if not digits or int(version_text) not in SUPPORTED_VERSIONS[name]:
        raise WireError(f"{name}: unsupported version {version_text[:20]!r}")
    return name, int(version_text)


def _decode_detections(head: dict[str, Any], version: int) -> DetectionBatch:
    _only_keys(head, {"schema", "site", "robot", "frame", "seq", "n", "t", "x", "y", "c"})
    n = _integer(head, "n", 0, MAX_SEQ)
    columns = {name: _column(head, name, n) for name in ("t", "x", "y")}
    confidence = None if head.get("c") is None else _column(head, "c", n)
    return DetectionBatch(
        site=_name(head, "site"),
        robot=_name(head, "robot"),
        frame=_name(head, "frame"),
        seq=_integer(head, "seq", 0, MAX_SEQ),
        confidence=confidence,
        version=version,
        **columns,
    )


def _decode_coverage(head: dict[str, Any], version: int) -> CoverageReport:
    _only_keys(head, {"schema", "site", "robot", "seq", "t0", "t1", "area"})
    area = head.get("area")
    if not isinstance(area, list) or len(area) != 4:
        raise WireError("area must be a list [xmin, xmax, ymin, ymax]")
    return CoverageReport(
        site=_name(head, "site"),
        robot=_name(head, "robot"),
        seq=_integer(head, "seq", 0, MAX_SEQ),
        t0=_number(head, "t0"),
        t1=_number(head, "t1"),
        area=tuple(_as_number(v, "area") for v in area),  # type: ignore[arg-type]
        version=version,
    )


def _decode_ack(head: dict[str, Any], version: int) -> Ack:
    _only_keys(head, {"schema", "site", "robot", "through", "stored"})
    stored = head.get("stored")
    if not isinstance(stored, list) or len(stored) > MAX_ACK_EXTRA:
        raise WireError(f"stored must be a list of at most {MAX_ACK_EXTRA} seqs")
    seqs = [_as_integer(s, "stored", 0, MAX_SEQ) for s in stored]
    return Ack(
        site=_name(head, "site"),
        robot=_name(head, "robot"),
        stored_through=_integer(head, "through", -1, MAX_SEQ),
        stored=seqs,
        version=version,
    )


def _only_keys(head: dict[str, Any], allowed: set[str]) -> None:
    extra = set(head) - allowed
    if extra:
        raise WireError(f"unexpected fields {sorted(extra)[:5]}")


def _name(head: dict[str, Any], key: str) -> str:
    value = head.get(key)
    if not isinstance(value, str) or not 0 < len(value) <= MAX_NAME_LEN:
        raise WireError(f"{key} must be a non-empty string of at most {MAX_NAME_LEN} characters")
    return value


def _integer(head: dict[str, Any], key: str, low: int, high: int) -> int:
    return _as_integer(head.get(key), key, low, high)


def _as_integer(value: Any, key: str, low: int, high: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise WireError(f"{key} must be an integer in [{low}, {high}], got {_show(value)}")
    return value


def _number(head: dict[str, Any], key: str) -> float:
    return _as_number(head.get(key), key)


def _as_number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise WireError(f"{key} must be a number, got {_show(value)}")
    try:
        return float(value)
    except OverflowError:
        raise WireError(f"{key} is out of range") from None


def _column(head: dict[str, Any], key: str, n: int) -> np.ndarray:
    raw = head.get(key)
    if not isinstance(raw, bytes):
        raise WireError(f"column {key} must be bin (little-endian float64), got {_show(raw)}")
    if len(raw) != n * _ITEM:
        raise WireError(f"column {key} has {len(raw)} bytes, expected {n * _ITEM} for n={n}")
    return np.frombuffer(raw, dtype=_F64)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else f"{type(value).__name__} ({len(text)} chars)"
