"""The counts' over-dispersion: how much wider than Poisson the answers' intervals must be.

People walk in groups and a tracker reports one person many times, and the
model's rhythm is never exact: a later day's counts spread well beyond a
Poisson count of the predicted mean (30-85 % of the busy Lincoln bins fell
inside the 90 % Poisson interval). The answers' intervals are therefore
negative binomial, variance mu + alpha mu², with alpha measured where the
model is tested as a forecast: on the held-out days of the structure
selection (select.py), from the winner's predictions there and the raw
detections counted in the same bins (one training day: select.py,
`shifted_day_dispersion`).

A dispersion is the smallest that puts `level` of the busy bins
(expected >= 1, where an interval says more than "0 or 1") inside their
interval. Large boxes need more than small ones (the rhythm errs over whole
hours and stretches of floor at once: on Lincoln, 0.5 m x 10 min bins of a
later day needed 0-0.4, 1 m x 60 min ones 0.8-1.3), so it is measured at
each of `SCALES`, the model's bins merged in space and time, and recorded
as a table by box volume (query/dispersion.py) that each answer
interpolates for its own box. The single value of before (the average of
the model's bins and bins of twice the side and duration) is still
recorded: a build that predates tables answers with it. The interval is as
wide as the held-out days say it must be, and no wider. Nothing is recorded
when the held-out days have no busy bin: the answers stay Poisson.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from whyte.query.dispersion import MAX_DISPERSION, DispersionTable
from whyte.query.questions import DEFAULT_LEVEL, count_intervals

BUSY = 1.0  # expected count from which a bin's interval is judged
LEAST = 1e-3  # dispersions below count as none (the Poisson interval is as good)
STEPS = 8  # bisection steps in log dispersion from a factor of 4: within 0.5 %
COARSER = 2  # the single value's second scale: twice the cell side and the bin duration
# (space, time) merges of the model's bins the table is measured at: with 0.5 m x 30 min
# bins, 0.5 m x 30 / 60 min, 1 m x 30 / 60 min, 1.5 m x 90 min and 2 m x 2 h
SCALES = ((1, 1), (1, 2), (2, 1), (2, 2), (3, 3), (4, 4))
MIN_BUSY = 50  # busy boxes a scale needs: a 5 % tail of fewer is a count of one or two
MAX_BOXES = 2000  # busy boxes a share is measured on (to about 0.7 %): the pmf sums cost

__all__ = [
    "calibrated_dispersion",
    "coverage",
    "dispersion_table",
    "measured_dispersion",
    "raw_counts",
]


def raw_counts(data: Any, cell_m: float, bin_s: float) -> np.ndarray:
    """The detections' weight in each of `data`'s observed bins and cells, (K, nx, ny).

    `data` is a prepared sample (trainer.fit.prepare: its ``t, x, y, w``,
    bin centres ``tc`` and cell centres ``xc, yc``); no disc expansion: a
    user counts detections, not discs."""
    nk, nx, ny = data.tc.size, data.xc.size, data.yc.size
    bin_id = np.floor(data.tc / bin_s).astype(np.int64)
    k = np.searchsorted(bin_id, np.floor(data.t / bin_s).astype(np.int64))
    i = np.floor((data.x - data.xc[0]) / cell_m + 0.5).astype(np.int64)
    j = np.floor((data.y - data.yc[0]) / cell_m + 0.5).astype(np.int64)
    ok = (k < nk) & (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    ok &= bin_id[np.minimum(k, nk - 1)] == np.floor(data.t / bin_s)
    flat = (k[ok] * nx + i[ok]) * ny + j[ok]
    return np.bincount(flat, weights=data.w[ok], minlength=nk * nx * ny).reshape(nk, nx, ny)


def calibrated_dispersion(
    held_out: Sequence[tuple[np.ndarray, np.ndarray]], level: float = DEFAULT_LEVEL
) -> float | None:
    """The least dispersion putting `level` of the busy bins inside their interval (the
    mean share over both scales), over every (predicted, observed) pair of (K, nx, ny)
    arrays; None: no busy bin."""
    scales = [_busy(held_out, (1, 1)), _busy(held_out, (COARSER, COARSER))]
    shares = [_share_of(mu, n, level) for mu, n in scales if mu.size]
    if not shares:
        return None
    return _least(lambda alpha: float(np.mean([share(alpha) for share in shares])), level)


def dispersion_table(
    held_out: Sequence[tuple[np.ndarray, np.ndarray]],
    cell_m: float,
    bin_s: float,
    level: float = DEFAULT_LEVEL,
) -> DispersionTable | None:
    """The least dispersion of each box scale in `SCALES` (the held-out bins of `cell_m`
    x `bin_s` merged), by box volume; scales with fewer than `MIN_BUSY` busy boxes are
    left out (too few to measure a tail share on). None: no scale has enough."""
    rows = []
    for space, time in SCALES:
        mu, n = _busy(held_out, (time, space))
        if mu.size >= MIN_BUSY:
            volume = (space * cell_m) ** 2 * time * bin_s
            rows.append((volume, _least(_share_of(mu, n, level), level)))
    if not rows:
        return None
    volumes, alphas = zip(*sorted(rows), strict=True)
    return DispersionTable(np.array(volumes), np.array(alphas))


def measured_dispersion(
    held_out: Sequence[tuple[np.ndarray, np.ndarray]], cell_m: float, bin_s: float
) -> dict[str, Any]:
    """The snapshot metadata of the answers' intervals: ``dispersion`` (one value, what
    a build without tables answers with) and ``dispersion_table`` (by box volume), each
    absent when the held-out days could not measure it."""
    meta: dict[str, Any] = {}
    alpha = calibrated_dispersion(held_out)
    if alpha is not None:
        meta["dispersion"] = alpha
    table = dispersion_table(held_out, cell_m, bin_s)
    if table is not None:
        meta["dispersion_table"] = table.to_plain()
    return meta


def _least(share: Callable[[float], float], level: float) -> float:
    """The least dispersion whose `share` of busy bins inside reaches `level` (share grows
    with the dispersion): bracketed within a factor of 4 from 1, then bisected `STEPS`
    times in log dispersion; 0 if Poisson is enough, `MAX_DISPERSION` at most."""

    def enough(alpha: float) -> bool:
        return share(alpha) >= level

    if enough(0.0):
        return 0.0
    lo, hi = 0.25, 1.0
    if enough(hi):
        while lo > LEAST and enough(lo):
            lo, hi = lo / 4.0, lo
    else:
        lo = hi
        while not enough(hi):
            if hi >= MAX_DISPERSION:
                return MAX_DISPERSION
            lo, hi = hi, min(MAX_DISPERSION, 4.0 * hi)
    for _ in range(STEPS):
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if enough(mid) else (mid, hi)
    return float(f"{hi:.3g}")


def _share_of(expected: np.ndarray, observed: np.ndarray, level: float) -> Callable[[float], float]:
    """``coverage`` of these counts as a function of the dispersion, on every k-th count
    when there are more than `MAX_BOXES` (deterministic), and computed on those outside
    their Poisson interval only: the others are inside at any dispersion (a negative
    binomial interval holds the Poisson one), and they are most of them."""
    step = -(-expected.size // MAX_BOXES)
    expected, observed = expected[::step], observed[::step]
    low, high = count_intervals(expected, level)
    outside = (observed < low) | (observed > high)
    mu, n = expected[outside], observed[outside]
    always = expected.size - mu.size

    def share(dispersion: float) -> float:
        if dispersion == 0 or not mu.size:
            return always / expected.size
        low, high = count_intervals(mu, level, dispersion)
        return (always + int(np.sum((n >= low) & (n <= high)))) / expected.size

    return share


def coverage(expected: np.ndarray, observed: np.ndarray, dispersion: float, level: float) -> float:
    """The share of counts inside their central interval at this dispersion."""
    low, high = count_intervals(expected, level, dispersion)
    return float(np.mean((observed >= low) & (observed <= high)))


def _busy(held_out, factors: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Predicted and observed counts of the busy bins, the bins merged (time, space)
    `factors` at a time (time bins of the held-out day in order: its watch is contiguous)."""
    mus, counts = [], []
    for pred, obs in held_out:
        mu, n = _merged(pred, factors), _merged(obs, factors)
        busy = mu >= BUSY
        mus.append(mu[busy])
        counts.append(np.round(n[busy]))
    return np.concatenate(mus), np.concatenate(counts)


def _merged(a: np.ndarray, factors: tuple[int, int]) -> np.ndarray:
    """Sums over blocks of (time, space, space) `factors` (the last block may be partial)."""
    time, space = factors
    blocks = (time, space, space)
    padded = np.pad(a, [(0, -size % b) for size, b in zip(a.shape, blocks, strict=True)])
    shape = [n for size, b in zip(padded.shape, blocks, strict=True) for n in (size // b, b)]
    return padded.reshape(shape).sum(axis=(1, 3, 5))
