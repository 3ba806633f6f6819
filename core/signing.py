"""Ed25519 signatures of acks and model snapshots, and the key files behind them.

What is signed travels unchanged (a snapshot, an ack): the signature rides in
the zenoh attachment of the sample (or in a ``.sig`` file beside an archived
snapshot), so `snapshot.loads` and `wire.decode` keep reading plain bytes.

Attachment: the ``whyte/sig/1`` format of `core.signature` (key id and
signature). The signed message is
``b"whyte/sig/1\\0" + role + b"\\0" + key expression + b"\\0" + payload``: a
signature binds the bytes to the key they were put on (an ack of robot1 is
not one of robot2, a model of site A is not one of site B) and to the role of
the signer (a store key cannot sign a model).

Key files, in one directory per machine (``site.keys_dir``):
``<site>.<role>.key`` (PKCS8 PEM, 0600, the signer's) and
``<site>.<role>.pub`` (raw public key, base64, one line). Rotation keeps the
previous public key as ``<site>.<role>.<key id>.pub``, so what the old key
signed still verifies until it is retired (its file removed). A verifier
accepts a signature by any public key file of the site and role it finds. It
rescans the directory when it meets a key id it does not know (at most once a
second), so a key made on first start or rotated is picked up without a
restart; and whenever the directory changed (a key file added or removed) or
`REFRESH_S` seconds passed, so a retired key (its file removed) stops
verifying in every running process at once (within `REFRESH_S` at worst).

Like OpenSSH's StrictModes, a keys directory or key file that is writable by
group or others, or not owned by the user running the process, is refused
(`check_key_modes`): whoever can write there could plant a key and forge acks.
``site.strict_key_modes = false`` turns the check off.
"""

from __future__ import annotations

import base64
import hashlib
import os
import re
import threading
import time
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from whyte.core import keys, signature
from whyte.core.settings import ConfigError, Site
from whyte.core.signature import SignatureAttachment, SignatureError

SIG_SCHEMA = signature.SCHEMA
ROLES = ("store", "trainer")
REFRESH_S = 5.0  # a retired key is dropped by every verifier within this time


def key_id(public: Ed25519PublicKey) -> bytes:
    """8 bytes naming a public key: the start of the SHA-256 of its raw bytes."""
    return hashlib.sha256(_raw(public)).digest()[:8]


def _raw(public: Ed25519PublicKey) -> bytes:
    return public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def _message(role: str, key_expr: str, payload: bytes) -> bytes:
    return b"\0".join((SIG_SCHEMA.encode(), role.encode(), key_expr.encode(), bytes(payload)))


def site_of(key_expr: str) -> str:
    """The site segment of a whyte key expression (``whyte/<site>/...``)."""
    parts = key_expr.split("/")
    if len(parts) < 3 or parts[0] != keys.ROOT:
        raise SignatureError(f"not a whyte key: {key_expr!r}")
    return parts[1]


# -- key files --------------------------------------------------------------------------------
def private_path(directory: Path, site: str, role: str) -> Path:
    return Path(directory) / f"{keys.check_segment(site, 'site')}.{role}.key"


def public_path(directory: Path, site: str, role: str) -> Path:
    return Path(directory) / f"{keys.check_segment(site, 'site')}.{role}.pub"


def public_text(public: Ed25519PublicKey) -> str:
    return base64.b64encode(_raw(public)).decode() + "\n"


def _write_private(path: Path, private: Ed25519PrivateKey) -> None:
    pem = private.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    temporary = path.with_name(path.name + ".tmp")
    fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as handle:
        handle.write(pem)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)


def _write_public(path: Path, public: Ed25519PublicKey) -> None:
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(public_text(public))
    os.chmod(temporary, 0o644)  # never group-writable, whatever the umask (strict key modes)
    os.replace(temporary, path)


def ensure_key(directory: Path, site: str, role: str) -> tuple[Ed25519PrivateKey, bool]:
    """The signing key of (site, role), made (0600, with its .pub) if absent; (key, made)."""
    directory = Path(directory)
    path = private_path(directory, site, role)
    if path.exists():
        return load_private(path), False
    try:
        directory.mkdir(parents=True, exist_ok=True)
        os.chmod(directory, 0o700)
        private = Ed25519PrivateKey.generate()
        _write_private(path, private)
        _write_public(public_path(directory, site, role), private.public_key())
    except OSError as exc:
        raise ConfigError(f"cannot create the {role} key in {directory}: {exc}") from None
    return private, True


def rotate_key(directory: Path, site: str, role: str) -> tuple[bytes, bytes]:
    """A new signing key for (site, role); the old public key stays accepted as
    ``<site>.<role>.<old id>.pub``. Returns (old id, new id)."""
    old, _ = ensure_key(directory, site, role)
    old_id = key_id(old.public_key())
    _write_public(
        Path(directory) / f"{site}.{role}.{old_id.hex()}.pub", old.public_key()
    )  # verifiers keep accepting what the old key signed
    private = Ed25519PrivateKey.generate()
    _write_private(private_path(directory, site, role), private)
    _write_public(public_path(directory, site, role), private.public_key())
    return old_id, key_id(private.public_key())


