"""`whyte-ingest ros2`: a ROS 2 robot's live people detections, from its own zenoh bus.

ROS 2 with rmw_zenoh publishes each message as CDR on the key
``<domain>/<topic>/<type>/<type_hash>`` with an attachment (sequence number,
source timestamp, publisher GID; ``whyte.ros.rmw``). This process subscribes
to ``<domain>/<topic>/*/*`` on the robot's session (any type, any hash, so an
unexpected type is seen and counted rather than silently missed), decodes
each message (``whyte.ros.bags.decode_cdr``: rosbags' deserializer, or the
tested fast reader for the array types), and feeds the robot-side publisher —
disk spool, seqs, acks, retransmission — exactly as a replay does: a ROS 2
robot becomes a whyte robot with one command.

Messages of another type, in another frame (with no transform), outside the
site's bounds, undecodable, or with a malformed attachment are counted and
dead-lettered (``ingest.dead_letter_dir``) like any bad input; a message
repeated by zenoh (same GID, sequence number not above the last seen) is
counted as a duplicate and dropped. Detections are batched by
``ingest.batch_size`` / ``ingest.batch_age_s`` (wall time); the time this
process was subscribed is reported as coverage every
``ingest.coverage_interval_s``.

Pure core: `Decoder` (one sample -> rows or a rejection) and `Batcher`
(rows -> the publisher's messages); `run` is the thin bus adapter.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from whyte.core.errors import Rejected
from whyte.core.settings import Ros2Settings, Settings
from whyte.formats import wire
from whyte.formats.dead_letters import DeadLetters
from whyte.ros import bags, rmw

Sample = tuple[str, bytes, bytes | None, float]  # key, payload, attachment, receive time


@dataclass(frozen=True)
class Ros2Options:
    topic: str
    type: str
    domain: int = 0
    frame: str = "map"
    transform: tuple[float, float, float] | None = None
    time: str = "header"  # or "receive"
    msg_defs: tuple[str, ...] = ()
    positions: str | None = None  # a field path (ros/fieldpath.py): any type --msg-def gives


@dataclass
class Ros2Counters:
    samples: int = 0  # samples taken from the bus
    messages: int = 0  # decoded and accepted
    positions: int = 0  # detections accepted
    empty: int = 0  # accepted messages with nobody in them
    duplicates: int = 0
    rejected: int = 0  # dead-lettered (by reason below)
    wrong_type: int = 0
    wrong_frame: int = 0
    undecodable: int = 0
    outside: int = 0
    bad_attachment: int = 0
    queue_full: int = 0  # samples the bounded queue could not take (lost; logged)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class Decoder:
    """Turns one rmw_zenoh sample into detection rows, or counts and dead-letters it."""

    def __init__(
        self,
        options: Ros2Options,
        bounds: tuple[float, float, float, float],
        dead_letters: DeadLetters,
        robot: str,
        max_publishers: int = 4096,
    ) -> None:
        if options.type not in bags.SUPPORTED_TYPES and options.positions is None:
            raise ValueError(
                f"--type must be one of {', '.join(bags.SUPPORTED_TYPES)}, got {options.type!r} "
                "(another type: name its positions with --positions)"
            )
        if options.time not in ("header", "receive"):
            raise ValueError(f"--time must be 'header' or 'receive', got {options.time!r}")
        rmw.topic_segment(options.topic)
        self.options = options
        self.bounds = bounds
        self.dead_letters = dead_letters
        self.robot = robot
        self.counters = Ros2Counters()
        self.typestore = bags.typestore(options.msg_defs)
        self.extract = (
            None
            if options.positions is None
            else bags.extractor(options.type, options.positions, self.typestore.fielddefs)
        )
        self.type_segment = rmw.dds_type(options.type)
        self._last_seq: OrderedDict[bytes, int] = OrderedDict()
        self._max_publishers = max_publishers

    def handle(self, sample: Sample) -> tuple[float, list[float], list[float]] | None:
        """(t, xs, ys) of an accepted message (possibly no one), None if it was refused."""
        key, payload, attachment, received = sample
        c = self.counters
        c.samples += 1
        try:
            rows = self._decode(key, payload, attachment, received)
        except _Refused as refused:
            setattr(c, refused.counter, getattr(c, refused.counter) + 1)
            if refused.counter != "duplicates":
                c.rejected += 1
                self.dead_letters.record(payload, Rejected(refused.reason, self.robot), key)
            return None
        c.messages += 1
        n = len(rows[1])
        c.positions += n
        c.empty += n == 0
        return rows

    def _decode(
        self, key: str, payload: bytes, attachment: bytes | None, received: float
    ) -> tuple[float, list[float], list[float]]:
        """Plain Python on purpose: a message holds a handful of people, and numpy's
        per-call cost on tiny arrays would dominate (bench/bench_ros2.py)."""
        o = self.options
        got_type = key.rsplit("/", 2)[-2] if key.count("/") >= 3 else ""
        if got_type != self.type_segment:
            raise _Refused(
                "wrong_type", f"type {rmw.ros_type(got_type)} on {o.topic}, expected {o.type}"
            )
        if attachment is not None and self._duplicate(attachment):
            raise _Refused("duplicates", "")
        try:
            stamp, frame, px, py = bags.decode_cdr(payload, o.type, self.typestore, self.extract)
        except Exception as exc:  # rosbags raises several kinds on bad CDR
            raise _Refused("undecodable", f"undecodable {o.type}: {bags.reason(exc)}") from None
        xs = px if type(px) is list else [float(v) for v in px]
        ys = py if type(py) is list else [float(v) for v in py]
        frame = bags.bare(frame)
        if frame != o.frame:
            xs, ys = self._to_map(frame, xs, ys)
        t = received if o.time == "receive" else stamp
        x0, x1, y0, y1 = self.bounds
        for x, y in zip(xs, ys, strict=True):
            if not (x0 <= x <= x1 and y0 <= y <= y1):  # NaN fails too
                if not (math.isfinite(x) and math.isfinite(y)):
                    raise _Refused("undecodable", "non-finite position")
                raise _Refused(
                    "outside", f"detection at ({x:.3f}, {y:.3f}) m is outside the site bounds"
                )
        if not math.isfinite(t):
            raise _Refused("undecodable", "non-finite time")
        return t, xs, ys

    def _to_map(self, frame: str, xs: list[float], ys: list[float]) -> tuple[list, list]:
        o = self.options
        if o.transform is None:
            raise _Refused("wrong_frame", f"frame {frame!r}, expected {o.frame!r}")
        tx, ty, yaw = o.transform
        c, s = math.cos(yaw), math.sin(yaw)
        pairs = list(zip(xs, ys, strict=True))
        return [tx + c * x - s * y for x, y in pairs], [ty + s * x + c * y for x, y in pairs]

    def _duplicate(self, attachment: bytes) -> bool:
        """The same publisher's sequence number again (zenoh-level repeats)."""
        try:
            att = rmw.decode_attachment(attachment)
        except rmw.AttachmentError as exc:
            raise _Refused("bad_attachment", f"malformed rmw_zenoh attachment: {exc}") from None
        last = self._last_seq.get(att.source_gid)
        if last is not None and att.sequence_number <= last:
            return True
        self._last_seq[att.source_gid] = att.sequence_number
        self._last_seq.move_to_end(att.source_gid)
        if len(self._last_seq) > self._max_publishers:
            self._last_seq.popitem(last=False)
        return False


