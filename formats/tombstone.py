"""The rejection notice ingest sends to the store (``keys.valid(site, robot, "rejected")``).

When ingest rejects a *well-formed* message on a robot's own key (robot and
seq readable, the payload names the key's robot) for a semantic reason
(out of bounds, NaN, absurd time, wrong site...), it tells the store, which
writes a tombstone for that (robot, seq) so that its acks move past it and
the robot's spool stops resending a message that will never be accepted.
Undecodable bytes (random bytes, unknown schema or version) get no notice:
their seq cannot be trusted, and a newer robot must not lose data to an
older ingest (its spool keeps resending until ingest is upgraded).

Payload: msgpack map ``{"schema": "whyte/rejected/1", "robot": str, "seq": int,
"reason": str}``.
"""

from __future__ import annotations

from dataclasses import dataclass

import msgpack

from whyte.core.errors import WireError

SCHEMA = "whyte/rejected/1"
MAX_REASON = 512


@dataclass(frozen=True)
class Tombstone:
    robot: str
    seq: int
    reason: str


def encode(robot: str, seq: int, reason: str) -> bytes:
    return msgpack.packb(
        {"schema": SCHEMA, "robot": robot, "seq": int(seq), "reason": reason[:MAX_REASON]},
        use_bin_type=True,
    )


def decode(data: bytes) -> Tombstone:
    try:
        doc = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_str_len=4096,
            max_bin_len=0,
            max_array_len=0,
            max_map_len=8,
            max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise WireError(f"rejection notice is not msgpack: {exc}"[:200]) from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise WireError("not a rejection notice")
    robot, seq, reason = doc.get("robot"), doc.get("seq"), doc.get("reason")
    if not (
        isinstance(robot, str)
        and isinstance(seq, int)
        and not isinstance(seq, bool)
        and seq >= 0
        and isinstance(reason, str)
    ):
        raise WireError("rejection notice needs robot (str), seq (int >= 0), reason (str)")
    return Tombstone(robot, seq, reason)