def load_private(path: Path) -> Ed25519PrivateKey:
    try:
        mode = path.stat().st_mode & 0o777
        if mode & 0o077:
            raise ConfigError(f"{path} is readable by others (mode {mode:o}); chmod 600 it")
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigError(f"cannot read the signing key {path}: {exc}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ConfigError(f"{path} is not an Ed25519 private key")
    return key


def load_public(path: Path) -> Ed25519PublicKey:
    try:
        raw = base64.b64decode(path.read_text().strip(), validate=True)
        return Ed25519PublicKey.from_public_bytes(raw)
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read the public key {path}: {exc}") from None


def mode_problem(path: Path) -> str | None:
    """Why `path` cannot be trusted to hold keys (writable by others, someone else's), or None."""
    try:
        info = path.lstat()
    except OSError as exc:
        return f"cannot stat {path}: {exc.strerror or exc}"
    if info.st_uid != os.geteuid():
        return f"{path} is owned by uid {info.st_uid}, not by this user (uid {os.geteuid()})"
    if info.st_mode & 0o022:
        return f"{path} is writable by group or others (mode {info.st_mode & 0o777:o})"
    return None


def check_key_modes(directory: Path) -> None:
    """Refuse (ConfigError) a keys directory or key file another local user could write."""
    directory = Path(directory)
    if not directory.exists():
        return  # made 0700 with the first key
    paths = [directory, *(p for p in directory.iterdir() if p.name.endswith((".pub", ".key")))]
    for path in paths:
        problem = mode_problem(path)
        if problem:
            raise ConfigError(
                f"refusing the keys in {directory}: {problem}; chmod go-w it "
                "(or set site.strict_key_modes = false)"
            )


def _checked_keys_dir(site: Site) -> Path:
    if site.strict_key_modes:
        check_key_modes(site.keys_dir)
    return site.keys_dir


# -- signing and verifying --------------------------------------------------------------------
class Signer:
    """Signs what one role of one site puts; `attachment` is None when signing is off."""

    def __init__(self, private: Ed25519PrivateKey | None, role: str) -> None:
        self.private, self.role = private, role
        self.kid = None if private is None else key_id(private.public_key())

    @classmethod
    def for_site(cls, site: Site, role: str) -> Signer:
        if not site.signed:
            return cls(None, role)
        private, _ = ensure_key(_checked_keys_dir(site), site.id, role)
        return cls(private, role)

    def attachment(self, key_expr: str, payload: bytes) -> bytes | None:
        if self.private is None:
            return None
        sig = self.private.sign(_message(self.role, key_expr, payload))
        return signature.encode(SignatureAttachment(self.kid, sig))


_PUB = re.compile(r"^(?P<site>[A-Za-z0-9_.\-]+?)\.(?P<role>store|trainer)(\.[0-9a-f]{16})?\.pub$")


class Verifier:
    """Checks signatures of one role (any site) against the public keys in a directory.

    ``required=False`` (``site.signed = false``) accepts everything: plain mode
    for measurements only. ``strict`` skips key files another user could have
    written (``site.strict_key_modes``).
    """

    def __init__(
        self, directory: Path | None, role: str, required: bool = True, strict: bool = True
    ) -> None:
        self.directory = None if directory is None else Path(directory)
        self.role, self.required, self.strict = role, required, strict
        self._lock = threading.Lock()
        self._keys: dict[tuple[str, bytes], Ed25519PublicKey] = {}
        self._scanned_at = float("-inf")
        self._scanned_stamp: tuple[int, int] | None = None  # the directory's (mtime, inode)

    @classmethod
    def for_site(cls, site: Site, role: str) -> Verifier:
        directory = _checked_keys_dir(site) if site.signed else site.keys_dir
        return cls(directory, role, site.signed, site.strict_key_modes)

    def _scan(self) -> None:
        found: dict[tuple[str, bytes], Ed25519PublicKey] = {}
        if self.directory is not None and self.directory.is_dir():
            for path in self.directory.iterdir():
                match = _PUB.match(path.name)
                if match and match["role"] == self.role:
                    if self.strict and mode_problem(path):
                        continue  # planted by someone who may not sign for this site
                    try:
                        public = load_public(path)
                    except ConfigError:
                        continue  # a damaged key file verifies nothing
                    found[(match["site"], key_id(public))] = public
        self._keys = found
        self._scanned_at = time.monotonic()
        self._scanned_stamp = self._stamp()

    def _stamp(self) -> tuple[int, int] | None:
        """The directory's (mtime, inode): adding or removing a key file changes it."""
        try:
            info = os.stat(self.directory) if self.directory is not None else None
        except OSError:
            return None
        return None if info is None else (info.st_mtime_ns, info.st_ino)

    def _key(self, site: str, kid: bytes) -> Ed25519PublicKey | None:
        with self._lock:
            public = self._keys.get((site, kid))
            since = time.monotonic() - self._scanned_at
            changed = self._stamp() != self._scanned_stamp  # e.g. a key retired just now
            if changed or since >= REFRESH_S or (public is None and since >= 1.0):
                self._scan()
                public = self._keys.get((site, kid))
            return public

    def check(self, key_expr: str, payload: bytes, attachment: bytes | None) -> None:
        """Raise SignatureError unless `attachment` signs `payload` on `key_expr`."""
        if not self.required:
            return
        if attachment is None:
            raise SignatureError("unsigned")
        found = signature.decode(attachment)
        kid = found.key_id
        site = site_of(key_expr)
        public = self._key(site, kid)
        if public is None:
            raise SignatureError(
                f"signed by an unknown key {kid.hex()} (retired, or no {self.role} key of "
                f"site {site} in {self.directory} has that id)"
            )
        try:
            public.verify(found.signature, _message(self.role, key_expr, payload))
        except InvalidSignature:
            raise SignatureError(f"bad signature (key {kid.hex()})") from None


def attachment_bytes(sample: Any) -> bytes | None:
    """The attachment of a zenoh sample as bytes, or None."""
    attachment = sample.attachment
    return None if attachment is None else attachment.to_bytes()
