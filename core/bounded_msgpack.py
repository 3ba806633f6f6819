"""Bounded msgpack: unpack a hostile map within explicit limits, pack with one error.

Every wire and file format reads through `unpack_map`: ``raw=False``,
``strict_map_key=True``, no ext types, and bounds on the total size and on
every string, array and map; anything else raises the error class the
format passes in (its own), never another exception.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack

__all__ = ["Bounds", "ErrorType", "pack", "unpack_map"]

ErrorType = Callable[[str], Exception]


@dataclass(frozen=True)
class Bounds:
    """What one format's unpacker accepts: total bytes, and per-object limits."""

    max_bytes: int
    max_str_len: int = 64 * 1024
    max_array_len: int = 16
    max_map_len: int = 32


def unpack_map(data: Any, bounds: Bounds, error: ErrorType, what: str) -> dict[str, Any]:
    """One msgpack map from `data`, or `error` (too big, not msgpack, not a map)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise error(f"{what}: expected bytes, got {type(data).__name__}")
    if len(data) > bounds.max_bytes:
        raise error(f"{what} of {len(data)} bytes exceeds the limit of {bounds.max_bytes}")
    try:
        doc = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_bin_len=bounds.max_bytes,
            max_str_len=bounds.max_str_len,
            max_array_len=bounds.max_array_len,
            max_map_len=bounds.max_map_len,
            max_ext_len=0,
        )
    except (ValueError, TypeError, OverflowError, msgpack.UnpackException) as exc:
        raise error(f"{what} is not valid msgpack: {type(exc).__name__}: {exc}"[:200]) from None
    if not isinstance(doc, dict):
        raise error(f"{what}: expected a msgpack map, got {type(doc).__name__}")
    return doc


def pack(doc: dict[str, Any], error: ErrorType) -> bytes:
    """msgpack bytes of a format's map, or `error` if a value cannot be packed."""
    try:
        return msgpack.packb(doc, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise error(f"cannot encode {doc.get('schema')}: {exc}") from None
