"""``whyte/ack/1``: what the store holds durably for one robot (`Ack`, store → robot).

Payload: msgpack map ``{"schema", "site", "robot", "through", "stored"}``:
every seq <= ``through`` is stored (-1: none yet), and ``stored`` lists up to
`MAX_ACK_EXTRA` further stored seqs above it. `decode` raises `WireError` (only).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Any

from whyte.core.bounded_msgpack import Bounds, pack
from whyte.core.errors import WireError
from whyte.formats import fields
from whyte.formats.fields import MAX_SEQ

__all__ = [
    "MAX_ACK_EXTRA",
    "MAX_BYTES",
    "NAME",
    "SCHEMA",
    "VERSIONS",
    "Ack",
    "decode",
    "encode",
    "schema",
]

NAME = "whyte/ack"
VERSION = 1
VERSIONS = (1,)
SCHEMA = f"{NAME}/{VERSION}"
MAX_ACK_EXTRA = 4096  # seqs listed above stored_through in one ack
MAX_BYTES = 64 * 1024  # 4096 seqs of at most 9 bytes, and the names
KEYS = ("schema", "site", "robot", "through", "stored")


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


def schema(ack: Ack) -> str:
    """The schema string of `ack` (WireError for a version this build cannot write)."""
    return fields.schema_to_write(NAME, ack.version, VERSIONS, partial(WireError, robot=ack.robot))


def to_map(ack: Ack) -> dict[str, Any]:
    return {
        "schema": schema(ack),
        "site": ack.site,
        "robot": ack.robot,
        "through": int(ack.stored_through),
        "stored": [int(s) for s in ack.stored],
    }


def from_map(doc: dict[str, Any], version: int) -> Ack:
    """An ack from its (already unpacked, schema-checked) msgpack map."""
    fields.only_keys(doc, KEYS, WireError)
    stored = doc.get("stored")
    if not isinstance(stored, list) or len(stored) > MAX_ACK_EXTRA:
        raise WireError(f"stored must be a list of at most {MAX_ACK_EXTRA} seqs")
    return Ack(
        site=fields.name(doc, "site", WireError),
        robot=fields.name(doc, "robot", WireError),
        stored_through=fields.integer(doc, "through", -1, MAX_SEQ, WireError),
        stored=[fields.as_integer(s, "stored", 0, MAX_SEQ, WireError) for s in stored],
        version=version,
    )


def encode(ack: Ack) -> bytes:
    return pack(to_map(ack), partial(WireError, robot=ack.robot))


def decode(data: bytes, max_bytes: int = MAX_BYTES) -> Ack:
    """An ack from bytes; raises WireError (only) on anything malformed."""
    bounds = Bounds(max_bytes, max_array_len=MAX_ACK_EXTRA)
    return from_map(*fields.unpack_versioned(data, bounds, {NAME: VERSIONS}, WireError, "ack"))
