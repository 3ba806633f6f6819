"""Honest baselines: Hist's h and FreMEn's f chosen as whyte's structure is, on training days only.

The folds are whyte's (`trainer.select.fold_days`: the newest training days
held out in turn, each after the days before it), the held-out error is
whyte's (RMSD and Poisson deviance over the held-out day's observed bins)
and so is the rule (`trainer.select.winner`: the smallest model stands
unless a larger one lowers the held-out deviance without raising the RMSD;
near-ties keep the smaller model). With one observed training day nothing
can be validated: the defaults stand, as whyte's do. Never the test days.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from whyte.trainer.baselines import (
    CellSeries,
    Hist,
    fremen_from_spectrum,
    fremen_periods,
    fremen_spectrum,
)
from whyte.trainer.evaluation.options import EvalOptions
from whyte.trainer.evaluation.samples import Sample
from whyte.trainer.select import Score, day_name, fold_days, poisson_deviance, winner

HIST_INTERVALS = (1, 2, 3, 4, 6, 8, 12, 24)
FREMEN_COMPONENTS = (1, 2, 3, 4, 5)
DEFAULTS = {"hist": 24, "fremen": 2}  # the classes' defaults: kept when nothing is validated
NOTHING_VALIDATED = "one observed day: nothing validated, defaults kept (h = 24, f = 2)"


@dataclass(frozen=True)
class Folds:
    """How the baselines' parameters are chosen on the training data."""

    method: str  # "forward" (whyte's rolling origin) or "defaults" (no fold)
    days: tuple[float, ...]  # starts of the held-out days (Unix s), newest first
    ends: tuple[float, ...]  # their ends: a wall-clock day later (23 or 25 h across a change)

    def __len__(self) -> int:
        return len(self.days)

    def record(self) -> dict:
        """What the JSON says about the choice, in the words of whyte's selection record."""
        if not self.days:
            return {"folds": 0, "note": NOTHING_VALIDATED}
        out: dict = {"folds": len(self.days), "test_days": [day_name(d) for d in self.days]}
        if len(self.days) == 1:
            out["not_validated"] = ["1 fold"]
        return out


def folds_of(train: Sample) -> Folds:
    """whyte's folds for these training days (`trainer.select.fold_days`)."""
    days = tuple(fold_days(train.t, train.w, train.domain))
    ends = tuple(float(end) for end in train.domain.wall_clock.days_later(np.array(days)))
    return Folds("forward" if days else "defaults", days, ends)


def fold_series(series: CellSeries, folds: Folds) -> list[tuple[CellSeries, CellSeries]]:
    """(fit, held-out) training histograms of each fold, on the cells of `series`.

    Fold i fits on the bins before its day and is scored on that day's bins
    (a bin belongs to the day of its centre), so the full histogram is
    sliced instead of rebuilt. Its bins are the observed (and closed) ones.
    """
    centre = series.starts + 0.5 * series.bin_s
    return [
        (_bins(series, centre < day), _bins(series, (centre >= day) & (centre < end)))
        for day, end in zip(folds.days, folds.ends, strict=True)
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


def select_parameter(fold_series, cell_m, bin_s, options: EvalOptions, method) -> tuple[int, dict]:
    """The parameter chosen by whyte's rule on the folds, and every candidate's held-out score.

    Scores sum over the folds as whyte's do: RMSD over all held-out boxes
    and mean deviance per box. No fold: the default, with no scores.
    """
    candidates = HIST_INTERVALS if method == "hist" else FREMEN_COMPONENTS
    if not fold_series:
        return DEFAULTS[method], {}
    sq, dev = dict.fromkeys(candidates, 0.0), dict.fromkeys(candidates, 0.0)
    boxes = 0
    for a, b in fold_series:
        boxes += b.counts.size
        if a.exposure_s.size == 0 or b.exposure_s.size == 0:
            continue
        spectrum = fremen_spectrum(a, fremen_periods(), options.tz) if method == "fremen" else None
        for p in candidates:
            if method == "hist":
                model = Hist(p, cell_m, bin_s, options.tz).fit_series(a)
            else:
                model = fremen_from_spectrum(a, spectrum, p, options.tz)
            pred = model.series_counts(b)
            sq[p] += float(((pred - b.counts) ** 2).sum())
            dev[p] += poisson_deviance(pred, b.counts, np.ones_like(pred))
    n = max(boxes, 1)
    scores = {p: Score(float(np.sqrt(sq[p] / n)), dev[p] / n) for p in candidates}
    best = winner(candidates[0], list(candidates[1:]), scores)  # the smallest model stands first
    cv = {str(p): {"rmsd": s.rmsd, "deviance": s.deviance} for p, s in scores.items()}
    return int(best), cv
