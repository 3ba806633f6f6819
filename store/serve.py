"""`whyte-store serve`: persist validated messages into daily shards and acknowledge them.

Subscribes to ``keys.all_valid(site)``; the zenoh callback only copies the
payload into a bounded queue (blocking when full: back-pressure to ingest
and, through BLOCK, to the robots). The writer thread (the main thread)
decodes and appends into `ShardStore`, which de-duplicates by (robot, seq)
and flushes/fsyncs per its `SyncPolicy`. After a flush it publishes, per
robot touched, an `Ack` of what is durable on ``keys.ack(site, robot)``, and
repeats every robot's ack every ``store.ack_repeat_s`` (restarted robots
learn their state). When event time passes a day's end plus the grace, the
day is closed and compacted and ``keys.day_closed(site, day)`` is published.

Defence in depth: every message is validated again with ingest's own
`validate` (same limits, wall clock now), so a put straight on
``valid/<robot>/*`` that skipped ingest is refused, counted and dead-lettered
(``store.dead_letter_dir``), never stored and never acknowledged.

Queryables: ``keys.shards(site)`` (the day list, `formats.day_list`), ``keys.shards(site)
+ "/<day>"`` (one day as msgpack columns, `formats.day`) and
``keys.status(site, "store", ident)`` (JSON counters, quarantined shards).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import queue
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from whyte.core import keys
from whyte.core.bus import encoding, enqueue_until_stopped, open_service_session
from whyte.core.errors import Rejected
from whyte.core.processes import peak_rss_bytes, supervisor_restarts
from whyte.core.settings import ConfigError, Settings
from whyte.core.signing import Signer
from whyte.formats import day as day_format
from whyte.formats import day_list, tombstone, wire
from whyte.formats.dead_letters import DeadLetters
from whyte.formats.validation import Limits, validate
from whyte.store.engine import ShardStore
from whyte.store.errors import StoreError
from whyte.store.sync import SyncPolicy

NAME = "whyte-store serve"


def log(message: str) -> None:
    print(f"{NAME}: {message}", file=sys.stderr, flush=True)


class StoreService:
    """The bus adapter around `ShardStore`."""

    def __init__(
        self,
        session: zenoh.Session,
        settings: Settings,
        shards: ShardStore,
        ident: str,
        dead_letters: DeadLetters | None = None,
        signer: Signer | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.session = session
        self.clock = clock  # seconds, monotonic: every time the service compares
        self.settings = settings.store
        self.shards = shards
        self.site = shards.site
        self.ident = ident
        self.limits = store_limits(settings)
        self.dead_letters = dead_letters or DeadLetters(Path(self.settings.dead_letter_dir))
        self.signer = signer or Signer(None, "store")  # robots trust only signed acks
        self.queue: queue.Queue = queue.Queue(maxsize=self.settings.queue)
        self.alive: queue.Queue = queue.Queue(maxsize=4096)  # (robot, joined) from liveliness
        self.stop = threading.Event()
        self.counters = dict.fromkeys(
            (
                "received",
                "stored",
                "stored_detections",
                "duplicates",
                "duplicate_detections",
                "tombstones",
                "invalid",
                "refused",
                "refused_detections",
                "dead_letters",
                "acks_published",
                "days_closed_published",
                "callback_errors",
                "alive_events_dropped",
                "dropped_at_shutdown",
                "queries",
                "store_errors",
            ),
            0,
        )
        self._touched: set[str] = set()
        self.robots_heard: dict[str, float] = {}  # robot -> wall time of its latest message
        self._ack_pubs: dict[str, zenoh.Publisher] = {}
        self._last_flushes = 0
        self._last_ack = 0.0
        self._last_repeat = 0.0
        self._last_state: tuple | None = None  # counters at the last progress line
        self._failing_since: float | None = None  # first store error since the last good flush
        self._last_error_log = 0.0
        self._flushes_ok = 0
        self.last_error = ""  # the latest store error (kept after recovery, for status)
        self.last_refusal = ""  # the latest message refused by re-validation
        self.fatal = ""  # set when the disk keeps failing: the process exits 1

    # -- callbacks: only enqueue, answer queries, count ---------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            item = (str(sample.key_expr), sample.payload.to_bytes())
            if not enqueue_until_stopped(self.queue, item, self.stop):
                self.counters["dropped_at_shutdown"] += 1
        except Exception as exc:
            self.counters["callback_errors"] += 1
            log(f"callback error: {exc!r}")

    def on_alive(self, sample: zenoh.Sample) -> None:
        """A robot's liveliness token came or went (it counts in the day-closing quorum)."""
        try:
            robot = str(sample.key_expr).split("/")[-2]
            self.alive.put_nowait((robot, sample.kind == zenoh.SampleKind.PUT))
        except queue.Full:
            self.counters["alive_events_dropped"] += 1
        except Exception as exc:
            self.counters["callback_errors"] += 1
            log(f"liveliness callback error: {exc!r}")

    def on_shards(self, query: zenoh.Query) -> None:
        try:
            self.counters["queries"] += 1
            root = keys.shards(self.site)
            days = self.shards.days()
            if query.key_expr.intersects(zenoh.KeyExpr(root)):
                query.reply(root, day_list.encode(days), encoding=encoding(day_list.SCHEMA))
            for info in days:
                key = f"{root}/{info.day}"
                if query.key_expr.intersects(zenoh.KeyExpr(key)):
                    query.reply(
                        key,
                        day_format.encode(self.shards.read_day(info.day)),
                        encoding=encoding(day_format.SCHEMA),
                    )
        except Exception as exc:
            self.counters["callback_errors"] += 1
            log(f"shards query error: {exc!r}")
            with contextlib.suppress(Exception):
                query.reply_err(str(exc)[:200].encode())

    def on_status(self, query: zenoh.Query) -> None:
        try:
            key = keys.status(self.site, "store", self.ident)  # the query may be a wildcard
            query.reply(
                key, json.dumps(self.status()).encode(), encoding=zenoh.Encoding.APPLICATION_JSON
            )
        except Exception as exc:
            self.counters["callback_errors"] += 1
            log(f"status query error: {exc!r}")

    def status(self) -> dict[str, Any]:
        days = self.shards.days()
        status: dict[str, Any] = dict(self.counters)
        status.update(
            process="store",
            ident=self.ident,
            queue=self.queue.qsize(),
            days=len(days),
            bytes=sum(d.bytes for d in days),
            closed_days=[d.day for d in days if d.closed],
            detections=sum(d.detections for d in days),
            peak_rss=peak_rss_bytes(),
            restarts=supervisor_restarts(),
            robots_heard=dict(self.robots_heard),
            open_days=self.shards.open_days(),
            shard=dict(self.shards.counters),
            quarantined=[q.as_dict() for q in self.shards.quarantined],
            watermark=self.shards.watermarks.site(),
            last_refusal=self.last_refusal,
            last_error=self.last_error,
            failing_s=None
            if self._failing_since is None
            else round(self.clock() - self._failing_since, 1),
        )
        return status

    # -- the writer ----------------------------------------------------------------------
    def handle(self, key: str, payload: bytes) -> None:
        c = self.counters
        c["received"] += 1
        leaf = key.rsplit("/", 1)[-1]
        key_robot = key.split("/")[-2]
        try:
            if leaf == "rejected":
                notice = tombstone.decode(payload)
                if notice.robot != key_robot:
                    raise wire.WireError("rejection notice for another robot's key")
                if self.shards.append_rejected(notice.robot, notice.seq, notice.reason):
                    c["tombstones"] += 1
                else:
                    c["duplicates"] += 1
                self._touched.add(notice.robot)
                self.robots_heard[notice.robot] = time.time()
                return
            msg = validate(payload, self.site, self.limits, time.time(), robot=key_robot)
            if self.shards.append(msg):
                c["stored"] += 1
                if isinstance(msg, wire.DetectionBatch):
                    c["stored_detections"] += len(msg)
            else:
                c["duplicates"] += 1
                if isinstance(msg, wire.DetectionBatch):
                    c["duplicate_detections"] += len(msg)
            self._touched.add(msg.robot)
            self.robots_heard[msg.robot] = time.time()
        except Rejected as exc:  # did not come through ingest, or ingest is wrong: not stored
            self.refuse(key, payload, exc)
        except wire.WireError as exc:  # an unreadable rejection notice
            c["invalid"] += 1
            log(f"dropped an unreadable message on {key[:120]}: {exc}")
        except StoreError as exc:  # not taken, not acknowledged: the robot resends it
            self.store_error(exc)

    def refuse(self, key: str, payload: bytes, exc: Rejected) -> None:
        """Count, dead-letter and log (the first ones, then every 100th) a refused message."""
        c = self.counters
        c["refused"] += 1
        with contextlib.suppress(Exception):
            c["refused_detections"] += len(wire.decode(payload))
        self.last_refusal = f"{key[:120]}: {exc.reason[:200]}"
        try:
            self.dead_letters.record(payload, exc, key)
        except OSError as err:
            log(f"cannot write a dead letter: {err}")
        c["dead_letters"] = self.dead_letters.recorded
        if c["refused"] <= 10 or c["refused"] % 100 == 0:
            log(
                f"refused message {c['refused']} (robot {exc.robot}, seq {exc.seq}) "
                f"on {key[:120]}: {exc.reason[:200]}; not stored, dead-lettered"
            )

    def publish_acks(self, robots: set[str] | list[str]) -> None:
        acks = self.shards.acks()
        for robot in robots:
            ack = acks.get(robot)
            if ack is None:
                continue
            pub = self._ack_pubs.get(robot)
            if pub is None:
                pub = self.session.declare_publisher(
                    keys.ack(self.site, robot),
                    encoding=encoding(wire.ACK_SCHEMA),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                self._ack_pubs[robot] = pub
            payload = wire.encode(ack)
            pub.put(payload, attachment=self.signer.attachment(keys.ack(self.site, robot), payload))
            self.counters["acks_published"] += 1

    def store_error(self, exc: StoreError) -> None:
        """Count and log (once a second) a failing disk; give up after `store.error_exit_s`."""
        now = self.clock()
        self.counters["store_errors"] += 1
        self.last_error = str(exc)[:300]
        if self._failing_since is None:
            self._failing_since = now
            log(f"error: the store refuses data, writes fail: {exc}")
        if now - self._last_error_log >= 1.0:
            log(f"store error (nothing unflushed is acknowledged; robots resend): {exc}")
            self._last_error_log = now
        if now - self._failing_since >= self.settings.error_exit_s:
            self.fatal = f"writes failing for {now - self._failing_since:.0f} s: {exc}"

    def after_work(self, now: float) -> None:
        """Flush when due, then ack what became durable; close days; repeat acks."""
        try:
            self._after_work(now)
        except StoreError as exc:
            self.store_error(exc)
            return
        if self.shards.counters["flushes"] != self._flushes_ok:
            self._flushes_ok = self.shards.counters["flushes"]
            if self._failing_since is not None:
                log(f"writes succeed again after {now - self._failing_since:.1f} s of errors")
            self._failing_since = None

    def _after_work(self, now: float) -> None:
        self._note_alive()
        self.shards.flush_if_due()
        flushes = self.shards.counters["flushes"]
        if self._touched and (
            flushes != self._last_flushes or now - self._last_ack >= self.shards.sync.every_s
        ):
            self.shards.flush()  # everything appended so far is durable: ack it all
            self.publish_acks(sorted(self._touched))
            self._touched.clear()
            self._last_ack = now
            flushes = self.shards.counters["flushes"]
        self._last_flushes = flushes
        if now - self._last_repeat >= self.settings.ack_repeat_s:
            self.publish_acks(sorted(self.shards.acks()))
            self._last_repeat = now
        for day in self.shards.close_due():
            self.session.put(
                keys.day_closed(self.site, day),
                json.dumps({"site": self.site, "day": day}).encode(),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            self.counters["days_closed_published"] += 1
            log(f"closed day {day}")

    def _note_alive(self) -> None:
        while True:
            try:
                robot, joined = self.alive.get_nowait()
            except queue.Empty:
                return
            try:
                keys.check_segment(robot, "robot")
            except ValueError:
                continue
            self.shards.robot_alive(robot, joined)
            self.robots_heard[robot] = time.time()  # joined or left: heard of it just now

    def work(self, timeout: float, limit: int = 256) -> int:
        done = 0
        try:
            item = self.queue.get(timeout=timeout)
        except queue.Empty:
            return 0
        while True:
            self.handle(*item)
            done += 1
            if done >= limit:
                return done
            try:
                item = self.queue.get_nowait()
            except queue.Empty:
                return done

    def run(self, stop: threading.Event) -> int:
        """Serve until `stop`; 0, or 1 when the disk kept failing (`fatal`)."""
        sub = self.session.declare_subscriber(keys.all_valid(self.site), self.on_sample)
        shards_q = self.session.declare_queryable(
            keys.shards(self.site) + "/**", self.on_shards, complete=True
        )
        status_q = self.session.declare_queryable(
            keys.status(self.site, "store", self.ident), self.on_status
        )
        alive_sub = self.session.liveliness().declare_subscriber(
            keys.all_robots(self.site, "alive"), self.on_alive, history=True
        )
        log(f"serving site {self.site} as {self.ident} into {self.shards.directory}")
        progress_s = self.settings.progress_s
        last = self.clock()
        try:
            while not stop.is_set() and not self.fatal:
                self.work(0.05)
                now = self.clock()
                self.after_work(now)
                if now - last >= progress_s:
                    self.progress()
                    last = now
        finally:
            self.stop.set()
            sub.undeclare()
            while not self.fatal and self.work(0.0):  # store what was already received
                pass
            self.after_work(self.clock())
            with contextlib.suppress(StoreError):
                self.shards.flush()
                self.publish_acks(sorted(self.shards.acks()))
            for entity in (shards_q, status_q, alive_sub, *self._ack_pubs.values()):
                entity.undeclare()
            self.progress(force=True)
        if self.fatal:
            log(f"error: {self.fatal}; exiting so that a restart recovers the shards")
            return 1
        return 0

    def progress(self, force: bool = False) -> None:
        c = self.counters
        state = (c["received"], c["stored"], c["duplicates"], c["tombstones"], c["invalid"])
        if state == self._last_state and not force:
            return  # quiet while idle
        self._last_state = state
        log(
            f"received {c['received']}, stored {c['stored']} ({c['stored_detections']} "
            f"detections), duplicates {c['duplicates']}, tombstones {c['tombstones']}, "
            f"invalid {c['invalid']}, queue {self.queue.qsize()}, "
            f"peak RSS {peak_rss_bytes() / 1e6:.0f} MB"
        )


def store_limits(settings: Settings) -> Limits:
    """Ingest's limits, with one day more of past: what ingest just passed is not refused here
    because the store sees it a little later (a robot's spool replayed after a long outage)."""
    limits = Limits.from_settings(settings)
    return dataclasses.replace(limits, max_past_s=limits.max_past_s + 86_400.0)


def log_quarantine(shards: ShardStore) -> None:
    """Loudly, every unrepaired quarantined shard and each range that could not be read."""
    for entry in shards.quarantined:
        log(f"ERROR: shard of {entry.day} is damaged and quarantined as {entry.path}")
        for finding in entry.findings:
            log(f"ERROR:   {entry.day}: {finding}")
    if shards.quarantined:
        log(
            f"ERROR: {len(shards.quarantined)} quarantined shard(s): their readable records "
            "count as stored; stop the store and run `whyte-store repair`"
        )


def run(settings: Settings, stop: threading.Event) -> int:
    store = settings.store
    ident = store.ident or f"{socket.gethostname()}-{os.getpid()}"
    keys.check_segment(ident, "store.ident")  # the host name, when the setting is empty
    try:
        shards = ShardStore(
            Path(store.data_dir),
            settings.site.id,
            settings.site.zone.key,
            SyncPolicy.from_settings(store),
            grace_s=store.close_grace_s,
            quorum=store.close_quorum,
            idle_s=store.close_idle_s,
        )
    except (StoreError, ValueError) as exc:
        raise ConfigError(str(exc)) from None
    try:
        log(
            f"recovered {len(shards.days())} days; torn bytes cut "
            f"{shards.counters['torn_bytes_truncated']}"
        )
        log_quarantine(shards)
        signer = Signer.for_site(settings.site, "store")  # the key is made on first start
        session = open_service_session(settings.bus, stop, log)
        if session is None:  # stopped while waiting for the router
            return 0
        with session:
            code = StoreService(session, settings, shards, ident, signer=signer).run(stop)
    finally:
        with contextlib.suppress(StoreError):
            shards.close()
    log("stopped")
    return code
