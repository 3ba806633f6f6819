"""A query peer: follows the model snapshots of one site area and answers in-process.

A ``QueryPeer`` subscribes to ``keys.model(site, area)`` and, at start, sends
a ``get`` on the same key so that a peer joining late receives the latest
snapshot at once from whoever keeps it (the trainer's or the router's
latest-value queryable). While it holds no model it asks again, after 0.5 s,
then twice as long each time up to 30 s: a peer that started before its
router or trainer did, or whose first question crossed the keeper's
declaration on the way, would otherwise wait for the next retraining (a
night). Holding one, it asks every ``refresh_s`` (5 min): a snapshot
published while the peer was cut off (its router restarting) is not heard
by the subscriber, and would otherwise be missed until the next one. A reply
with the very bytes held is a confirmation: counted as ``confirmed``, not
logged, not decoded again. It
always holds the latest *valid* snapshot:

- versions are monotonic: a snapshot whose version is older than or equal to
  the held one is ignored (counted as ``stale``), and one older than the
  highest ever accepted on the key (a ``VersionFloor``, kept on disk with
  ``site.state_dir`` across restarts) is refused (counted as ``rolled_back``);
- a snapshot that is unsigned, or not signed by a trainer key of the site
  (``core.signing``: the signature rides in the zenoh attachment), is
  refused before it is decoded, counted as ``refused`` and ``forged``; so the
  version, which only goes up, cannot be chosen by a stranger;
- a snapshot that does not decode (corrupted, truncated, bad checksum,
  incompatible format version) is refused with one logged warning, counted as
  ``refused``, and the previous model is kept.

Callbacks only decode and swap a reference under a lock; the model objects
are never mutated after decoding, so a caller that took ``peer.model`` keeps
a consistent model while a newer one arrives. ``QueryPeer.from_file`` loads a
snapshot file without zenoh.

Only numpy, msgpack, zenoh and cryptography (signatures) are needed here (robots run this
module).
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from whyte.core import keys
from whyte.core.bus import open_session, zenoh_config
from whyte.core.errors import WhyteError
from whyte.core.processes import Backoff
from whyte.core.settings import Settings, load
from whyte.core.signing import SignatureError, Verifier, attachment_bytes
from whyte.query import questions, snapshot
from whyte.query.floor import VersionFloor

__all__ = ["HeldSnapshot", "NoModelError", "QueryPeer"]

log = logging.getLogger("whyte.query.peer")

ASK_AGAIN_FIRST_S = 0.5  # the first re-ask, while no model is held; doubled each time
ASK_AGAIN_MAX_S = 30.0
REFRESH_S = 300.0  # holding a model: ask this often for one missed while cut off


class NoModelError(WhyteError, TimeoutError):
    """No valid model snapshot was received (yet)."""


@dataclass(frozen=True)
class HeldSnapshot:
    """The snapshot a peer currently answers from."""

    model: Any  # query.model.WhyteModel
    version: int
    size_bytes: int
    received_at: float  # Unix seconds (wall clock) when it was accepted
    source: str  # "subscriber", "query", "refresh" or a file path
    digest: bytes = b""  # of the snapshot's bytes: a refresh answering them is no news


def _digest(data: bytes) -> bytes:
    return hashlib.blake2b(data, digest_size=16).digest()


def _decode(data: bytes) -> Any:
    return snapshot.loads(data)


def version_of(model: Any) -> int:
    """The snapshot version a decoded model carries."""
    version = getattr(model, "version", None)
    if version is None:
        version = model.metadata["version"]
    return int(version)


class QueryPeer:
    """Holds the latest valid model snapshot of ``(site, area)``; thread-safe.

    ``session_or_config`` is an open ``zenoh.Session`` (borrowed: not closed
    by the peer), a ``zenoh.Config``, or whyte `Settings` (``load()``: its
    ``[bus]`` section); with the last two the peer opens and closes its own
    session. Use it as a context manager, or call ``close()``. With
    ``status_id`` the peer also answers ``keys.status(site, "query", status_id)``
    with its counters and held version as JSON (what a fleet operator asks).
    ``refresh_s``: how often a peer holding a model asks for a newer one it may
    have missed (the module's docstring says why).
    ``trust`` verifies the snapshots' signatures; by default it is made from
    the ``site.keys_dir``/``site.signed`` settings (of the settings given, else
    of the environment). ``floor`` remembers the highest version accepted; by
    default it is made from ``site.state_dir`` of the settings given (else it
    is kept in memory).
    """

    def __init__(
        self,
        session_or_config: zenoh.Session | zenoh.Config | Settings | None,
        site: str,
        area: str = "main",
        *,
        query_timeout_s: float = 5.0,
        refresh_s: float = REFRESH_S,
        status_id: str | None = None,
        decode: Callable[[bytes], Any] = _decode,
        trust: Verifier | None = None,
        floor: VersionFloor | None = None,
    ) -> None:
        self.site = site
        self.area = area
        self.key = keys.model(site, area)
        self._decode = decode
        if trust is None and session_or_config is not None:
            settings = session_or_config if isinstance(session_or_config, Settings) else load(None)
            trust = Verifier.for_site(settings.site, "trainer")
        self.trust = trust or Verifier(None, "trainer", required=False)
        if floor is None and isinstance(session_or_config, Settings):
            floor = VersionFloor.for_site(session_or_config.site, "query")
        self.floor = floor or VersionFloor(None)
        self._changed = threading.Condition()
        self._held: HeldSnapshot | None = None
        self._counts = {
            "received": 0,
            "accepted": 0,
            "stale": 0,
            "refused": 0,
            "forged": 0,
            "rolled_back": 0,
            "errors": 0,
            "confirmed": 0,  # refreshes answered with the held snapshot's very bytes
        }
        self.last_refusal: str | None = None
        self._session: zenoh.Session | None = None
        self._own_session = False
        self._subscriber: zenoh.Subscriber | None = None
        self._status: zenoh.Queryable | None = None
        self._closing = threading.Event()
        self._asker: threading.Thread | None = None
        self._refresh_s = refresh_s
        self.status_key = None if status_id is None else keys.status(site, "query", status_id)
        if session_or_config is not None:
            self._start(session_or_config, query_timeout_s)

    # -- construction -------------------------------------------------------
    @classmethod
    def from_file(
        cls,
        path: str | Path,
        site: str = "offline",
        area: str = "main",
        decode: Callable[[bytes], Any] = _decode,
    ) -> QueryPeer:
        """A peer answering from a snapshot file, without zenoh.

        Raises ``FileNotFoundError``/``OSError`` if the file cannot be read and
        the snapshot module's ``SnapshotError`` if it does not decode.
        """
        data = Path(path).read_bytes()
        peer = cls(None, site, area, decode=decode)
        model = decode(data)
        peer._held = HeldSnapshot(
            model, version_of(model), len(data), time.time(), str(path), _digest(data)
        )
        peer._counts.update(received=1, accepted=1)
        return peer

    def _start(
        self, source: zenoh.Session | zenoh.Config | Settings, query_timeout_s: float
    ) -> None:
        if isinstance(source, zenoh.Session):
            self._session = source
        else:
            conf = source if isinstance(source, zenoh.Config) else zenoh_config(source.bus)
            self._session = open_session(conf)
            self._own_session = True
        try:
            self._subscriber = self._session.declare_subscriber(self.key, self._on_sample)
            if self.status_key is not None:
                self._status = self._session.declare_queryable(
                    self.status_key, self._on_status_query
                )
            self._ask(self._session, query_timeout_s)
        except BaseException:
            self.close()
            raise
        self._asker = threading.Thread(
            target=self._ask_again,
            args=(query_timeout_s,),
            name=f"whyte-query-ask {self.key}",
            daemon=True,
        )
        self._asker.start()

    def _ask(self, session: zenoh.Session, timeout_s: float, source: str = "query") -> None:
        """One latest-snapshot question; the replies arrive in ``_on_reply``."""
        session.get(
            self.key,
            lambda reply: self._on_reply(reply, source),
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout_s,
        )

    def _ask_again(self, timeout_s: float) -> None:
        """Backed-off questions while nothing is held, then one every ``refresh_s``."""
        delays = Backoff(ASK_AGAIN_FIRST_S, ASK_AGAIN_MAX_S)
        while True:
            holding = self.held is not None
            if self._closing.wait(self._refresh_s if holding else delays.next_delay()):
                return
            session = self._session
            if session is None:
                return
            try:
                self._ask(session, timeout_s, "refresh" if holding else "query")
            except zenoh.ZError as exc:  # the caller closed a session it lent us
                log.debug("asking again for %s: %s", self.key, exc)
                return

    # -- callbacks (zenoh threads): decode, then swap under the lock ----------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind == zenoh.SampleKind.PUT:
                self.offer(sample.payload.to_bytes(), "subscriber", attachment_bytes(sample))
        except Exception as exc:  # zenoh would only log it: count it ourselves
            self._callback_error(exc)

    def _on_reply(self, reply: zenoh.Reply, source: str) -> None:
        try:
            if reply.ok is not None:
                self.offer(reply.ok.payload.to_bytes(), source, attachment_bytes(reply.ok))
            elif reply.err is not None:
                text = reply.err.payload.to_string()
                if text != "Timeout":
                    log.warning("latest-snapshot query on %s failed: %s", self.key, text)
        except Exception as exc:
            self._callback_error(exc)

    def _on_status_query(self, query: zenoh.Query) -> None:
        try:
            status = {"process": "query", "key": self.key, **self.stats()}
            held = self.held
            status["held_since"] = None if held is None else held.received_at
            query.reply(
                self.status_key, json.dumps(status), encoding=zenoh.Encoding.APPLICATION_JSON
            )
        except Exception as exc:
            self._callback_error(exc)

    def _callback_error(self, exc: Exception) -> None:
        with self._changed:
            self._counts["errors"] += 1
        log.error("error handling a snapshot on %s: %r", self.key, exc)

    def offer(self, data: bytes, source: str = "offer", signature: bytes | None = None) -> bool:
        """Consider one snapshot (with its signature attachment); True if it became the held one.

        Never raises for bad data: a snapshot that is not signed by the site's
        trainer or does not decode is refused (logged and counted) and the held
        model kept.
        """
        digest = _digest(data)
        held = self.held
        if source == "refresh" and held is not None and held.digest == digest:
            with self._changed:
                self._counts["confirmed"] += 1
            return False
        try:
            self.trust.check(self.key, data, signature)
        except SignatureError as exc:
            with self._changed:
                self._counts["forged"] += 1
            return self._refuse(f"signature: {exc}", len(data), source)
        try:
            model = self._decode(data)
            version = version_of(model)
        except (snapshot.SnapshotError, ValueError, KeyError, TypeError) as exc:
            return self._refuse(f"{type(exc).__name__}: {exc}", len(data), source)
        held = self.held
        newer = held is None or version > held.version  # else: stale, counted below
        if newer and not self.floor.admits(self.key, version):
            with self._changed:
                self._counts["rolled_back"] += 1
            floor = self.floor.floor(self.key)
            return self._refuse(f"rollback: v{version} is older than v{floor}", len(data), source)
        candidate = HeldSnapshot(model, version, len(data), time.time(), source, digest)
        with self._changed:
            self._counts["received"] += 1
            held = self._held
            if held is not None and version <= held.version:
                self._counts["stale"] += 1
                log.info(
                    "ignored snapshot version %d from %s on %s: holding version %d",
                    version,
                    source,
                    self.key,
                    held.version,
                )
                return False
            self._held = candidate
            self._counts["accepted"] += 1
            self.floor.raise_to(self.key, version)  # under the lock: floors rise in order
            self._changed.notify_all()
        log.info(
            "holding snapshot version %d (%d bytes, from %s) for %s",
            version,
            len(data),
            source,
            self.key,
        )
        return True

    def _refuse(self, reason: str, size: int, source: str) -> bool:
        with self._changed:
            self._counts["received"] += 1
            self._counts["refused"] += 1
            self.last_refusal = reason
            held = self._held
        kept = f"keeping version {held.version}" if held else "no model held yet"
        log.warning(
            "refused snapshot from %s on %s (%d bytes): %s; %s",
            source,
            self.key,
            size,
            reason,
            kept,
        )
        return False

    # -- state ----------------------------------------------------------------
    @property
    def held(self) -> HeldSnapshot | None:
        """The held snapshot (model, version, size) or None; safe from any thread."""
        with self._changed:
            return self._held

    @property
    def model(self) -> Any:
        """The latest valid model; raises NoModelError if none was received."""
        held = self.held
        if held is None:
            raise NoModelError(f"no model snapshot received on {self.key}")
        return held.model

    @property
    def version(self) -> int | None:
        held = self.held
        return None if held is None else held.version

    def stats(self) -> dict[str, Any]:
        """Counters (received, accepted, stale, refused, errors), held version, last refusal."""
        with self._changed:
            counts = dict(self._counts)
            counts["version"] = None if self._held is None else self._held.version
            counts["last_refusal"] = self.last_refusal
        return counts

    def wait_for_model(self, timeout: float | None = None, newer_than: int | None = None) -> Any:
        """Block until a model (newer than version `newer_than`, if given) is held; return it.

        Raises NoModelError after `timeout` seconds (None waits for ever).
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._changed:
            while not self._satisfied(newer_than):
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    wanted = "a model" if newer_than is None else f"a version > {newer_than}"
                    raise NoModelError(
                        f"no snapshot with {wanted} received on {self.key} within {timeout:g} s"
                    )
                self._changed.wait(remaining)
            return self._held.model  # type: ignore[union-attr]

    def _satisfied(self, newer_than: int | None) -> bool:
        held = self._held
        return held is not None and (newer_than is None or held.version > newer_than)

    # -- answers (in-process, from the held model) ----------------------------
    def expected_near(
        self,
        x: float,
        y: float,
        t0: float,
        t1: float,
        radius_m: float = 1.0,
        level: float = questions.DEFAULT_LEVEL,
    ) -> questions.Count:
        """Detections in the square of half-side `radius_m` around (x, y) in [t0, t1):
        expected, interval (negative binomial at the snapshot's dispersion for the box, else
        Poisson), P(at least one), share of the time never observed."""
        return questions.expected_near(self.model, x, y, t0, t1, radius_m, level)

    def presence_map(
        self, t: float, cell_m: float = 0.5, bounds: tuple[float, float, float, float] | None = None
    ) -> questions.PresenceMap:
        """Predicted presence over the model's area (or `bounds`) at time t, with the
        coverage of t (``exposure``)."""
        return questions.presence_map(self.model, t, cell_m, bounds)

    def best_times(
        self,
        x: float,
        y: float,
        start: float,
        end: float,
        duration_s: float,
        step_s: float = 900.0,
        radius_m: float = 1.0,
        least: bool = False,
    ) -> questions.BestTimes:
        """Start times in [start, end - duration] ranked by expected detections near (x, y);
        starts overlapping hours the model never observed are not ranked."""
        return questions.best_times(
            self.model, x, y, start, end, duration_s, step_s, radius_m, least
        )

    # -- lifetime -------------------------------------------------------------
    def close(self) -> None:
        """Undeclare the subscriber; close the session if the peer opened it. Idempotent."""
        self._closing.set()
        asker, self._asker = self._asker, None
        if asker is not None and asker is not threading.current_thread():
            asker.join()
        for entity in (self._subscriber, self._status):
            if entity is not None:
                try:
                    entity.undeclare()
                except zenoh.ZError as exc:
                    log.debug("undeclaring an entity of %s: %s", self.key, exc)
        self._subscriber = self._status = None
        session, self._session = self._session, None
        if session is not None and self._own_session:
            session.close()

    def __enter__(self) -> QueryPeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
