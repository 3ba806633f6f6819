"""How often do observed counts fall inside the answers' 90 % Poisson interval? (Lincoln days)

    python bench/calibration.py [--data DIR] [--level 0.9]

Fits whyte on one Lincoln day (the trainer's defaults, as ``whyte-trainer
fit``) and, for each grid of cells x time bins over the watched hours of a
*later* day, counts the detections per bin and checks whether each count lies
inside the model's central Poisson interval for that bin
(``whyte.query.questions.poisson_intervals``). A calibrated interval holds
about 90 % of the bins (a bit more for small means: counts are integers).
Also printed: the same on the training day itself, and the share for a
simulated Poisson truth drawn from the model's own means (what the interval
promises, the reference). The computation is numpy only; the fit uses the
trainer.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from whyte.formats.files import daily_watch, read_detections
from whyte.query.questions import poisson_intervals

REPO = Path(__file__).resolve().parents[1]
TZ = "Europe/London"
PAIRS = (("2017-05-25", "2017-05-26"), ("2017-05-25", "2017-05-25"), ("2017-05-24", "2017-05-25"))
CELLS_M = (0.5, 1.0)
BINS_MIN = (10, 30, 60)


def coverage_share(model, t, x, y, watch, bounds, cell_m, bin_s, level, rng):
    """(share of observed counts inside the interval, share for Poisson draws, bins, mean)."""
    x_edges = np.arange(bounds[0], bounds[1] + cell_m / 2, cell_m)
    y_edges = np.arange(bounds[2], bounds[3] + cell_m / 2, cell_m)
    t_edges = np.arange(watch[0], watch[1] - bin_s / 2, bin_s)
    t_edges = np.append(t_edges, t_edges[-1] + bin_s)
    predicted = model.grid_counts(x_edges, y_edges, t_edges)
    observed, _ = np.histogramdd(np.column_stack([t, x, y]), bins=(t_edges, x_edges, y_edges))
    low, high = poisson_intervals(predicted, level)
    inside = (observed >= low) & (observed <= high)
    draws = rng.poisson(predicted)
    reference = (draws >= low) & (draws <= high)
    busy = predicted >= 1.0  # where an interval says something beyond "0 or 1"
    return {
        "bins": int(observed.size),
        "inside": float(inside.mean()),
        "inside_busy": float(inside[busy].mean()) if busy.any() else None,
        "busy_bins": int(busy.sum()),
        "poisson_reference": float(reference.mean()),
        "below": float((observed < low).mean()),
        "above": float((observed > high).mean()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "lincoln"))
    parser.add_argument("--level", type=float, default=0.9)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    from whyte.core.settings import load
    from whyte.query import snapshot
    from whyte.trainer.offline import fit_files

    settings = load(None, overrides={"site.tz": TZ, "site.id": "lincoln", "trainer.area": "main"})
    rng = np.random.default_rng(0)
    rows = []
    models = {}
    for train, test in PAIRS:
        if train not in models:
            data = read_detections(Path(args.data) / f"{train}.txt")
            blob = fit_files([data], settings, 1)
            models[train] = snapshot.loads(blob)
        model = models[train]
        day = read_detections(Path(args.data) / f"{test}.txt")
        watch = daily_watch(day.t, TZ)[0]
        bounds = model.metadata["bounds"]
        for cell in CELLS_M:
            for minutes in BINS_MIN:
                row = coverage_share(
                    model, day.t, day.x, day.y, watch, bounds, cell, 60.0 * minutes, args.level,
                    rng,
                )  # fmt: skip
                rows.append({"train": train, "test": test, "cell_m": cell, "bin_min": minutes,
                             **row})  # fmt: skip
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"share of bins whose observed count lies inside the {args.level:.0%} Poisson interval")
    print("train      test        cell  bin    bins  inside  (mean>=1: share, bins)  "
          "below  above  Poisson draws")  # fmt: skip
    for r in rows:
        busy = "   -  " if r["inside_busy"] is None else f"{r['inside_busy']:6.3f}"
        print(
            f"{r['train']} {r['test']}  {r['cell_m']:4g} m {r['bin_min']:3d}m {r['bins']:7d}  "
            f"{r['inside']:6.3f}  {busy} {r['busy_bins']:6d}          "
            f"{r['below']:5.3f}  {r['above']:5.3f}  {r['poisson_reference']:6.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
