"""The counts' over-dispersion: how much wider than Poisson the answers' intervals must be.

People walk in groups and a tracker reports one person many times, and the
model's rhythm is never exact: a later day's counts spread well beyond a
Poisson count of the predicted mean (30-85 % of the busy Lincoln bins fell
inside the 90 % Poisson interval). The answers' intervals are therefore
negative binomial, variance mu + alpha mu², with one dispersion alpha per
model, measured where the model is tested as a forecast: on the held-out days
of the structure selection (select.py), from the winner's predictions there
and the raw detections counted in the same bins.

The dispersion is the smallest that puts `level` of the busy bins
(expected >= 1, where an interval says more than "0 or 1") inside their
interval, on average over the model's bins and bins of twice the side and
twice the duration (an answer may ask about either; small bins need less
dispersion than large ones, so one value is a compromise: the average keeps
both near the level rather than the large ones at it and the small ones
far above). The interval is as wide as the held-out days say it must be,
and no wider. None when the held-out days have no busy bin: nothing
measured, the answers stay Poisson.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from whyte.query.questions import DEFAULT_LEVEL, MAX_DISPERSION, count_intervals

BUSY = 1.0  # expected count from which a bin's interval is judged
LEAST = 1e-3  # dispersions below count as none (the Poisson interval is as good)
STEPS = 14  # bisection steps in log dispersion: about 3 significant digits
COARSER = 2  # the second scale: twice the cell side and the bin duration

__all__ = ["calibrated_dispersion", "coverage", "raw_counts"]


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
    scales = [_busy(held_out, 1), _busy(held_out, COARSER)]
    scales = [(mu, n) for mu, n in scales if mu.size]
    if not scales:
        return None

    def enough(alpha: float) -> bool:
        return np.mean([coverage(mu, n, alpha, level) for mu, n in scales]) >= level

    if enough(0.0):
        return 0.0
    lo, hi = LEAST, 1.0
    while not enough(hi):
        if hi >= MAX_DISPERSION:
            return MAX_DISPERSION
        lo, hi = hi, min(MAX_DISPERSION, 4.0 * hi)
    for _ in range(STEPS):
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if enough(mid) else (mid, hi)
    return float(f"{hi:.3g}")


def coverage(expected: np.ndarray, observed: np.ndarray, dispersion: float, level: float) -> float:
    """The share of counts inside their central interval at this dispersion."""
    low, high = count_intervals(expected, level, dispersion)
    return float(np.mean((observed >= low) & (observed <= high)))


def _busy(held_out, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Predicted and observed counts of the busy bins, the bins merged `factor` at a time
    along each axis (time bins of the held-out day in order: its watch is contiguous)."""
    mus, counts = [], []
    for pred, obs in held_out:
        mu, n = _merged(pred, factor), _merged(obs, factor)
        busy = mu >= BUSY
        mus.append(mu[busy])
        counts.append(np.round(n[busy]))
    return np.concatenate(mus), np.concatenate(counts)


def _merged(a: np.ndarray, factor: int) -> np.ndarray:
    """Sums over blocks of `factor` along each axis (the last block may be partial)."""
    pad = [(0, -size % factor) for size in a.shape]
    padded = np.pad(a, pad)
    shape = [n for size in padded.shape for n in (size // factor, factor)]
    return padded.reshape(shape).sum(axis=(1, 3, 5))
