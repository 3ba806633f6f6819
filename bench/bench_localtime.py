"""A simulated site in Europe/London replayed across the last Sunday of October 2017.

    python bench/bench_localtime.py [--per-day 8000] [--seed 2]

The simulator keeps the site's wall clock (its rhythms are in local hours);
the clocks go back on Sunday 29 October. Three fortnights are fitted, each
on the site's wall clock (the model's `clock_tz`) and, for comparison, on UTC
seconds (the model before format 3), and each is asked about the five
weekdays after it:

- before: trained 9-22 Oct (BST), asked about 23-27 Oct (BST);
- after: trained 16-29 Oct (BST), asked about 30 Oct-3 Nov (GMT);
- across: trained 23 Oct-5 Nov (the change inside), asked about 6-10 Nov.

Printed per case: the periods found and the error of the predicted counts
against the simulator's truth over the watched hours (09:00-18:00), as the
relative RMSD (RMSD / mean truth) of site-wide hourly counts and of hourly
counts per 1 m cell.
"""

from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from whyte.core.local_days import WallClock
from whyte.ingest.sim import BOUNDS, Simulator
from whyte.trainer.domain import Domain
from whyte.trainer.fit import FitOptions, fit

TZ = "Europe/London"
CASES = {  # name: (first training day, first asked day), local midnights
    "before": ("2017-10-09", "2017-10-23"),
    "after": ("2017-10-16", "2017-10-30"),
    "across": ("2017-10-23", "2017-11-06"),
}
CELL_M = 1.0


def midnight(day: str) -> float:
    return datetime.fromisoformat(day).replace(tzinfo=ZoneInfo(TZ)).timestamp()


def watched_hours(sim: Simulator, start: float) -> np.ndarray:
    """[t0, t1) of each watched hour of the five weekdays from `start`."""
    spans = sim.watched_spans(start, 5, (9.0, 18.0), True)
    return np.array([(t, t + 3600.0) for t0, t1 in spans for t in np.arange(t0, t1, 3600.0)])


def truth_counts(sim: Simulator, hours: np.ndarray, xe: np.ndarray, ye: np.ndarray):
    """The simulator's expected counts per hour and cell (midpoint rule, 5 min x 0.25 m)."""
    sub = 0.25
    xs = np.arange(xe[0] + sub / 2, xe[-1], sub)
    ys = np.arange(ye[0] + sub / 2, ye[-1], sub)
    out = np.zeros((hours.shape[0], xe.size - 1, ye.size - 1))
    ix = np.searchsorted(xe, xs) - 1
    iy = np.searchsorted(ye, ys) - 1
    for k, (t0, _) in enumerate(hours):
        times = t0 + 150.0 + 300.0 * np.arange(12)
        rate = sim.intensity(xs[None, :, None], ys[None, None, :], times[:, None, None])
        per_point = rate.mean(axis=0) * sub * sub  # per hour
        np.add.at(out[k], (ix[:, None], iy[None, :]), per_point)
    return out


def relative_rmsd(pred: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean((pred - truth) ** 2)) / np.mean(truth))


def run_case(det, spans, first: str, tz: str, truth, hours) -> dict:
    t0 = midnight(first)
    t1 = float(WallClock(TZ).days_later(t0, 14))
    keep = (det.t >= t0) & (det.t < t1)
    train = spans[(spans[:, 0] >= t0) & (spans[:, 1] <= t1)]
    domain = Domain.from_coverage(train, BOUNDS, tz=tz)
    model = fit(
        det.t[keep], det.x[keep], det.y[keep], domain=domain, options=FitOptions(select=False)
    )
    xe, ye = truth[1], truth[2]
    pred = np.concatenate([model.grid_counts(xe, ye, h) for h in hours])
    cells = truth[0]
    return {
        "periods_h": [round(float(p) / 3600, 2) for p in model.periods_],
        "site": relative_rmsd(pred.sum(axis=(1, 2)), cells.sum(axis=(1, 2))),
        "cells": relative_rmsd(pred, cells),
        "in_train": int(keep.sum()),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-day", type=float, default=8000.0)
    parser.add_argument("--seed", type=int, default=2)
    args = parser.parse_args(argv)
    sim = Simulator(seed=args.seed, detections_per_day=args.per_day, tz=TZ)
    start = midnight("2017-10-09")
    det = sim.sample(start, 33)
    spans = np.asarray(det.coverage)
    xe = np.arange(BOUNDS[0], BOUNDS[1] + 1e-9, CELL_M)
    ye = np.arange(BOUNDS[2], BOUNDS[3] + 1e-9, CELL_M)
    print(f"simulator {TZ}, {len(det):,} detections from 9 Oct 2017, cells {CELL_M:g} m x 1 h")
    for name, (first, asked) in CASES.items():
        hours = watched_hours(sim, midnight(asked))
        truth = (truth_counts(sim, hours, xe, ye), xe, ye)
        edges = [np.array(h) for h in hours]
        for tz in (TZ, "UTC"):
            r = run_case(det, spans, first, tz, truth, edges)
            print(
                f"{name:7s} clock {tz:13s} periods {r['periods_h']} h: relative RMSD "
                f"site-wide hourly {r['site']:.3f}, per cell {r['cells']:.3f} "
                f"({r['in_train']:,} training detections)"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
