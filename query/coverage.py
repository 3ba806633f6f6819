"""Which hours of the week a model saw: a week of bins as two bitmaps (numpy and zoneinfo only).

A model trained on a robot that arrives at 10:53 and leaves at 18:20 knows
nothing of 08:00; its prediction there is an extrapolation, usually near zero,
which reads as "quiet". ``WeekCoverage`` records, per bin of a local week
(Monday 00:00 in the site's zone), whether training data covered it
(``observed``) and whether the site declares it closed (``closed``: known
empty, e.g. nights). Everything else is *unobserved*.

A model whose periods all divide a day predicts the same hour alike on every
day; for it, an hour observed on any day counts for every day
(``folded_to_days``, applied by ``whyte.query.questions.coverage_of``).

The snapshot stores the bitmaps packed (672 bins of 15 min: 84 bytes each);
``fractions`` tells, for any intervals, which share of them falls in each kind
of hour. Intervals are laid on the week in local time at their start (an
interval across a DST change is off by the hour for its part after it).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import tzinfo
from typing import Any

import numpy as np

from whyte.core.local_days import WallClock
from whyte.core.timeparse import site_zone

WEEK_S = 7 * 86_400.0
DEFAULT_BIN_S = 900.0
MIN_SHARE = 0.5  # a bin counts as observed when at least half of it was watched

__all__ = ["Exposure", "WeekCoverage"]


@dataclass(frozen=True)
class Exposure:
    """Shares of a question's time in observed, closed and never-observed hours (sum 1)."""

    observed: float
    closed: float
    unobserved: float

    @property
    def any_unobserved(self) -> bool:
        return self.unobserved > 1e-9

    def as_dict(self) -> dict[str, float]:
        return {"observed": self.observed, "closed": self.closed, "unobserved": self.unobserved}


