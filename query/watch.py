"""The hours of day the training watched, and the fallback just outside them.

A mixture fitted on a watch of 08:00–17:00 has no kernel mass at 07:30: its
prediction there collapses to almost nothing, although the crowd of 08:00
did not appear from nowhere (on Lincoln: 5 predicted against 1,237 seen in
the hour before the training watch began). Nothing was seen there, so
nothing can be known; the defensible guess is what was seen at the watch's
edge, fading with the distance from it:

    density(x, y, t) = max(mixture(x, y, t), mixture(x, y, t_edge) · exp(−|t − t_edge| / HOLD_S))

for t outside the watched hours of day, t_edge the centre of the nearest
watched bin of the day. Inside the watch nothing changes. Answers say the
time was unobserved (query/coverage.py); this only keeps the number from
pretending to be zero. Closed hours count as watched: they were known empty.

Stored as one bit per `bin_s` of the day (the trainer's: 15 min, 12 bytes).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

DAY_S = 86_400.0
HOLD_S = 3600.0  # the fallback's e-folding time away from the watch's edge
MIN_BIN_S = 60.0  # finer day bins are refused (a snapshot field is hostile input)
WATCH_BIN_S = 900.0  # the trainer's bins of the day: 96 bits, 12 bytes


@dataclass(frozen=True, eq=False)
class DailyWatch:
    """Which `bin_s` bins of the model's day (wall clock with a `clock_tz`, else UTC) any
    training day watched: bits (n,) bool."""

    bin_s: float
    bits: np.ndarray
    offsets: np.ndarray = field(init=False, repr=False)  # s to the nearest watched bin

    def __post_init__(self) -> None:
        bin_s = float(self.bin_s)
        bits = np.array(self.bits, dtype=bool).ravel()
        n = DAY_S / bin_s if bin_s >= MIN_BIN_S else 0.0
        if not (np.isfinite(n) and n == round(n) and bits.size == n):
            raise ValueError(
                f"a daily watch needs bin_s dividing the day (>= {MIN_BIN_S} s) and one bit "
                f"per bin, got bin_s {self.bin_s!r} and {bits.size} bits"
            )
        if not bits.any():
            raise ValueError("a daily watch needs at least one watched bin")
        bits.flags.writeable = False
        offsets = _offsets(bits) * bin_s
        offsets.flags.writeable = False
        object.__setattr__(self, "bin_s", bin_s)
        object.__setattr__(self, "bits", bits)
        object.__setattr__(self, "offsets", offsets)

    @classmethod
    def from_spans(cls, spans, bin_s: float) -> DailyWatch | None:
        """The bins of the day that any span [t0, t1) overlaps; None if all or none are."""
        n = round(DAY_S / bin_s)
        bits = np.zeros(n, dtype=bool)
        for t0, t1 in np.asarray(spans, dtype=float).reshape(-1, 2):
            first, last = np.floor(t0 / bin_s), np.ceil(t1 / bin_s)
            if last - first >= n:
                return None
            bits[np.mod(np.arange(first, last), n).astype(np.int64)] = True
        return None if bits.all() or not bits.any() else cls(bin_s, bits)

    def nearest(self, t) -> tuple[np.ndarray, np.ndarray]:
        """(t_edge, weight): the nearest watched time and the fallback's weight there;
        weight 0 (and t_edge = t) where t is watched."""
        t = np.asarray(t, dtype=float)
        index = np.floor(np.mod(t, DAY_S) / self.bin_s).astype(np.int64) % self.bits.size
        shift = self.offsets[index]
        weight = np.where(shift != 0.0, np.exp(-np.abs(shift) / HOLD_S), 0.0)
        return t + shift, weight

    def to_plain(self) -> dict[str, Any]:
        return {"bin": self.bin_s, "bits": np.packbits(self.bits).tobytes()}

    @classmethod
    def from_plain(cls, value: Any) -> DailyWatch:
        """The watch `to_plain` wrote; ValueError for anything else."""
        if not isinstance(value, dict):
            raise ValueError(f"daily watch must be a map, got {type(value).__name__}")
        bin_s, raw = value.get("bin"), value.get("bits")
        if isinstance(bin_s, bool) or not isinstance(bin_s, int | float):
            raise ValueError("daily watch bin must be a number")
        if not isinstance(raw, bytes) or not 0 < len(raw) <= DAY_S / MIN_BIN_S / 8 + 1:
            raise ValueError("daily watch bits must be bytes, one bit per bin of the day")
        if not (np.isfinite(bin_s) and bin_s >= MIN_BIN_S):
            raise ValueError(f"daily watch bin must be >= {MIN_BIN_S} s, got {bin_s!r}")
        n = round(DAY_S / bin_s)
        bits = np.unpackbits(np.frombuffer(raw, dtype=np.uint8))
        if bits.size < n or bits[n:].any():
            raise ValueError(f"daily watch bits must hold exactly {n} bins")
        return cls(float(bin_s), bits[:n].astype(bool))


def _offsets(bits: np.ndarray) -> np.ndarray:
    """Signed bins from each bin to the nearest watched one, round the day (0 if watched)."""
    n = bits.size
    watched = np.flatnonzero(bits)
    steps = (watched[None, :] - np.arange(n)[:, None] + n // 2) % n - n // 2  # in (−n/2, n/2]
    return steps[np.arange(n), np.argmin(np.abs(steps), axis=1)].astype(float)
