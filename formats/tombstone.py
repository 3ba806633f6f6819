"""``whyte/rejected/1``: the rejection notice ingest sends to the store (`Tombstone`).

Sent on ``keys.valid(site, robot, "rejected")``. When ingest rejects a
*well-formed* message on a robot's own key (robot and seq readable, the
payload names the key's robot) for a semantic reason (out of bounds, NaN,
absurd time, wrong site...), it tells the store, which writes a tombstone for
that (robot, seq) so that its acks move past it and the robot's spool stops
resending a message that will never be accepted. Undecodable bytes (random
bytes, unknown schema or version) get no notice: their seq cannot be
trusted, and a newer robot must not lose data to an older ingest (its spool
keeps resending until ingest is upgraded).

Payload: msgpack map ``{"schema": "whyte/rejected/1", "robot": str, "seq": int,
"reason": str}``. `decode` raises `WireError` (only).
"""

from __future__ import annotations

from dataclasses import dataclass

from whyte.core.bounded_msgpack import Bounds, pack
from whyte.core.errors import WireError
from whyte.formats import fields
from whyte.formats.fields import MAX_SEQ

__all__ = ["MAX_BYTES", "MAX_REASON", "NAME", "SCHEMA", "VERSIONS", "Tombstone", "decode", "encode"]

NAME = "whyte/rejected"
VERSION = 1
VERSIONS = (1,)
SCHEMA = f"{NAME}/{VERSION}"
MAX_REASON = 512
MAX_BYTES = 4096  # a robot name, a seq and a reason cut to MAX_REASON characters
KEYS = ("schema", "robot", "seq", "reason")


@dataclass(frozen=True)
class Tombstone:
    """Ingest refused message `seq` of `robot` for `reason`: it will never be stored."""

    robot: str
    seq: int
    reason: str
    version: int = VERSION

    def __post_init__(self) -> None:
        object.__setattr__(self, "reason", self.reason[:MAX_REASON])


def encode(notice: Tombstone) -> bytes:
    doc = {
        "schema": fields.schema_to_write(NAME, notice.version, VERSIONS, WireError),
        "robot": notice.robot,
        "seq": int(notice.seq),
        "reason": notice.reason,
    }
    return pack(doc, WireError)


def decode(data: bytes, max_bytes: int = MAX_BYTES) -> Tombstone:
    """A rejection notice from bytes; raises WireError (only) on anything malformed."""
    bounds = Bounds(max_bytes, max_str_len=4 * MAX_REASON, max_array_len=0, max_map_len=8)
    doc, version = fields.unpack_versioned(data, bounds, {NAME: VERSIONS}, WireError, "notice")
    fields.only_keys(doc, KEYS, WireError)
    robot = fields.name(doc, "robot", WireError)
    seq = fields.integer(doc, "seq", 0, MAX_SEQ, WireError)
    return Tombstone(robot, seq, fields.text(doc, "reason", MAX_REASON, WireError), version)
