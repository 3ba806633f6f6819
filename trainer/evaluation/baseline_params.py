"""Honest baselines: Hist's h and FreMEn's f chosen on the training days only.

Leave one day out with two or more days, Poisson thinning with one: never
on the test days.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from whyte.trainer.baselines import (
    CellSeries,
    Hist,
    cell_series,
    fremen_from_spectrum,
    fremen_periods,
    fremen_spectrum,
)
from whyte.trainer.evaluation.local_days import counted_days, day_starts
from whyte.trainer.evaluation.options import EvalOptions
from whyte.trainer.evaluation.samples import Points, Sample, subset

HIST_INTERVALS = (1, 2, 3, 4, 6, 8, 12, 24)


FREMEN_COMPONENTS = (1, 2, 3, 4, 5)


@dataclass(frozen=True)
class Folds:
    """How the baselines' parameters are chosen on the training data."""

    method: str  # "leave-one-day-out" or "poisson-thinning"
    days: np.ndarray  # local midnights of the days held out in turn (leave one day out)
    halves: list[tuple[Points, Points]]  # (fit, held-out) points (Poisson thinning)

    def __len__(self) -> int:
        return int(self.days.size) if self.method == "leave-one-day-out" else len(self.halves)


def folds_of(train: Sample, options: EvalOptions) -> Folds:
    """Training-only folds for the baselines' parameters.

    Two or more days with counted (observed or closed) time: leave one day
    out. One day: Poisson thinning (each detection to one of two halves at
    random; each half is a Poisson process at half the rate, so a model
    fitted on one half predicts the other), both ways round.
    """
    counted = train.domain.counted
    days = counted_days(counted, options.tz)
    if days.size >= 2:
        return Folds("leave-one-day-out", days, [])
    rng = np.random.default_rng(options.seed)
    half = rng.random(len(train)) < 0.5
    a = subset(train, half, counted, options.disc_m)
    b = subset(train, ~half, counted, options.disc_m)
    return Folds("poisson-thinning", np.empty(0), [(a, b), (b, a)])


def fold_series(series: CellSeries, folds: Folds, tz: str) -> list[tuple[CellSeries, CellSeries]]:
    """(fit, held-out) training histograms of each fold, on the cells of `series`.

    Leaving a day out only drops that day's bins (a bin belongs to the day of
    its centre), so the full histogram is sliced instead of rebuilt.
    """
    if folds.method == "leave-one-day-out":
        day = day_starts(series.starts + 0.5 * series.bin_s, tz)
        return [(_bins(series, day != d), _bins(series, day == d)) for d in folds.days]
    return [
        tuple(
            cell_series(p.t, p.x, p.y, p.w, p.spans, series.cell_m, series.bin_s, cells=series.keys)
            for p in pair
        )
        for pair in folds.halves
    ]


def _bins(series: CellSeries, keep: np.ndarray) -> CellSeries:
    return CellSeries(
        series.cell_m,
        series.bin_s,
        series.ix,
        series.iy,
        series.starts[keep],
        series.exposure_s[keep],
        series.counts[:, keep],
    )


def select_parameter(fold_series, cell_m, bin_s, options, method) -> tuple[int, dict]:
    """The parameter with the lowest held-out RMSD summed over the folds."""
    candidates = HIST_INTERVALS if method == "hist" else FREMEN_COMPONENTS
    sse = dict.fromkeys(candidates, 0.0)
    boxes = 0
    for a, b in fold_series:
        boxes += b.counts.size
        if a.exposure_s.size == 0 or b.exposure_s.size == 0:
            continue
        spectrum = fremen_spectrum(a, fremen_periods()) if method == "fremen" else None
        for p in candidates:
            if method == "hist":
                model = Hist(p, cell_m, bin_s, options.tz).fit_series(a)
            else:
                model = fremen_from_spectrum(a, spectrum, p, options.tz)
            sse[p] += float(((model.series_counts(b) - b.counts) ** 2).sum())
    cv = {str(p): float(np.sqrt(v / max(boxes, 1))) for p, v in sse.items()}
    best = min(candidates, key=lambda p: (sse[p], p))  # ties: the smaller model
    return int(best), cv