class _Refused(Exception):
    def __init__(self, counter: str, reason: str) -> None:
        super().__init__(reason)
        self.counter, self.reason = counter, reason


# -- rows -> the publisher's messages ---------------------------------------------------


@dataclass
class Batcher:
    """Collects rows into detection batches and the watched time into coverage reports."""

    site: str
    robot: str
    frame: str
    area: tuple[float, float, float, float]
    next_seq: int
    batch_size: int
    batch_age_s: float
    coverage_interval_s: float
    watched_from: float  # wall time the subscription started
    _t: list[float] = field(default_factory=list)  # one per row
    _x: list[float] = field(default_factory=list)
    _y: list[float] = field(default_factory=list)
    _oldest: float | None = None

    @property
    def rows(self) -> int:
        return len(self._t)

    def add(self, rows: tuple[float, list[float], list[float]], now: float) -> None:
        t, xs, ys = rows
        if xs:
            self._t.extend([t] * len(xs))
            self._x.extend(xs)
            self._y.extend(ys)
            if self._oldest is None:
                self._oldest = now

    def due(self, now: float, final: bool = False) -> Iterator[tuple[int, float, str, bytes, int]]:
        """Messages ready at wall time `now` (everything with `final`)."""
        while self.rows >= self.batch_size:
            yield self._batch(self.batch_size, now)
        aged = self._oldest is not None and now - self._oldest >= self.batch_age_s
        if self.rows and (aged or final):
            yield self._batch(self.rows, now)
        if now - self.watched_from >= self.coverage_interval_s or (
            final and now > self.watched_from
        ):
            yield self._coverage(now)

    def _batch(self, n: int, now: float) -> tuple[int, float, str, bytes, int]:
        t, x, y = (np.array(a[:n], dtype=float) for a in (self._t, self._x, self._y))
        order = np.argsort(t, kind="stable")
        seq = self._take_seq()
        msg = wire.DetectionBatch(
            site=self.site,
            robot=self.robot,
            frame=self.frame,
            seq=seq,
            t=t[order],
            x=x[order],
            y=y[order],
        )
        del self._t[:n], self._x[:n], self._y[:n]
        self._oldest = now if self._t else None
        return seq, float(t.max()), "detections", wire.encode(msg), n

    def _coverage(self, now: float) -> tuple[int, float, str, bytes, int]:
        seq = self._take_seq()
        msg = wire.CoverageReport(
            site=self.site,
            robot=self.robot,
            seq=seq,
            t0=self.watched_from,
            t1=now,
            area=self.area,
        )
        self.watched_from = now
        return seq, now, "coverage", wire.encode(msg), 0

    def _take_seq(self) -> int:
        seq, self.next_seq = self.next_seq, self.next_seq + 1
        return seq


