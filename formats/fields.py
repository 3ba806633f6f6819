"""The checks every format module shares: schema and version, fields, columns.

Everything here raises the error class it is given (a format's own error),
never another exception: bytes from the bus or from disk are hostile.
`unpack_versioned` reads a map within its bounds (`core.bounded_msgpack`)
and refuses unknown schemas and versions with a message naming what this
build reads.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

import numpy as np

from whyte.core.bounded_msgpack import Bounds, ErrorType, unpack_map

__all__ = [
    "F64",
    "I32",
    "MAX_NAME_LEN",
    "MAX_SEQ",
    "as_integer",
    "as_name",
    "as_number",
    "column",
    "integer",
    "name",
    "number",
    "only_keys",
    "schema_to_write",
    "schema_version",
    "show",
    "text",
    "unpack_versioned",
]

MAX_NAME_LEN = 128  # site, robot, frame, day
MAX_SEQ = 2**63 - 1
F64 = np.dtype("<f8")  # columns: little-endian float64
I32 = np.dtype("<i4")  # robot codes: little-endian int32


def schema_version(
    doc: dict[str, Any], versions: dict[str, Collection[int]], error: ErrorType
) -> tuple[str, int]:
    """(name, version) of ``doc["schema"]`` (``name/version``), if `versions` lists it."""
    schema = doc.get("schema")
    if not isinstance(schema, str):
        raise error(f"missing schema (expected one of {sorted(versions)})")
    schema_name, _, version_text = schema.rpartition("/")
    if schema_name not in versions:
        raise error(f"unknown schema {schema[:80]!r} (expected one of {sorted(versions)})")
    readable = versions[schema_name]
    digits = version_text.isascii() and version_text.isdigit() and len(version_text) <= 9
    if not digits or int(version_text) not in readable:
        raise error(
            f"{schema_name}: unsupported version {version_text[:20]!r} "
            f"(this build reads {sorted(readable)})"
        )
    return schema_name, int(version_text)


def unpack_versioned(
    data: Any, bounds: Bounds, versions: dict[str, Collection[int]], error: ErrorType, what: str
) -> tuple[dict[str, Any], int]:
    """A format's map and its version: `unpack_map`, then `schema_version`."""
    doc = unpack_map(data, bounds, error, what)
    _, version = schema_version(doc, versions, error)
    return doc, version


def schema_to_write(
    schema_name: str, version: int, readable: Collection[int], error: ErrorType
) -> str:
    """``name/version`` for an object about to be encoded, if this build reads that version."""
    if version not in readable:
        raise error(
            f"{schema_name}: unsupported version {version!r} (this build writes {sorted(readable)})"
        )
    return f"{schema_name}/{version}"


def only_keys(doc: dict[str, Any], allowed: Collection[str], error: ErrorType) -> None:
    extra = doc.keys() - allowed
    if extra:
        raise error(f"unexpected fields {sorted(extra)[:5]}")


def name(doc: dict[str, Any], key: str, error: ErrorType, max_len: int = MAX_NAME_LEN) -> str:
    """A non-empty string of at most `max_len` characters."""
    return as_name(doc.get(key), key, error, max_len)


def as_name(value: Any, key: str, error: ErrorType, max_len: int = MAX_NAME_LEN) -> str:
    if not isinstance(value, str) or not 0 < len(value) <= max_len:
        raise error(f"{key} must be a non-empty string of at most {max_len} characters")
    return value


def text(doc: dict[str, Any], key: str, max_len: int, error: ErrorType) -> str:
    """A string (possibly empty) of at most `max_len` characters."""
    value = doc.get(key)
    if not isinstance(value, str) or len(value) > max_len:
        raise error(f"{key} must be a string of at most {max_len} characters")
    return value


def integer(doc: dict[str, Any], key: str, low: int, high: int, error: ErrorType) -> int:
    return as_integer(doc.get(key), key, low, high, error)


def as_integer(value: Any, key: str, low: int, high: int, error: ErrorType) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise error(f"{key} must be an integer in [{low}, {high}], got {show(value)}")
    return value


def number(doc: dict[str, Any], key: str, error: ErrorType) -> float:
    return as_number(doc.get(key), key, error)


def as_number(value: Any, key: str, error: ErrorType) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise error(f"{key} must be a number, got {show(value)}")
    try:
        return float(value)
    except OverflowError:
        raise error(f"{key} is out of range") from None


def column(
    doc: dict[str, Any], key: str, n: int, error: ErrorType, dtype: np.dtype = F64
) -> np.ndarray:
    """A ``bin`` field holding exactly `n` little-endian values of `dtype`."""
    raw = doc.get(key)
    if not isinstance(raw, bytes):
        raise error(f"column {key} must be bin ({dtype.name}), got {show(raw)}")
    if len(raw) != n * dtype.itemsize:
        raise error(f"column {key} has {len(raw)} bytes, expected {n * dtype.itemsize} for n={n}")
    return np.frombuffer(raw, dtype=dtype)


def show(value: Any) -> str:
    """A short repr of a hostile value, for error messages."""
    text = repr(value)
    return text if len(text) <= 40 else f"{type(value).__name__} ({len(text)} chars)"
