"""``whyte/sig/1``: the signature attachment of a signed sample (`SignatureAttachment`).

Payload: msgpack map ``{"schema": "whyte/sig/1", "k": <key id, 8 bytes>, "s":
<64-byte Ed25519 signature>}``, about 90 bytes, riding in the zenoh
attachment of an ack or a snapshot (or in the ``.sig`` file beside an archived
snapshot). This module is the format only; what is signed and how it is
checked is `core.signing`. It lives in `core`, not `formats`, because the
signer and verifier in `core` read and write it (a room imports only the
rooms before it). `decode` raises `SignatureError` (only).
"""

from __future__ import annotations

from dataclasses import dataclass

from whyte.core.bounded_msgpack import Bounds, pack, unpack_map
from whyte.core.errors import WhyteError

__all__ = [
    "KEY_ID_BYTES",
    "MAX_BYTES",
    "NAME",
    "SCHEMA",
    "SIGNATURE_BYTES",
    "SignatureAttachment",
    "SignatureError",
    "decode",
    "encode",
]

NAME = "whyte/sig"
VERSION = 1
SCHEMA = f"{NAME}/{VERSION}"
MAX_BYTES = 256
KEY_ID_BYTES = 8
SIGNATURE_BYTES = 64


class SignatureError(WhyteError, ValueError):
    """A signature is missing, malformed, by an unknown key or does not match."""


@dataclass(frozen=True)
class SignatureAttachment:
    """Who signed (the id of their public key) and the Ed25519 signature itself."""

    key_id: bytes
    signature: bytes
    version: int = VERSION


def encode(attachment: SignatureAttachment) -> bytes:
    if attachment.version != VERSION:
        raise SignatureError(f"{NAME}: unsupported version {attachment.version!r}")
    doc = {"schema": SCHEMA, "k": attachment.key_id, "s": attachment.signature}
    return pack(doc, SignatureError)


def decode(data: bytes, max_bytes: int = MAX_BYTES) -> SignatureAttachment:
    """An attachment from bytes; raises SignatureError (only) on anything malformed."""
    bounds = Bounds(max_bytes, max_str_len=max_bytes, max_array_len=4, max_map_len=4)
    doc = unpack_map(data, bounds, SignatureError, "signature attachment")
    _check_schema(doc.get("schema"))
    if set(doc) != {"schema", "k", "s"}:
        raise SignatureError(f"signature attachment has fields {sorted(doc)[:5]}, not k and s")
    kid, sig = doc["k"], doc["s"]
    if not (isinstance(kid, bytes) and len(kid) == KEY_ID_BYTES):
        raise SignatureError("signature attachment lacks its key id")
    if not (isinstance(sig, bytes) and len(sig) == SIGNATURE_BYTES):
        raise SignatureError("signature attachment lacks its signature")
    return SignatureAttachment(kid, sig)


def _check_schema(schema: object) -> None:
    if not isinstance(schema, str):
        raise SignatureError(f"signature attachment without a schema (expected {SCHEMA})")
    name, _, version = schema.rpartition("/")
    if name != NAME:
        raise SignatureError(f"signature attachment of an unknown schema {schema[:40]!r}")
    if version != str(VERSION):
        raise SignatureError(f"{NAME}: unsupported version {version[:20]!r} (this build reads 1)")