class SampleQueue:
    """Bounded hand-over from the zenoh callback thread to the decoding loop.

    A deque (its append and popleft are atomic in CPython) rather than
    ``queue.Queue``: no lock or condition per sample, which measured about a
    quarter of the live path's cost. The callback counts what does not fit.
    """

    def __init__(self, maxsize: int) -> None:
        self.items: deque[Sample] = deque()
        self.maxsize = int(maxsize)
        self.full = 0

    def put(self, item: Sample) -> None:
        if len(self.items) >= self.maxsize:
            self.full += 1
        else:
            self.items.append(item)

    def get(self) -> Sample | None:
        try:
            return self.items.popleft()
        except IndexError:
            return None


def live_messages(
    samples: SampleQueue,
    decoder: Decoder,
    batcher: Batcher,
    stop: threading.Event,
    idle: Callable[[], None],
    poll_s: float = 0.05,
) -> Iterator[tuple[int, float, str, bytes, int]]:
    """The publisher's message stream from the bus; ends (flushing) when `stop` is set.

    Every `poll_s` it runs `idle` (the publisher's housekeeping: acks,
    retransmissions; the publisher does it only between messages) and emits
    aged batches and coverage; full batches leave at once; an empty queue
    means a 1 ms nap.
    """
    checked = time.time()
    while not stop.is_set():
        sample = samples.get()
        if sample is not None:
            rows = decoder.handle(sample)
            if rows is not None:
                batcher.add(rows, sample[3])
        now = time.time()
        if now - checked >= poll_s:
            checked = now
            idle()
            yield from batcher.due(now)
        elif batcher.rows >= batcher.batch_size:
            yield from batcher.due(now)
        elif sample is None:
            stop.wait(0.001)
    while (sample := samples.get()) is not None:  # what arrived before the stop is spooled too
        rows = decoder.handle(sample)
        if rows is not None:
            batcher.add(rows, sample[3])
    yield from batcher.due(time.time(), final=True)


