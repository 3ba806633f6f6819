"""`whyte-ingest serve`: validate every robot's messages and forward the valid ones.

Subscribes (advanced subscriber: history for late joiners, heartbeat
recovery, a miss listener) to ``keys.all_robots(site, "detections")`` and
``"coverage"``. The zenoh callback only copies the payload into a bounded
queue (blocking when full: back-pressure, never a drop); one worker thread
validates (`formats.validation.validate`) and forwards the unchanged bytes to
``keys.valid(site, robot, leaf)`` with BLOCK. Rejected messages are counted,
logged (robot, seq, reason) and dead-lettered. Exact zenoh-level replays
(same robot, seq and publisher attempt tag) seen recently are dropped and
counted; the store's de-duplication is the authority, so any number of ingest
processes may run at once. Counters: queryable ``keys.status(site, "ingest", id)``.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import zenoh
import zenoh.ext

from whyte.core import keys
from whyte.core.bus import encoding, enqueue_until_stopped, open_service_session
from whyte.core.errors import Rejected
from whyte.core.processes import peak_rss_bytes, supervisor_restarts
from whyte.core.settings import ConfigError, IngestSettings, Settings
from whyte.formats import tombstone, wire
from whyte.formats.dead_letters import DeadLetters
from whyte.formats.tombstone import Tombstone
from whyte.formats.validation import Limits, validate

NAME = "whyte-ingest serve"
LEAVES = ("detections", "coverage")
SCHEMA = {
    "detections": wire.DETECTIONS_SCHEMA,
    "coverage": wire.COVERAGE_SCHEMA,
    "rejected": tombstone.SCHEMA,
}


def log(message: str) -> None:
    print(f"{NAME}: {message}", file=sys.stderr, flush=True)


@dataclass
class IngestCounters:
    received: int = 0
    forwarded: int = 0
    forwarded_detections: int = 0
    rejected: int = 0
    rejected_detections: int = 0  # detections in rejected batches that could be decoded
    duplicates: int = 0
    duplicate_detections: int = 0
    misses: int = 0  # samples zenoh reported as lost for good (the spool resends them)
    callback_errors: int = 0
    internal_errors: int = 0  # exceptions while handling a message (dead-lettered)
    dropped_at_shutdown: int = 0  # not forwarded because we were stopping (unacked: resent)
    dead_letters: int = 0
    tombstones: int = 0  # rejection notices sent to the store (its acks move past them)
    dead_letters_unwritten: int = 0
    reasons: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class Deduplicator:
    """Bounded memory of recently forwarded message ids (LRU)."""

    def __init__(self, size: int) -> None:
        self.size = max(int(size), 0)
        self._seen: OrderedDict[tuple, None] = OrderedDict()

    def seen(self, ident: tuple) -> bool:
        if ident in self._seen:
            self._seen.move_to_end(ident)
            return True
        return False

    def remember(self, ident: tuple) -> None:
        if not self.size:
            return
        self._seen[ident] = None
        if len(self._seen) > self.size:
            self._seen.popitem(last=False)


def robot_and_leaf(key: str) -> tuple[str | None, str | None]:
    """``whyte/<site>/robots/<robot>/<leaf>`` -> (robot, leaf)."""
    parts = key.split("/")
    if len(parts) == 5 and parts[2] == "robots":
        return parts[3], parts[4]
    return None, None


class IngestCore:
    """Validation, de-duplication and counting; `handle` says what to forward."""

    def __init__(
        self, site: str, limits: Limits, dead_letters: DeadLetters, dedup_size: int
    ) -> None:
        self.site = site
        self.limits = limits
        self.dead_letters = dead_letters
        self.dedup = Deduplicator(dedup_size)
        self.counters = IngestCounters()
        self._log_second = 0
        self._log_lines = 0

    def _log_budget(self, per_second: int = 50) -> bool:
        """At most `per_second` rejection lines per second (a flood is summarised)."""
        second = int(time.monotonic())
        if second != self._log_second:
            if self._log_lines > per_second:
                log(
                    f"... {self._log_lines - per_second} more rejections in that second "
                    "(counted and dead-lettered, not logged)"
                )
            self._log_second, self._log_lines = second, 0
        self._log_lines += 1
        return self._log_lines <= per_second

    def handle(
        self, key: str, payload: bytes, tag: bytes, now: float
    ) -> tuple[str, str, bytes] | None:
        """What to send on: (leaf, robot, payload) with leaf detections, coverage or
        rejected (a tombstone notice), or None (an undecodable rejection or a replay)."""
        c = self.counters
        c.received += 1
        robot, leaf = robot_and_leaf(key)
        try:
            if leaf not in LEAVES:
                raise Rejected(f"unexpected key {key[:120]!r}", robot, None)
            msg = validate(payload, self.site, self.limits, now, robot=robot)
            expected = wire.DetectionBatch if leaf == "detections" else wire.CoverageReport
            if not isinstance(msg, expected):
                raise Rejected(f"a {type(msg).__name__} sent on the {leaf} key", msg.robot, msg.seq)
        except Rejected as rejected:
            parsed = self._parse(payload)
            if isinstance(parsed, wire.DetectionBatch):
                c.rejected_detections += len(parsed)
            self.reject(key, payload, rejected)
            return self.tombstone(robot, parsed, rejected)
        ident = (msg.robot, msg.seq, tag)
        if self.dedup.seen(ident):
            c.duplicates += 1
            if isinstance(msg, wire.DetectionBatch):
                c.duplicate_detections += len(msg)
            return None
        self.dedup.remember(ident)
        c.forwarded += 1
        if isinstance(msg, wire.DetectionBatch):
            c.forwarded_detections += len(msg)
        return leaf, msg.robot, payload

    def _parse(self, payload: bytes) -> wire.Message | None:
        """The message if the bytes are well-formed (only on the rejection path)."""
        try:
            return wire.decode(payload, max_bytes=self.limits.max_bytes)
        except wire.WireError:
            return None

    def tombstone(
        self, robot: str | None, msg: wire.Message | None, rejected: Rejected
    ) -> tuple[str, str, bytes] | None:
        """A rejection notice for the store, only for well-formed messages of the key's robot."""
        if robot is None or rejected.seq is None or rejected.robot != robot:
            return None
        if (
            msg is None
            or isinstance(msg, wire.Ack)
            or msg.robot != robot
            or (msg.seq != rejected.seq)
        ):
            return None
        self.counters.tombstones += 1
        return "rejected", robot, tombstone.encode(Tombstone(robot, msg.seq, rejected.reason))

    def reject(self, key: str, payload: bytes, rejected: Rejected) -> None:
        c = self.counters
        c.rejected += 1
        reason = rejected.reason.split(":")[0][:60]
        if len(c.reasons) < 64 or reason in c.reasons:
            c.reasons[reason] = c.reasons.get(reason, 0) + 1
        if self._log_budget():
            log(
                f"rejected {key[:120]} robot={rejected.robot} seq={rejected.seq}: {rejected.reason}"
            )
        try:
            self.dead_letters.record(payload, rejected, key)
        except OSError as exc:
            log(f"cannot write a dead letter: {exc}")
        c.dead_letters = self.dead_letters.recorded
        c.dead_letters_unwritten = self.dead_letters.dropped


