"""Robot-side publisher: replays detections onto the bus, exactly once end to end.

Pure part (no I/O): `plan` turns sorted detections and watched spans into a
deterministic, time-ordered stream of `Planned` messages (batches closed by
size or by event-time age, coverage reports cut at `coverage_interval_s`).
Because the plan is a pure function of the source and the batching settings,
message *i* of a source always gets seq ``seq_base + i``: a restarted robot
regenerates the same messages and skips those it already spooled.

Bus part: `Publisher.run` paces the plan (``speed`` times faster than wall time,
0 = as fast as possible), writes each message to the `Spool` *before*
publishing it (BLOCK, advanced publisher cache), retransmits spooled messages
the store has not acknowledged within the retransmit timeout (with back-off),
and trims the spool on acks from ``keys.ack(site, robot)``.
"""

from __future__ import annotations

import heapq
import json
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import zenoh
import zenoh.ext

from whyte.core import keys
from whyte.core.bus import encoding
from whyte.core.local_days import LocalDays
from whyte.core.processes import peak_rss_bytes
from whyte.core.settings import IngestSettings, Settings
from whyte.core.signing import SignatureError, Verifier, attachment_bytes
from whyte.formats import wire
from whyte.formats.files import read_detections, watched_spans
from whyte.ingest.spool import Pending, Spool

LEAF_SCHEMA = {"detections": wire.DETECTIONS_SCHEMA, "coverage": wire.COVERAGE_SCHEMA}


# -- sources ---------------------------------------------------------------------