# -- the bus adapter --------------------------------------------------------------------


def run(args: Any, settings: Settings, stop: threading.Event, log: Callable[[str], None]) -> int:
    """Subscribe, decode, spool and publish until `stop`; see the module docstring."""
    import zenoh

    from whyte.core.bus import open_service_session
    from whyte.ingest import publisher as pub

    site, robot, ingest = settings.site.id, settings.ingest.robot, settings.ingest
    options = options_from(args, settings.ros2)
    bounds = settings.site.bounds
    decoder = Decoder(options, bounds, DeadLetters.from_settings(ingest), robot)
    samples = SampleQueue(settings.ros2.queue)
    lost = Ros2Counters()

    def on_sample(sample: zenoh.Sample) -> None:  # only copies into the bounded queue
        try:
            att = sample.attachment
            samples.put(
                (
                    str(sample.key_expr),
                    sample.payload.to_bytes(),
                    att.to_bytes() if att is not None else None,
                    time.time(),
                )
            )
        except Exception:  # never raise into zenoh
            lost.undecodable += 1

    spool = pub.spool_from_settings(ingest, site, robot)
    try:
        first_seq, _ = spool.begin_source(f"ros2|{os.urandom(8).hex()}", time.time())
        key = f"{options.domain}/{rmw.topic_segment(options.topic)}/*/*"  # any type, any hash
        session = open_service_session(settings.bus, stop, log)
        if session is None:  # stopped while waiting for the router
            return 0
        with (
            session,
            pub.publisher_from_settings(session, settings, robot, spool, log) as publisher,
        ):
            batcher = Batcher(
                site,
                robot,
                ingest.frame,
                bounds,
                first_seq,
                ingest.batch_size,
                ingest.batch_age_s,
                ingest.coverage_interval_s,
                time.time(),
            )
            subscriber = session.declare_subscriber(key, on_sample)
            tokens = _declare_tokens(session, options, robot, decoder)
            log(f"subscribed to {key} (rmw_zenoh), spool next seq {spool.next_seq}")
            halt = threading.Event()  # the publisher stops only after the stream was flushed
            try:
                messages = live_messages(samples, decoder, batcher, stop, publisher.housekeeping)
                code = publisher.run(
                    messages, 0.0, halt, wait=True, timeout_s=settings.ros2.flush_timeout_s
                )
            finally:
                subscriber.undeclare()
                for token in tokens:
                    token.undeclare()
        c = decoder.counters
        c.queue_full, c.undecodable = samples.full, c.undecodable + lost.undecodable
        log("ros2: " + ", ".join(f"{k} {v}" for k, v in c.as_dict().items()))
        if c.queue_full:
            log(f"error: {c.queue_full} ROS messages were lost: the decode queue was full")
        return code
    finally:
        spool.close()


def _declare_tokens(session: Any, options: Ros2Options, robot: str, decoder: Decoder) -> list:
    """rmw_zenoh liveliness tokens (node + subscription) so ROS 2 graph tools see us."""
    zid = str(session.info.zid())
    node = f"whyte_ingest_{robot}"
    type_hash = decoder.typestore.hash_rihs01(options.type)
    names = [
        rmw.liveliness_token(options.domain, zid, 0, "NN", node),
        rmw.liveliness_token(
            options.domain, zid, 1, "MS", node, topic=(options.topic, options.type, type_hash)
        ),
    ]
    return [session.liveliness().declare_token(name) for name in names]


def options_from(args: Any, ros2: Ros2Settings) -> Ros2Options:
    """Flags first, then the ``[ros2]`` section of the config."""
    transform = tuple(args.tf) if args.tf else None
    return Ros2Options(
        topic=args.topic or ros2.topic,
        type=args.type or ros2.type,
        domain=int(ros2.domain if args.domain is None else args.domain),
        frame=args.frame or ros2.frame,
        transform=transform,  # type: ignore[arg-type]
        time=args.time or ros2.time,
        msg_defs=tuple(args.msg_def),
        positions=args.positions,
    )
