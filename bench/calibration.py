"""How often do a later day's counts fall inside the answers' 90 % interval? (Lincoln days)

    python bench/calibration.py [--data DIR] [--level 0.9] [--json]

For each pair of training days and a *later* test day of the Lincoln May
sample (clipped to the two processing runs' common extent, x -8..12,
y -3..17 m; zone Europe/London), fits whyte as ``whyte-trainer fit`` does
(the trainer's defaults: structure selection, and the dispersions measured
by box size on its held-out training days, trainer/dispersion.py) and, for
each grid of cells x time bins over the test day's watch, counts the
detections per bin and checks whether each count lies inside the answer's
central interval (``whyte.query.questions.count_intervals`` with the
snapshot's dispersion for a box of that cell and bin, ``dispersion_of``)
and inside the Poisson one (dispersion 0, what the answers gave before).
Judged on the busy bins (expected count >= 1), where an interval says more
than "0 or 1"; the target is 0.80-0.97 in every grid. Beside each share, the
median width (high - low) of the busy bins' intervals: the price paid.
A training set of one day has no held-out day: the fit measures the
dispersions on the final model against that day as it was and moved an
hour early and late (the selection's shift folds). Below the grids, each
training's dispersions by box volume, as its snapshot records them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from whyte.formats.files import daily_watch, read_detections
from whyte.query.questions import count_intervals, dispersion_of

REPO = Path(__file__).resolve().parents[1]
TZ = "Europe/London"
COMMON_EXTENT = (-8.0, 12.0, -3.0, 17.0)  # the data README: the two runs' common field
PAIRS = (
    (("2017-05-24",), "2017-05-25"),
    (("2017-05-24",), "2017-05-26"),
    (("2017-05-25",), "2017-05-26"),
    (("2017-05-24", "2017-05-25"), "2017-05-26"),
)
CELLS_M = (0.5, 1.0)
BINS_MIN = (10, 30, 60)
BUSY = 1.0  # expected count from which a bin's interval is judged
TARGET = (0.80, 0.97)


def grid_counts(model, day, cell_m: float, bin_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(predicted, observed) counts per time bin x cell over the day's watch and the area."""
    x0, x1, y0, y1 = COMMON_EXTENT
    x_edges = np.arange(x0, x1 + cell_m / 2, cell_m)
    y_edges = np.arange(y0, y1 + cell_m / 2, cell_m)
    start, end = daily_watch(day.t, TZ)[0]
    t_edges = start + bin_s * np.arange(int(np.ceil((end - start) / bin_s)) + 1)
    predicted = model.grid_counts(x_edges, y_edges, t_edges)
    columns = np.column_stack([day.t, day.x, day.y])
    observed, _ = np.histogramdd(columns, bins=(t_edges, x_edges, y_edges))
    return predicted, observed


def interval_row(predicted: np.ndarray, observed: np.ndarray, dispersion: float, level: float):
    """Share of the busy bins inside their interval, and its median width there."""
    busy = predicted >= BUSY
    if not busy.any():
        return None, None
    low, high = count_intervals(predicted[busy], level, dispersion)
    inside = (observed[busy] >= low) & (observed[busy] <= high)
    return float(inside.mean()), float(np.median(high - low))


def pair_rows(model, train: tuple[str, ...], day, test: str, level: float) -> list[dict]:
    rows = []
    for cell in CELLS_M:
        for minutes in BINS_MIN:
            dispersion = dispersion_of(model, cell * cell * 60.0 * minutes)
            predicted, observed = grid_counts(model, day, cell, 60.0 * minutes)
            share, width = interval_row(predicted, observed, dispersion, level)
            poisson_share, poisson_width = interval_row(predicted, observed, 0.0, level)
            rows.append({
                "train": "+".join(d[-2:] for d in train), "test": test, "cell_m": cell,
                "bin_min": minutes, "dispersion": dispersion,
                "busy_bins": int((predicted >= BUSY).sum()), "inside": share, "width": width,
                "poisson_inside": poisson_share, "poisson_width": poisson_width,
            })  # fmt: skip
    return rows


def load_day(data_dir: Path, name: str):
    return read_detections(data_dir / f"{name}.txt").clipped(COMMON_EXTENT)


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
    data_dir = Path(args.data)
    rows, tables = [], {}
    for train, test in PAIRS:
        days = [load_day(data_dir, name) for name in train]
        model = snapshot.loads(fit_files(days, settings, 1))
        tables["+".join(d[-2:] for d in train)] = model.metadata.get("dispersion_table")
        rows += pair_rows(model, train, load_day(data_dir, test), test, args.level)
    if args.json:
        print(json.dumps({"grids": rows, "tables": tables}))
        return 0
    print_table(rows, args.level)
    print_tables(tables)
    return 0


def print_table(rows: list[dict], level: float) -> None:
    lo, hi = TARGET
    print(f"busy bins (expected >= {BUSY:g}) inside the {level:.0%} interval, target {lo}-{hi};")
    print("negative binomial at the snapshot's dispersion for the grid's box, beside Poisson")
    print("(width: median high-low of the busy bins' intervals)")
    print("train  test        disp   cell  bin  busy   inside width   Poisson width")
    met = 0
    for r in rows:
        if r["inside"] is None:
            continue
        met += lo <= r["inside"] <= hi
        mark = "" if lo <= r["inside"] <= hi else "  (outside the target)"
        print(
            f"{r['train']:6s} {r['test']} {r['dispersion']:6.3g} {r['cell_m']:4g} m "
            f"{r['bin_min']:3d}m {r['busy_bins']:5d}  {r['inside']:6.3f} {r['width']:5.0f}   "
            f"{r['poisson_inside']:6.3f} {r['poisson_width']:5.0f}{mark}"
        )
    print(f"{met} of {len(rows)} grids in the target")


def print_tables(tables: dict[str, list | None]) -> None:
    """Each training's dispersions by box volume, as its snapshot records them."""
    print("dispersion by box volume (m² s): on the held-out training days; one training day:")
    print("the final model against that day moved by the shift folds (an hour early, late)")
    for train, table in tables.items():
        rows = "  ".join(f"{v:g}: {a:.3g}" for v, a in table or [])
        print(f"{train:6s} {rows or 'none (one value for every box)'}")


if __name__ == "__main__":
    sys.exit(main())