class IngestService:
    """The bus adapter around `IngestCore`; `run` blocks until `stop` is set."""

    def __init__(
        self, session: zenoh.Session, ingest: IngestSettings, core: IngestCore, ident: str
    ) -> None:
        self.session = session
        self.settings = ingest
        self.core = core
        self.ident = ident
        self.queue: queue.Queue = queue.Queue(maxsize=ingest.queue)
        self.stop = threading.Event()
        self._publishers: dict[tuple[str, str], zenoh.Publisher] = {}
        self._lock = threading.Lock()  # counters are read by the status queryable
        self._last_state: tuple | None = None  # counters at the last progress line

    # -- callbacks: only enqueue or count -------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            tag = sample.attachment.to_bytes() if sample.attachment is not None else b""
            item = (str(sample.key_expr), sample.payload.to_bytes(), tag)
            if not enqueue_until_stopped(self.queue, item, self.stop):
                self.core.counters.dropped_at_shutdown += 1
        except Exception as exc:
            self.core.counters.callback_errors += 1
            log(f"callback error: {exc!r}")

    def on_miss(self, miss: zenoh.ext.Miss) -> None:
        try:
            self.core.counters.misses += int(miss.nb)
            log(
                f"zenoh reports {miss.nb} missed samples from {miss.source} "
                "(the robot's spool resends them)"
            )
        except Exception:
            self.core.counters.callback_errors += 1

    def on_status(self, query: zenoh.Query) -> None:
        try:
            with self._lock:
                status = self.core.counters.as_dict()
            status.update(
                process="ingest",
                ident=self.ident,
                queue=self.queue.qsize(),
                peak_rss=peak_rss_bytes(),
                restarts=supervisor_restarts(),
            )
            key = keys.status(self.core.site, "ingest", self.ident)  # the query may be a wildcard
            query.reply(key, json.dumps(status).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:
            self.core.counters.callback_errors += 1
            log(f"status query error: {exc!r}")

    # -- the worker ------------------------------------------------------------------
    def forward(self, robot: str, leaf: str, payload: bytes) -> None:
        pub = self._publishers.get((robot, leaf))
        if pub is None:
            pub = self.session.declare_publisher(
                keys.valid(self.core.site, robot, leaf),
                encoding=encoding(SCHEMA[leaf]),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            self._publishers[(robot, leaf)] = pub
        pub.put(payload)

    def work_one(self, timeout: float) -> bool:
        try:
            key, payload, tag = self.queue.get(timeout=timeout)
        except queue.Empty:
            return False
        with self._lock:
            try:
                target = self.core.handle(key, payload, tag, time.time())
            except Exception as exc:  # a bug must not stop the data path: count and dead-letter
                robot, _ = robot_and_leaf(key)
                self.core.counters.internal_errors += 1
                self.core.reject(
                    key, payload, Rejected(f"internal error: {exc!r}"[:300], robot, None)
                )
                return True
        if target is not None:
            leaf, robot, data = target
            self.forward(robot, leaf, data)
        return True

    def run(self, stop: threading.Event) -> None:
        site = self.core.site
        hist = zenoh.ext.HistoryConfig(
            detect_late_publishers=True, max_samples=self.settings.history_samples
        )
        subs = []
        listeners = []
        for leaf in LEAVES:
            sub = zenoh.ext.declare_advanced_subscriber(
                self.session,
                keys.all_robots(site, leaf),
                self.on_sample,
                history=hist,
                recovery=zenoh.ext.RecoveryConfig(heartbeat=True),
                subscriber_detection=True,
            )
            listeners.append(sub.sample_miss_listener(self.on_miss))
            subs.append(sub)
        status = self.session.declare_queryable(
            keys.status(site, "ingest", self.ident), self.on_status
        )
        log(f"serving site {site} as {self.ident}")
        progress_s = self.settings.progress_s
        last = time.monotonic()
        try:
            while not stop.is_set():
                self.work_one(0.1)
                if time.monotonic() - last >= progress_s:
                    self.progress()
                    last = time.monotonic()
        finally:
            self.stop.set()  # callbacks stop waiting on a full queue
            for entity in (*listeners, *subs, status):
                entity.undeclare()
            while self.work_one(0.0):  # forward what was already accepted
                pass
            for pub in self._publishers.values():
                pub.undeclare()
            self.progress(force=True)

    def progress(self, force: bool = False) -> None:
        c = self.core.counters
        state = (c.received, c.forwarded, c.rejected, c.duplicates, c.misses)
        if state == self._last_state and not force:
            return  # quiet while idle
        self._last_state = state
        log(
            f"received {c.received}, forwarded {c.forwarded} ({c.forwarded_detections} "
            f"detections), rejected {c.rejected}, duplicates {c.duplicates}, misses {c.misses}"
        )


def run(settings: Settings, stop: threading.Event) -> int:
    """Serve until `stop` is set; returns the exit code."""
    try:
        limits = Limits.from_settings(settings)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"bad validation limits: {exc}") from None
    ingest = settings.ingest
    ident = ingest.ident or f"{socket.gethostname()}-{os.getpid()}"
    keys.check_segment(ident, "ingest.ident")  # the host name, when the setting is empty
    dead = DeadLetters.from_settings(ingest, ident)
    core = IngestCore(settings.site.id, limits, dead, ingest.dedup_size)
    session = open_service_session(settings.bus, stop, log)
    if session is None:  # stopped while waiting for the router
        return 0
    with session:
        IngestService(session, ingest, core, ident).run(stop)
    log("stopped")
    return 0