@dataclass(frozen=True)
class Source:
    """Sorted detections of one robot and the spans it watched (Unix s, already re-timed)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    spans: tuple[tuple[float, float], ...]
    area: tuple[float, float, float, float]
    signature: str  # identifies the replay (file or simulator arguments) across restarts

    def __len__(self) -> int:
        return int(self.t.size)


def read_lincoln(
    path: str | Path,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, ...] | None]:
    """Columns t, x, y of a detection file (any ``formats.files`` kind: text, CSV, .npy,
    JSON export) and its optional header (t0 t1 xmin xmax ymin ymax)."""
    data = read_detections(path, retimed=True)  # re-timed: ingest checks what is sent
    header = None
    if data.span is not None and data.bounds is not None:
        header = (*data.span, *data.bounds)
    order = np.argsort(data.t, kind="stable")
    return data.t[order], data.x[order], data.y[order], header


def lincoln_source(
    path: str | Path,
    start: float,
    tz: str,
    bounds: tuple[float, float, float, float],
    align_midnight: bool = True,
    bag: object = None,
) -> Source:
    """A detection file or ROS bag re-timed to `start`.

    With `align_midnight` the local midnight of the file's first day moves to
    `start` (times of day are kept when `start` is a midnight, as
    ``whyte-ingest publish --start`` gives); without, the file's first instant
    moves to `start`. The watched spans are those the file declares (a ROS
    bag: its topic's first to last message), else each local day's first to
    last detection. `bag` holds the ``BagOptions`` of a bag.
    """
    data = read_detections(path, bag=bag, retimed=True)  # ingest checks what is sent
    order = np.argsort(data.t, kind="stable")
    t, x, y = data.t[order], data.x[order], data.y[order]
    if t.size == 0 and data.span is None and data.coverage is None:
        raise ValueError(f"{path}: no detections and no header")
    area = tuple(data.bounds) if data.bounds is not None else tuple(bounds)
    watched = watched_spans(data, tz)  # declared, else each day's first to last detection
    t0 = min(float(watched[0, 0]), float(t[0]) if t.size else np.inf)
    offset = start - (LocalDays(tz).midnight(t0) if align_midnight else t0)
    signature = json.dumps(
        {"kind": "lincoln", "path": str(Path(path).resolve()), "rows": int(t.size)}
    )
    spans = tuple((float(lo) + offset, float(max(hi, lo)) + offset) for lo, hi in watched)
    return Source(t + offset, x, y, spans, area, signature)  # type: ignore[arg-type]


def sim_source(
    robot: str, robots: int, days: float, seed: int, per_day: float, start: float, tz: str
) -> Source:
    """One robot's share of the seeded T-junction simulator, sampled from `start`."""
    from whyte.ingest.sim import BOUNDS, Simulator

    names = tuple(f"robot{i + 1}" for i in range(robots))
    if robot not in names:
        raise ValueError(
            f"--robot must be one of {', '.join(names)} with --robots {robots}, got {robot!r}"
        )
    sample = Simulator(seed=seed, detections_per_day=per_day, tz=tz, robots=names)
    mine = sample.sample(start, days).for_robot(robot)
    signature = json.dumps(
        {
            "kind": "sim",
            "robot": robot,
            "robots": robots,
            "days": days,
            "seed": seed,
            "per_day": per_day,
            "tz": tz,
        }
    )
    return Source(mine.t, mine.x, mine.y, tuple(mine.coverage), BOUNDS, signature)


# -- the plan (pure) ---------------------------------------------------------------


@dataclass(frozen=True)
class Planned:
    """One message to send once event time reaches `ready_t`."""

    ready_t: float
    leaf: str  # "detections" or "coverage"
    lo: int = 0  # detections: rows [lo, hi) of the source
    hi: int = 0
    t0: float = 0.0  # coverage: watched [t0, t1)
    t1: float = 0.0


def plan_batches(t: np.ndarray, size: int, age_s: float, end_t: float) -> Iterator[Planned]:
    """Batches of at most `size` rows spanning less than `age_s` of event time."""
    n = int(t.size)
    lo = 0
    while lo < n:
        hi = min(lo + size, int(np.searchsorted(t, t[lo] + age_s, side="left")))
        hi = max(hi, lo + 1)
        full = hi - lo == size
        ready = (
            float(t[hi - 1]) if full else min(float(t[lo]) + age_s, max(end_t, float(t[hi - 1])))
        )
        yield Planned(ready, "detections", lo=lo, hi=hi)
        lo = hi


def plan_coverage(spans: Iterable[tuple[float, float]], interval_s: float) -> Iterator[Planned]:
    """Watched spans cut at multiples of `interval_s`; each chunk is sent when it ends."""
    for a, b in spans:
        cut = a
        while cut < b:
            nxt = min(b, (np.floor(cut / interval_s) + 1.0) * interval_s)
            yield Planned(float(nxt), "coverage", t0=float(cut), t1=float(nxt))
            cut = nxt


def plan(
    source: Source, batch_size: int, batch_age_s: float, coverage_interval_s: float
) -> Iterator[Planned]:
    """The whole message stream of a source, ordered by ready time (batches first on ties);
    nothing for a source that saw nobody and watched nothing (a simulated weekend)."""
    ends = [b for _, b in source.spans] + ([float(source.t[-1])] if len(source) else [])
    if not ends:
        return
    end_t = max(ends)
    batches = (
        (p.ready_t, 0, i, p)
        for i, p in enumerate(plan_batches(source.t, batch_size, batch_age_s, end_t))
    )
    cover = (
        (p.ready_t, 1, i, p) for i, p in enumerate(plan_coverage(source.spans, coverage_interval_s))
    )
    for _, _, _, item in heapq.merge(batches, cover):
        yield item


def build(
    item: Planned, source: Source, site: str, robot: str, frame: str, seq: int
) -> wire.DetectionBatch | wire.CoverageReport:
    if item.leaf == "detections":
        sl = slice(item.lo, item.hi)
        return wire.DetectionBatch(
            site=site,
            robot=robot,
            frame=frame,
            seq=seq,
            t=source.t[sl],
            x=source.x[sl],
            y=source.y[sl],
        )
    return wire.CoverageReport(
        site=site, robot=robot, seq=seq, t0=item.t0, t1=item.t1, area=source.area
    )


Outgoing = tuple[int, float, str, bytes, int]  # seq, ready_t, leaf, payload, detections


# -- the bus side ------------------------------------------------------------------


@dataclass
class PublisherSettings:
    retransmit_s: float = 5.0
    retransmit_limit: int = 256  # messages resent per tick at most
    window_bytes: int = 8 << 20  # sent but unacknowledged bytes at most (flow control)
    cache_samples: int = 256
    heartbeat_s: float = 0.5
    progress_s: float = 2.0
    state_sync_s: float = 0.5


def spool_from_settings(ingest: IngestSettings, site: str, robot: str) -> Spool:
    """The robot's disk spool as the `[ingest]` settings say."""
    return Spool(
        Path(ingest.spool_dir) / site / robot,
        max_bytes=ingest.spool_max_bytes,
        segment_bytes=ingest.spool_segment_bytes,
        fsync=ingest.spool_fsync,
    )


def _publisher_settings(ingest: IngestSettings) -> PublisherSettings:
    """Publisher timing and flow control as the `[ingest]` settings say."""
    return PublisherSettings(
        retransmit_s=ingest.retransmit_s,
        window_bytes=ingest.window_bytes,
        cache_samples=ingest.cache_samples,
        progress_s=ingest.progress_s,
    )


def publisher_from_settings(
    session: zenoh.Session,
    settings: Settings,
    robot: str,
    spool: Spool,
    log: Callable[[str], None],
    watched: Sequence[tuple[float, float]] = (),
) -> Publisher:
    """The robot's publisher as the settings say; only the store's signed acks trim its spool."""
    return Publisher(
        session,
        settings.site.id,
        robot,
        spool,
        _publisher_settings(settings.ingest),
        log,
        Verifier.for_site(settings.site, "store"),
        settings.site.zone.key,
        watched,
    )


@dataclass
class Counters:
    published: int = 0  # messages sent for the first time
    detections: int = 0  # detections in those messages
    retransmitted: int = 0
    retransmitted_detections: int = 0  # detections in those resends (they reach the store twice)
    acked: int = 0
    spool_full_waits: int = 0
    ack_errors: int = 0
    acks_forged: int = 0  # acks refused: unsigned, or not signed by the site's store key
    acks_beyond_sent: int = 0  # acks that claimed seqs this robot never sent (clamped)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class _AckBox:
    """Latest ack payload from the bus (acks are cumulative: keeping the latest loses nothing)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    payload: tuple[bytes, bytes | None] | None = None  # (ack bytes, signature attachment)
    event: threading.Event = field(default_factory=threading.Event)
    received: int = 0

    def put(self, payload: tuple[bytes, bytes | None]) -> None:
        with self.lock:
            self.payload = payload
            self.received += 1
        self.event.set()

    def take(self) -> tuple[bytes, bytes | None] | None:
        with self.lock:
            payload, self.payload = self.payload, None
            self.event.clear()
        return payload


class Publisher:
    """Publishes one robot's messages through its spool; see the module docstring."""

    def __init__(
        self,
        session: zenoh.Session,
        site: str,
        robot: str,
        spool: Spool,
        settings: PublisherSettings,
        log: Callable[[str], None],
        verifier: Verifier,
        tz: str = "UTC",
        watched: Sequence[tuple[float, float]] = (),
    ) -> None:
        """`tz` and `watched` (the source's watched spans) only word the progress lines."""
        self.session = session
        # Acks delete spooled data: only those signed by the site's store key count.
        self.verifier = verifier
        self._ack_key = keys.ack(site, robot)
        self._last_forged_log = float("-inf")
        self._highest_sent = -1  # acks never trim beyond what was put on the bus
        self.site = site
        self.robot = robot
        self.spool = spool
        self.settings = settings
        self.log = log
        self.counters = Counters()
        self._acks = _AckBox()
        self._publishers: dict[str, zenoh.ext.AdvancedPublisher] = {}
        self._entities: list = []
        self._last_progress = time.monotonic()
        self._last_progress_detections = 0
        self._last_state_sync = time.monotonic()
        self._unsent: deque[Pending] = deque()
        self._last_ack_progress = float("-inf")  # when an ack last freed spooled messages
        self._highest_acked = -1
        self._boot = os.urandom(4).hex()  # distinguishes this process's sends from a restart's
        self.last_detection_t: float | None = None  # event time of the newest batch published
        self.last_publish_at: float | None = None  # wall time (Unix s) it was published
        self.tz = tz
        self.watched = sorted(watched)
        self._clock: tuple[float, float, float] | None = None  # wall0, event0, speed of run()
        self.replay_t: float | None = None  # event time of the message being published

    # -- lifecycle ---------------------------------------------------------------
    def __enter__(self) -> Publisher:
        s = self.settings
        for leaf, key in (
            ("detections", keys.detections(self.site, self.robot)),
            ("coverage", keys.coverage(self.site, self.robot)),
        ):
            self._publishers[leaf] = zenoh.ext.declare_advanced_publisher(
                self.session,
                key,
                encoding=encoding(LEAF_SCHEMA[leaf]),
                congestion_control=zenoh.CongestionControl.BLOCK,
                cache=zenoh.ext.CacheConfig(max_samples=s.cache_samples),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=s.heartbeat_s),
                publisher_detection=True,
            )
        self._entities.append(
            self.session.declare_subscriber(keys.ack(self.site, self.robot), self._on_ack)
        )
        self._entities.append(
            self.session.liveliness().declare_token(keys.alive(self.site, self.robot))
        )
        self._entities.append(
            self.session.declare_queryable(
                keys.status(self.site, "robot", self.robot), self._on_status
            )
        )
        return self

    def __exit__(self, *exc: object) -> None:
        for entity in self._entities:
            entity.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        self._entities.clear()
        self._publishers.clear()

    def status(self) -> dict[str, object]:
        """Counters, spool backlog and the last detection time (``whyte-query fleet``)."""
        spool = self.spool
        return {
            "process": "robot",
            "ident": self.robot,
            "site": self.site,
            "pid": os.getpid(),
            **self.counters.as_dict(),
            "backlog": len(spool.pending),
            "backlog_bytes": spool.pending_bytes,
            "in_flight_bytes": spool.in_flight_bytes,
            "next_seq": spool.next_seq,
            "last_detection_t": self.last_detection_t,
            "last_publish_at": self.last_publish_at,
            "peak_rss": peak_rss_bytes(),
        }

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            query.reply(
                keys.status(self.site, "robot", self.robot),
                json.dumps(self.status()).encode(),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        except Exception:  # never raise into zenoh
            self.counters.ack_errors += 1

    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            self.receive_ack(sample.payload.to_bytes(), attachment_bytes(sample))
        except Exception:  # never raise into zenoh
            self.counters.ack_errors += 1

    def receive_ack(self, payload: bytes, attachment: bytes | None) -> None:
        """Hand an ack (and its signature attachment) to the publishing loop's next
        `handle_acks`; nothing is trusted before that checks it."""
        self._acks.put((payload, attachment))

    # -- sending -------------------------------------------------------------------
    def send(self, item: Pending) -> None:
        self.note_sent(item, time.monotonic())
        tag = f"{self._boot}.{item.attempts}".encode()  # lets ingest drop zenoh-level replays only
        self._publishers[item.leaf].put(item.payload, attachment=tag)

    def note_sent(self, item: Pending, now: float) -> None:
        """`item` went on the bus at `now` (monotonic s): acks may trim up to its seq."""
        self.spool.mark_sent(item, now)
        self._highest_sent = max(self._highest_sent, item.seq)

    def pump(self) -> None:
        """Send spooled, never-sent messages in seq order while the window has room.

        The window (`window_bytes` sent but unacknowledged) keeps the pipeline
        shallow: a stage blocked for seconds would make zenoh close links
        (BLOCK waits at most `wait_before_close`) and lose what was in them.
        """
        unsent, spool = self._unsent, self.spool
        while unsent and (
            spool.in_flight_bytes < self.settings.window_bytes or not spool.in_flight_bytes
        ):
            item = unsent.popleft()
            if item.seq in spool.pending and not item.attempts:
                self.send(item)

    def handle_acks(self) -> None:
        taken = self._acks.take()
        if taken is None:
            return
        payload, signature = taken
        try:
            self.verifier.check(self._ack_key, payload, signature)
        except SignatureError as exc:
            self.counters.acks_forged += 1
            now = time.monotonic()
            if now - self._last_forged_log >= 5.0:  # a flood of forgeries: one line per 5 s
                self._last_forged_log = now
                self.log(
                    f"refused an ack on {self._ack_key}: {exc} "
                    f"({self.counters.acks_forged} refused so far); nothing trimmed"
                )
            return
        try:
            ack = wire.decode(payload)
        except wire.WireError as exc:
            self.counters.ack_errors += 1
            self.log(f"ignoring a malformed ack: {exc.reason}")
            return
        if not isinstance(ack, wire.Ack) or ack.robot != self.robot:
            self.counters.ack_errors += 1
            return
        through, stored = self._within_sent(ack.stored_through, ack.stored)
        freed = self.spool.ack(through, stored)
        self.counters.acked += freed
        self._highest_acked = max(self._highest_acked, through, max(stored, default=-1))
        if freed:
            self._last_ack_progress = time.monotonic()

    def _within_sent(self, through: int, stored: Iterable[int]) -> tuple[int, list[int]]:
        """An ack cut down to the seqs this robot has put on the bus (even a genuine store
        cannot have stored what was never sent; a claim beyond it is counted)."""
        sent = self._highest_sent
        kept = [seq for seq in stored if seq <= sent]
        if through > sent or len(kept) != len(stored):
            self.counters.acks_beyond_sent += 1
        return min(through, sent), kept

    def retransmit(self) -> None:
        """Resend what looks lost.

        While acks make progress, only holes below the highest acknowledged seq
        are resent (after the timeout): later messages are still in flight, and
        resending them would only add load to a busy pipeline. When acks stall
        for a timeout (the store is down, or the newest messages were lost),
        every message unacknowledged past its timeout is resent, with back-off.
        """
        now = time.monotonic()
        s = self.settings
        stalled = now - self._last_ack_progress >= s.retransmit_s
        for item in self.spool.overdue(
            now,
            s.retransmit_s,
            s.retransmit_limit,
            backoff=stalled,
            below=None if stalled else self._highest_acked,
        ):
            if item.attempts:
                self.counters.retransmitted += 1
                if item.leaf == "detections":
                    self.counters.retransmitted_detections += len(wire.decode(item.payload))
            self.send(item)

    def housekeeping(self, force_progress: bool = False) -> None:
        self.handle_acks()
        self.pump()
        self.retransmit()
        now = time.monotonic()
        if now - self._last_state_sync >= self.settings.state_sync_s:
            self.spool.sync_state()
            self._last_state_sync = now
        if force_progress or now - self._last_progress >= self.settings.progress_s:
            self.progress(now)

    def progress(self, now: float) -> None:
        c = self.counters
        dt = max(now - self._last_progress, 1e-9)
        rate = (c.detections - self._last_progress_detections) / dt
        self.log(
            f"published {c.published} msgs ({c.detections} detections), acked {c.acked}, "
            f"backlog {len(self.spool.pending)}, retransmitted {c.retransmitted}, "
            f"{rate:,.0f} detections/s" + self._replay_position(now)
        )
        self._last_progress = now
        self._last_progress_detections = c.detections

    def _replay_position(self, now: float) -> str:
        """`replay_position` of the event time the replay has reached, if it has started."""
        if self.replay_t is None:
            return ""
        t = self.replay_t
        if self._clock is not None and self._clock[2] > 0:  # the clock, unless publishing lags
            wall0, event0, speed = self._clock
            t = min(t, event0 + (now - wall0) * speed)
        return "; " + replay_position(t, self.tz, self.watched)

    # -- the loop --------------------------------------------------------------------
    def run(
        self,
        messages: Iterable[Outgoing],
        speed: float,
        stop: threading.Event,
        wait: bool,
        timeout_s: float | None,
    ) -> int:
        """Publish `messages` ((seq, ready_t, leaf, payload, detections), see `encoded`).

        Returns 0 when done (everything acked unless `wait` is False) or stopped
        by a signal (what is unacknowledged stays in the spool), 1 on an ack timeout.
        """
        spool = self.spool
        # spooled before a restart = possibly on the bus already: acks may cover it
        self._highest_sent = max(self._highest_sent, spool.next_seq - 1)
        self._unsent.extend(spool.pending.values())  # a restart: resend what was never acked
        if spool.pending:
            self.log(f"resending {len(spool.pending)} unacknowledged messages from the spool")
        self.pump()
        wall0 = event0 = None
        for seq, ready_t, leaf, payload, count in messages:
            if seq < spool.next_seq:  # spooled before a restart
                continue
            if wall0 is None:
                wall0, event0 = time.monotonic(), ready_t
                self._clock = (wall0, event0, speed)
            self.replay_t = ready_t
            if not self._wait_until(wall0, event0, ready_t, speed, stop, len(payload)):
                return self._stopped()
            self._unsent.append(spool.append(seq, leaf, payload))
            self.pump()
            self.counters.published += 1
            self.counters.detections += count
            if count:
                self.last_detection_t, self.last_publish_at = ready_t, time.time()
            if self._acks.event.is_set() or self.counters.published % 64 == 0:
                self.housekeeping()
        return self._finish(stop, wait, timeout_s)

    def _wait_until(
        self,
        wall0: float,
        event0: float,
        ready_t: float,
        speed: float,
        stop: threading.Event,
        incoming: int,
    ) -> bool:
        """Sleep until the message is due and the spool has room; False if stopped."""
        while True:
            if stop.is_set():
                return False
            now = time.monotonic()
            due = wall0 + (ready_t - event0) / speed if speed > 0 else now
            full = self.spool.full(incoming)
            if now >= due and not full:
                return True
            if full:
                self.counters.spool_full_waits += 1
            self._acks.event.wait(min(0.1, max(due - now, 0.001)) if not full else 0.05)
            self.housekeeping()

    def _finish(self, stop: threading.Event, wait: bool, timeout_s: float | None) -> int:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while wait and self.spool.pending and not stop.is_set():
            if deadline is not None and time.monotonic() > deadline:
                self.housekeeping(force_progress=True)
                self.log(
                    f"error: {len(self.spool.pending)} messages still unacknowledged after "
                    f"{timeout_s:g} s; they stay in the spool and are resent on restart"
                )
                return 1
            self._acks.event.wait(0.1)
            self.housekeeping()
        if stop.is_set():
            return self._stopped()
        self.housekeeping(force_progress=True)
        return 0

    def _stopped(self) -> int:
        self.housekeeping(force_progress=True)
        self.log(
            f"stopped by a signal; {len(self.spool.pending)} unacknowledged messages stay "
            "in the spool (resent on restart)"
        )
        return 0


def encoded(
    source: Source,
    planned: Iterable[Planned],
    site: str,
    robot: str,
    frame: str,
    first_seq: int,
    skip_below: int = 0,
) -> Iterator[Outgoing]:
    """Encode the plan lazily; message i gets seq first_seq + i; seqs < skip_below are skipped."""
    for i, item in enumerate(planned):
        seq = first_seq + i
        if seq < skip_below:
            continue
        msg = build(item, source, site, robot, frame, seq)
        count = item.hi - item.lo if item.leaf == "detections" else 0
        yield seq, item.ready_t, item.leaf, wire.encode(msg), count


def replay_position(t: float, tz: str, watched: Sequence[tuple[float, float]] = ()) -> str:
    """Event time `t` as a local weekday, date and time, and whether the robot watched then.

    A replay at high speed spends most wall time in nights and weekends, when
    nothing is sent: progress lines say so instead of looking stalled.
    """
    text = f"replaying {datetime.fromtimestamp(t, ZoneInfo(tz)):%a %Y-%m-%d %H:%M %Z}"
    if not watched:
        return text
    if any(a <= t < b for a, b in watched):
        return text + ", watched"
    return text + ", unobserved (the robot is not watching)"


def stderr_log(name: str) -> Callable[[str], None]:
    def log(message: str) -> None:
        print(f"{name}: {message}", file=sys.stderr, flush=True)

    return log
