"""rmw_zenoh's conventions, so whyte can sit on a ROS 2 robot's own zenoh bus (no bridge).

From ``ros2/rmw_zenoh`` (``docs/design.md`` and ``rmw_zenoh_cpp/src/detail/
liveliness_utils.cpp`` / ``attachment_helpers.cpp``, the Jazzy release line):

- a topic's data key is ``<domain_id>/<topic without leading/trailing '/'>/<type>/<type_hash>``
  with the type in DDS form (``people_msgs::msg::dds_::People_``) and the hash
  ``RIHS01_<sha256 hex>`` (REP-2016); the payload is the CDR serialisation;
- every put carries an attachment, serialised with zenoh's own serializer:
  ``"sequence_number"`` int64, ``"source_timestamp"`` int64 (ns), ``"source_gid"``
  16 bytes (strings and byte arrays are LEB128-length-prefixed, integers
  little-endian);
- entities announce themselves with liveliness tokens
  ``@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node>``
  and, for publishers and subscriptions,
  ``/<topic>/<type>/<type_hash>/<qos>``, where names have '/' replaced by '%'
  (an empty namespace is ``%``) and ``::,:,:,:,,`` is the default QoS.

Pure functions, no zenoh import (numpy-free too).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

__all__ = [
    "ADMIN_SPACE",
    "Attachment",
    "AttachmentError",
    "dds_type",
    "decode_attachment",
    "encode_attachment",
    "liveliness_token",
    "mangle",
    "ros_type",
    "topic_key",
    "topic_segment",
]

ADMIN_SPACE = "@ros2_lv"
DEFAULT_QOS = "::,:,:,:,,"  # every QoS field at its default (reliable, volatile, keep last)
_I64 = struct.Struct("<q")


class AttachmentError(ValueError):
    """An attachment is not rmw_zenoh's (sequence number, source timestamp, GID)."""


def topic_segment(topic: str) -> str:
    """'/robot1/people' -> 'robot1/people' (the key's topic part); refuses empty names."""
    name = topic.strip("/")
    if not name or "//" in name or any(c in name for c in "*$?#"):
        raise ValueError(f"not a usable ROS topic name: {topic!r}")
    return name


def dds_type(ros_name: str) -> str:
    """'people_msgs/msg/People' -> 'people_msgs::msg::dds_::People_' (rmw_zenoh's type)."""
    parts = ros_name.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"type must be pkg/msg/Name, got {ros_name!r}")
    return f"{parts[0]}::{parts[1]}::dds_::{parts[2]}_"


def ros_type(dds_name: str) -> str:
    """The inverse of `dds_type`; a name not in DDS form is returned as it is."""
    head, sep, tail = dds_name.rpartition("::dds_::")
    if not sep or not tail.endswith("_"):
        return dds_name
    return f"{head.replace('::', '/')}/{tail[:-1]}"


def topic_key(domain: int, topic: str, type_name: str, type_hash: str = "*") -> str:
    """The data key of a topic; ``type_hash='*'`` matches any hash (a subscription)."""
    return f"{int(domain)}/{topic_segment(topic)}/{dds_type(type_name)}/{type_hash}"


def mangle(name: str) -> str:
    """A ROS name as one key segment ('/' -> '%'); the empty name is '%'."""
    return name.replace("/", "%") or "%"


def liveliness_token(
    domain: int,
    zid: str,
    entity_id: int,
    kind: str,
    node: str,
    namespace: str = "/",
    topic: tuple[str, str, str] | None = None,
    node_id: int = 0,
    enclave: str = "/",
    qos: str = DEFAULT_QOS,
) -> str:
    """An rmw_zenoh liveliness token; `topic` = (name, ROS type, type hash) for MP/MS."""
    if kind not in {"NN", "MP", "MS", "SS", "SC"}:
        raise ValueError(f"entity kind must be NN, MP, MS, SS or SC, got {kind!r}")
    parts = [
        ADMIN_SPACE,
        str(int(domain)),
        zid,
        str(int(node_id)),
        str(int(entity_id)),
        kind,
        mangle(enclave),
        mangle(namespace),
        mangle(node),
    ]
    if topic is not None:
        name, type_name, type_hash = topic
        parts += [mangle(name), dds_type(type_name), type_hash, qos]
    return "/".join(parts)


@dataclass(frozen=True)
class Attachment:
    sequence_number: int
    source_timestamp: int  # ns since the epoch
    source_gid: bytes  # 16 bytes


def _leb128(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _bytes_field(data: bytes) -> bytes:
    return _leb128(len(data)) + data


def encode_attachment(att: Attachment) -> bytes:
    """rmw_zenoh's attachment bytes (zenoh serializer layout, keys included)."""
    if len(att.source_gid) != 16:
        raise ValueError(f"a GID has 16 bytes, got {len(att.source_gid)}")
    return b"".join(
        (
            _bytes_field(b"sequence_number"),
            _I64.pack(att.sequence_number),
            _bytes_field(b"source_timestamp"),
            _I64.pack(att.source_timestamp),
            _bytes_field(b"source_gid"),
            _bytes_field(att.source_gid),
        )
    )


class _Reader:
    def __init__(self, data: bytes) -> None:
        self.data, self.pos = data, 0

    def varint(self) -> int:
        value = shift = 0
        while True:
            if self.pos >= len(self.data) or shift > 63:
                raise AttachmentError("attachment is truncated")
            byte = self.data[self.pos]
            self.pos += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                return value

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.data):
            raise AttachmentError("attachment is truncated")
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def key(self, want: bytes) -> None:
        got = self.take(self.varint())
        if got != want:
            raise AttachmentError(f"attachment field {got[:32]!r} where {want!r} was expected")


_FIXED = struct.Struct("<16sq17sq11sB16s")  # the usual 77 bytes: one unpack
_KEYS = (b"\x0fsequence_number", b"\x10source_timestamp", b"\x0asource_gid", 16)


def decode_attachment(data: bytes) -> Attachment:
    """Parse rmw_zenoh's attachment; raises AttachmentError on anything else."""
    if len(data) == _FIXED.size:
        k1, seq, k2, stamp, k3, n, gid = _FIXED.unpack(data)
        if (k1, k2, k3, n) == _KEYS:
            return Attachment(seq, stamp, gid)
    r = _Reader(bytes(data))
    r.key(b"sequence_number")
    (seq,) = _I64.unpack(r.take(8))
    r.key(b"source_timestamp")
    (stamp,) = _I64.unpack(r.take(8))
    r.key(b"source_gid")
    gid = r.take(r.varint())
    if len(gid) != 16:
        raise AttachmentError(f"source_gid has {len(gid)} bytes, expected 16")
    if r.pos != len(r.data):
        raise AttachmentError("attachment has trailing bytes")
    return Attachment(seq, stamp, gid)
