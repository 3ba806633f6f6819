"""Validation of incoming messages: what ingest accepts, and why it refuses the rest.

`validate` is pure (bytes, site, limits, clock value in; a message or
`Rejected` out). What is refused is kept in the dead-letter file
(`formats.dead_letters`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from whyte.core.errors import Rejected, WireError
from whyte.core.keys import check_segment
from whyte.core.settings import Settings
from whyte.formats.wire import DEFAULT_MAX_BYTES, Ack, CoverageReport, DetectionBatch, decode

__all__ = [
    "EARLIEST_T",
    "MAX_COORD_M",
    "MAX_EXTENT_S",
    "Limits",
    "Rejected",
    "extent_problem",
    "plausible_rows",
    "plausible_window",
    "validate",
]

# -- the one rule for plausible detections, wherever they enter (ingest, the store's
# re-validation, import, fit, evaluate, text and bag readers) --------------------------------
EARLIEST_T = 946_684_800.0  # 2000-01-01 00:00 UTC: nothing of this system recorded earlier
MAX_COORD_M = 100_000.0  # no site is 100 km from its map origin
MAX_EXTENT_S = 400 * 86_400.0  # the most one robot's file can span (ingest.max_past_s too)


def plausible_window(now: float, max_future_s: float) -> tuple[float, float]:
    """Detection times a robot could have recorded: from 2000-01-01 to `max_future_s` ahead."""
    return EARLIEST_T, now + max_future_s


def plausible_rows(
    t: np.ndarray, x: np.ndarray, y: np.ndarray, window: tuple[float, float]
) -> np.ndarray:
    """True where a detection's time is in `window` and its place within `MAX_COORD_M`
    of the origin (NaN is neither)."""
    lo, hi = window
    return (t >= lo) & (t <= hi) & (np.abs(x) <= MAX_COORD_M) & (np.abs(y) <= MAX_COORD_M)


def extent_problem(first: float, last: float) -> str | None:
    """Why detections and watched spans from `first` to `last` cannot come from one robot's
    recording (more days than `MAX_EXTENT_S`: a shard would be made for each), or None."""
    if last - first <= MAX_EXTENT_S:
        return None
    return (
        f"its times span {(last - first) / 86_400:.0f} days, more than the "
        f"{MAX_EXTENT_S / 86_400:.0f} days one robot's recording can"
    )


@dataclass(frozen=True)
class Limits:
    """What ingest accepts. `bounds` = (xmin, xmax, ymin, ymax) of the site, metres."""

    bounds: tuple[float, float, float, float]
    max_future_s: float = 3600.0
    max_past_s: float = 400 * 86_400.0
    max_batch: int = 100_000
    max_bytes: int = 4 * 1024 * 1024
    max_span_s: float = 86_400.0

    @classmethod
    def from_settings(cls, settings: Settings) -> Limits:
        """Limits from resolved settings (`site.bounds`, `ingest.*`)."""
        ingest = settings.ingest
        return cls(
            bounds=settings.site.bounds,
            max_future_s=ingest.max_future_s,
            max_past_s=ingest.max_past_s,
            max_batch=ingest.max_batch,
            max_bytes=min(ingest.max_bytes, DEFAULT_MAX_BYTES),
            max_span_s=ingest.max_span_s,
        )


def validate(
    data: bytes, site: str, limits: Limits, now: float, robot: str | None = None
) -> DetectionBatch | CoverageReport:
    """Decode and check one message; raises `Rejected` (only) naming robot and seq.

    `robot`, if given, is the robot named by the key expression the message
    arrived on; the payload must name the same robot (no spoofing).
    """
    try:
        msg = decode(data, max_bytes=limits.max_bytes)
    except WireError as exc:
        raise Rejected(exc.reason, exc.robot or robot, exc.seq) from None
    if isinstance(msg, Ack):
        raise Rejected("an ack is not data", msg.robot, None)
    _check_identity(msg, site, robot)
    if isinstance(msg, DetectionBatch):
        _check_detections(msg, limits, now)
    else:
        _check_coverage(msg, limits, now)
    return msg


def _check_identity(msg: DetectionBatch | CoverageReport, site: str, robot: str | None) -> None:
    if msg.site != site:
        raise Rejected(f"site {msg.site[:40]!r} is not this site {site!r}", msg.robot, msg.seq)
    try:
        check_segment(msg.robot, "robot")
    except ValueError as exc:
        raise Rejected(str(exc)[:120], None, msg.seq) from None
    if robot is not None and msg.robot != robot:
        raise Rejected(
            f"payload robot {msg.robot!r} differs from key robot {robot!r}", msg.robot, msg.seq
        )


def _fail(msg: DetectionBatch | CoverageReport, reason: str) -> Rejected:
    return Rejected(reason, msg.robot, msg.seq)


def _check_detections(msg: DetectionBatch, limits: Limits, now: float) -> None:
    n = len(msg)
    if n > limits.max_batch:
        raise _fail(msg, f"batch of {n} detections exceeds the limit of {limits.max_batch}")
    if n == 0:
        return
    # Fast path: min/max propagate NaN, so six reductions check finiteness and bounds.
    t_lo, t_hi = float(msg.t.min()), float(msg.t.max())
    x_lo, x_hi = float(msg.x.min()), float(msg.x.max())
    y_lo, y_hi = float(msg.y.min()), float(msg.y.max())
    xmin, xmax, ymin, ymax = limits.bounds
    if not (
        xmin <= x_lo
        and x_hi <= xmax
        and ymin <= y_lo
        and y_hi <= ymax
        and np.isfinite(t_lo)
        and np.isfinite(t_hi)
    ):
        _explain_detections(msg, limits)
    if msg.confidence is not None:
        c_lo, c_hi = float(msg.confidence.min()), float(msg.confidence.max())
        if not (c_lo >= 0.0 and c_hi <= 1.0):
            raise _fail(msg, "confidence is not a number in [0, 1]")
    _check_times(msg, t_lo, t_hi, limits, now)


def _explain_detections(msg: DetectionBatch, limits: Limits) -> None:
    """Name the first bad value of a batch that failed the fast check."""
    for name in ("t", "x", "y"):
        column = getattr(msg, name)
        bad = ~np.isfinite(column)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise _fail(msg, f"{name}[{i}] is not finite ({column[i]})")
    xmin, xmax, ymin, ymax = limits.bounds
    outside = (msg.x < xmin) | (msg.x > xmax) | (msg.y < ymin) | (msg.y > ymax)
    i = int(np.flatnonzero(outside)[0])
    raise _fail(
        msg,
        f"detection {i} at ({msg.x[i]:.3f}, {msg.y[i]:.3f}) m is outside "
        f"the site bounds {list(limits.bounds)}",
    )


def _check_coverage(msg: CoverageReport, limits: Limits, now: float) -> None:
    values = (msg.t0, msg.t1, *msg.area)
    if not np.isfinite(values).all():
        raise _fail(msg, "coverage has a non-finite time or area")
    if not msg.t0 < msg.t1:
        raise _fail(msg, f"coverage t0 {msg.t0} is not before t1 {msg.t1}")
    if msg.t1 - msg.t0 > limits.max_span_s:
        raise _fail(msg, f"coverage span {msg.t1 - msg.t0:.0f} s exceeds {limits.max_span_s:.0f} s")
    xmin, xmax, ymin, ymax = msg.area
    if not (xmin < xmax and ymin < ymax):
        raise _fail(msg, f"coverage area {list(msg.area)} is empty or inverted")
    bx0, bx1, by0, by1 = limits.bounds
    if xmax < bx0 or xmin > bx1 or ymax < by0 or ymin > by1:
        raise _fail(msg, f"coverage area {list(msg.area)} does not meet the site bounds")
    _check_times(msg, msg.t0, msg.t1, limits, now)


def _check_times(
    msg: DetectionBatch | CoverageReport, first: float, last: float, limits: Limits, now: float
) -> None:
    if last > now + limits.max_future_s:
        raise _fail(
            msg,
            f"time {last:.3f} is {last - now:.0f} s in the future "
            f"(limit {limits.max_future_s:.0f} s)",
        )
    if first < EARLIEST_T:
        raise _fail(msg, f"time {first:.3f} is before 2000-01-01 (not a plausible detection time)")
    if first < now - limits.max_past_s:
        raise _fail(
            msg,
            f"time {first:.3f} is {now - first:.0f} s in the past "
            f"(limit {limits.max_past_s:.0f} s)",
        )