@dataclass(frozen=True, eq=False)
class WeekCoverage:
    """Observed and closed bins of a local week in zone `tz`."""

    tz: str
    bin_s: float
    observed: np.ndarray  # bool (n_bins,)
    closed: np.ndarray  # bool (n_bins,)

    def __post_init__(self) -> None:
        n = WEEK_S / self.bin_s if self.bin_s > 0 else 0.0
        if not (n >= 1 and abs(n - round(n)) < 1e-9):
            raise ValueError(f"week bin must divide a week, got {self.bin_s!r} s")
        for name in ("observed", "closed"):
            bits = np.asarray(getattr(self, name), dtype=bool).ravel()
            if bits.size != round(n):
                raise ValueError(f"{name} bitmap has {bits.size} bins, expected {round(n)}")
            bits.flags.writeable = False
            object.__setattr__(self, name, bits)
        _zone(self.tz)

    @property
    def n_bins(self) -> int:
        return int(self.observed.size)

    # -- construction ---------------------------------------------------------
    @classmethod
    def from_spans(
        cls,
        observed_spans: Any,
        tz: str,
        closed_spans: Any = (),
        bin_s: float = DEFAULT_BIN_S,
    ) -> WeekCoverage:
        """Bins of the week watched (at least half) by any of `observed_spans` [(t0, t1), …]."""
        n = round(WEEK_S / bin_s)
        observed = _shares(observed_spans, tz, bin_s, n) >= MIN_SHARE
        closed = (_shares(closed_spans, tz, bin_s, n) >= MIN_SHARE) & ~observed
        return cls(str(tz), float(bin_s), observed, closed)

    @classmethod
    def from_plain(cls, value: Any) -> WeekCoverage:
        """From the snapshot's plain form (``to_plain``); raises ValueError if malformed."""
        if not isinstance(value, dict):
            raise ValueError("week coverage must be a map")
        bin_s = float(value["bin_s"])
        n = round(WEEK_S / bin_s) if bin_s > 0 else 0
        bits = []
        for name in ("observed", "closed"):
            raw = value[name]
            if not isinstance(raw, bytes) or len(raw) != (n + 7) // 8:
                raise ValueError(f"week coverage {name!r} must be {(n + 7) // 8} bytes")
            bits.append(np.unpackbits(np.frombuffer(raw, dtype=np.uint8))[:n].astype(bool))
        return cls(str(value["tz"]), bin_s, bits[0], bits[1])

    def folded_to_days(self) -> WeekCoverage:
        """Every day as observed (closed) as any day was at that hour.

        For a model whose periods all divide a day: it predicts the same at
        12:00 on every day, so an hour observed on one day is observed for all.
        """
        per_day = self.n_bins // 7
        days = self.observed.reshape(7, per_day).any(axis=0)
        shut = self.closed.reshape(7, per_day).any(axis=0) & ~days
        return WeekCoverage(self.tz, self.bin_s, np.tile(days, 7), np.tile(shut, 7))

    def to_plain(self) -> dict[str, Any]:
        return {
            "tz": self.tz,
            "bin_s": self.bin_s,
            "observed": np.packbits(self.observed).tobytes(),
            "closed": np.packbits(self.closed).tobytes(),
        }

    # -- questions ------------------------------------------------------------
    def fractions(self, t0: Any, t1: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Shares (observed, closed, unobserved) of each interval [t0, t1); broadcasts."""
        a, b = np.broadcast_arrays(np.asarray(t0, dtype=float), np.asarray(t1, dtype=float))
        length = np.maximum(b - a, 0.0)
        start = _week_time(a, self.tz)
        seen = _seconds(self.observed, self.bin_s, start, start + length)
        shut = _seconds(self.closed, self.bin_s, start, start + length)
        safe = np.where(length > 0, length, 1.0)
        seen = np.where(length > 0, seen / safe, self._at(start, self.observed))
        shut = np.where(length > 0, shut / safe, self._at(start, self.closed))
        seen, shut = np.clip(seen, 0.0, 1.0), np.clip(shut, 0.0, 1.0)
        return seen, shut, np.clip(1.0 - seen - shut, 0.0, 1.0)

    def exposure(self, t0: float, t1: float) -> Exposure:
        seen, shut, never = self.fractions(t0, t1)
        return Exposure(float(seen), float(shut), float(never))

    def hours(self) -> dict[str, float]:
        """Hours per week observed, closed and never observed."""
        h = self.bin_s / 3600.0
        seen, shut = float(self.observed.sum() * h), float(self.closed.sum() * h)
        return {"observed": seen, "closed": shut, "unobserved": 168.0 - seen - shut}

    def _at(self, week_t: np.ndarray, bits: np.ndarray) -> np.ndarray:
        index = np.floor(np.mod(week_t, WEEK_S) / self.bin_s).astype(int) % self.n_bins
        return bits[index].astype(float)


def _zone(tz: str) -> tzinfo:
    return site_zone(str(tz))


def _week_time(t: np.ndarray, tz: str) -> np.ndarray:
    """Seconds since local Monday 00:00 (unbounded: add the UTC offset, shift to Monday)."""
    local = WallClock(str(tz)).local(t)
    return local - 4 * 86_400.0  # the Unix epoch was a Thursday: Monday is 4 days before


def _seconds(bits: np.ndarray, bin_s: float, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Seconds of [a, b) (week time, may exceed a week) in the set bins."""
    cumulative = np.concatenate([[0.0], np.cumsum(bits.astype(float) * bin_s)])
    per_week = cumulative[-1]
    edges = bin_s * np.arange(bits.size + 1)

    def upto(s: np.ndarray) -> np.ndarray:
        weeks = np.floor(s / WEEK_S)
        return weeks * per_week + np.interp(s - weeks * WEEK_S, edges, cumulative)

    return upto(b) - upto(a)


def _shares(spans: Any, tz: str, bin_s: float, n: int) -> np.ndarray:
    """Per week bin, the largest share of it covered on any single week."""
    rows = np.asarray(spans if len(spans) else np.empty((0, 2)), dtype=float).reshape(-1, 2)
    best = np.zeros(n)
    if rows.size == 0:
        return best
    # sample every spanned bin: bin starts of each week touched, in local week time
    start, end = float(rows[:, 0].min()), float(rows[:, 1].max())
    first = np.floor(start / bin_s) * bin_s
    starts = np.arange(first, end, bin_s)
    ends = starts + bin_s
    covered = _covered(rows, starts, ends)
    index = np.floor(np.mod(_week_time(starts + bin_s / 2, tz), WEEK_S) / bin_s).astype(int) % n
    np.maximum.at(best, index, covered / bin_s)
    return best


def _covered(rows: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Seconds of each [starts, ends) covered by the union of `rows`."""
    order = np.argsort(rows[:, 0])
    merged: list[list[float]] = []
    for lo, hi in rows[order]:
        if merged and lo <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append([lo, hi])
    spans = np.array(merged)
    lo = np.maximum(starts[:, None], spans[None, :, 0])
    hi = np.minimum(ends[:, None], spans[None, :, 1])
    return np.sum(np.clip(hi - lo, 0.0, None), axis=1)
