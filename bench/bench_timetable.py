"""A timetable change mid-stream, through the nightly retrain: how soon is it absorbed?

    python bench/bench_timetable.py [--per-day 3000] [--nights 8] [--shift-h 1] [--seed 1]

The seeded simulator (`ingest/sim.py`) watched 06:00-21:00 every day runs
three weeks on its usual timetable; from the fourth Monday every flow comes
`--shift-h` hours later. Each night the trainer's job is run as the service
runs it (`trainer.jobs.run`: fitted on the `trainer.days` closed days before
the newest, compared on the newest and refitted with it; the structure
selection on), and the model is asked about the next day. The
error is the relative RMSD of the hourly site-wide counts over that day's
watched hours against the simulator's expected counts (its truth, not a
sample), in units of a watched week's mean hourly count (so the nearly
empty weekend days are on the same scale): sqrt(mean((model - truth)^2)) /
mean(week's hourly truth).

Printed per night after the change, beside each other:
- `change`: the site whose timetable moved, fitted as the trainer fits (the
  default selection);
- `steady`: the same seed with no change (the steady error of that day);
- `same`: the steady site fitted with the structure the change site chose
  that night (`k3 24h h1d w` …), no selection: what that structure scores
  where nothing changed, so `change` against `same` is the timetable's
  share of the error and `same` against `steady` the cost of the structure
  (a short memory learns from fewer days);
- `new only`: a model trained on the new timetable's days alone (from the
  second night: a reference of what the new days can teach);
- the same two sites with the selection's `recency` stage off (every
  training day weighing the same: the selection before it).
"Absorbed" from a night: `change` within `TOLERANCE` times `steady` on the
next day of that night and of every later one, weekdays only (a nearly
empty weekend day's error says whether the model has the week, not whether
it followed the timetable); printed again with a `SLACK` beside the ratio
(within it of `steady` counts too): with weekday levels the steady error
is 0.004-0.12, and 1.25 times that is a narrower band than the steady
site's own swing from one night to the next; and against `same`. Night n's
model has seen n new days (n - 1 without the refit: `change, no refit`).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from whyte.core.settings import TrainerSettings
from whyte.ingest.sim import BOUNDS, DAY_S, Simulator
from whyte.query.model import WhyteModel
from whyte.trainer.jobs import Job, TrainingDay, run
from whyte.trainer.options import STAGES, FitOptions
from whyte.trainer.serve import plan_days

MONDAY = 1_700_438_400.0  # 2023-11-20 00:00 UTC, a Monday
CHANGE_DAY = 21  # the fourth Monday: three weeks on the old timetable before it
WATCH = (6.0, 21.0)
TOLERANCE = 1.25  # absorbed: the error at most this many times the steady site's ...
SLACK = 0.05  # ... or at most this much above it (the steady error swings more between nights)
Site = tuple[Simulator, list[TrainingDay]]  # a simulator and its days
CELLS = (np.linspace(BOUNDS[0], BOUNDS[1], 37), np.linspace(BOUNDS[2], BOUNDS[3], 35))


def simulated_days(sim: Simulator, days: int) -> list[TrainingDay]:
    """The simulator's days as the store would hand them to the trainer: one per day."""
    sample = sim.sample(MONDAY, days, watch=WATCH, weekdays_only=False)
    out = []
    for t0, t1 in sample.coverage:
        keep = (sample.t >= t0) & (sample.t < t1)
        name = time.strftime("%Y-%m-%d", time.gmtime(t0))
        out.append(
            TrainingDay(name, sample.t[keep], sample.x[keep], sample.y[keep], np.array([[t0, t1]]))
        )
    return out


def hourly_truth(sim: Simulator, day: TrainingDay) -> tuple[np.ndarray, np.ndarray]:
    """The day's watched hours (edges, Unix s) and the simulator's expected site counts in them."""
    t0, t1 = day.coverage[0]
    edges = np.arange(t0, t1 + 1.0, 3600.0)
    return edges, np.array([sim.expected_count(a, b) for a, b in itertools.pairwise(edges)])


def hourly_error(model: WhyteModel, sim: Simulator, day: TrainingDay, scale: float) -> float:
    """RMSD of the model's hourly site counts against the truth over the day's watch, in units
    of `scale` (a watched week's mean hourly count: weekend days, nearly empty, are not
    blown up by their own small mean)."""
    edges, truth = hourly_truth(sim, day)
    predicted = model.grid_counts(*CELLS, edges).sum(axis=(1, 2))
    return float(np.sqrt(np.mean((predicted - truth) ** 2)) / scale)


def nightly(
    site: Site,
    night: int,
    options: FitOptions,
    window: int,
    scale: float,
    new_only: bool = False,
    refit: bool = True,
):
    """The model of the `night`-th night after the change (the days up to CHANGE_DAY + night - 1
    closed) and its error on the next day, with the service's choice of days: the last
    `window` closed days but the newest, held out (`plan_days`), compared on it and
    refitted with it (`trainer.jobs.run`; `refit` False: not). `new_only`: the new
    timetable's days among them alone."""
    sim, days = site
    closed = [d.day for d in days[: CHANGE_DAY + night]]
    names, held = plan_days(closed, window)
    train = [d for d in days if d.day in names]
    if new_only:
        train = [d for d in train if d.coverage[0][0] >= sim.timetable_from]
    holdout = next(d for d in days if d.day == held)
    job = Job(train, holdout, BOUNDS, "", "UTC", options, version=night, refit=refit)
    model = run(job).model  # no current model: it passes, and is refitted with the holdout
    chosen = model.metadata.get("selection", {}).get("chosen", "-")
    return hourly_error(model, sim, days[CHANGE_DAY + night], scale), chosen


def fixed_options(label: str) -> FitOptions:
    """The options of a structure the selection chose, from its label (``k3 24h h1d w s30``;
    periods as the label rounds them), with no selection."""
    clusters, periods, *rest = label.split()
    hours = () if periods == "static" else tuple(float(p[:-1]) for p in periods.split("+"))
    options: dict = {
        "select": False,
        "clusters": int(clusters[1:]),
        "periods_s": tuple(3600.0 * h for h in hours),
    }
    for part in rest:
        kind, value = part[0], part[1:]
        if kind == "w":
            options["weekday_levels"] = True
        elif kind == "f":
            options["time_floor_s"] = 3600.0 * float(value.rstrip("h"))
        elif kind == "h":
            options["half_life_s"] = DAY_S * float(value.rstrip("d"))
        elif kind == "p":
            options["poisson_iter"] = int(value)
        elif kind == "s":
            options["spatial_prior"] = float(value)
    return FitOptions(**options)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--per-day", type=float, default=3000.0)
    parser.add_argument("--nights", type=int, default=8)
    parser.add_argument("--shift-h", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    window = TrainerSettings().days
    total = CHANGE_DAY + args.nights + 1
    moved_at = MONDAY + CHANGE_DAY * DAY_S
    steady = Simulator(seed=args.seed, detections_per_day=args.per_day)
    moved = replace(steady, timetable_from=moved_at, timetable_shift_h=args.shift_h)
    change: Site = (moved, simulated_days(moved, total))
    still: Site = (steady, simulated_days(steady, total))
    week = still[1][CHANGE_DAY - 7 : CHANGE_DAY]
    scale = float(np.mean(np.concatenate([hourly_truth(steady, day)[1] for day in week])))
    default = FitOptions()
    before = FitOptions(select_stages=tuple(stage for stage in STAGES if stage != "recency"))
    print(
        f"timetable +{args.shift_h:g} h from {time.strftime('%a %Y-%m-%d', time.gmtime(moved_at))}"
        f"; {args.per_day:g} detections a Wednesday, watched {WATCH[0]:g}-{WATCH[1]:g} h daily;"
        f" window {window} days; error: RMSD of the next day's hourly site counts against the"
        f" truth / a watched week's mean hourly count ({scale:.0f})"
    )
    print(
        f"{'night':>5} {'next day':>8} {'new days':>8} | {'change':>7} {'steady':>7} {'same':>6} "
        f"{'new only':>8} {'change, no refit':>16} | {'change, no recency':>18} "
        f"{'steady, no recency':>18} | chosen: change; no recency"
    )
    rows, weekdays = [], []
    started = time.perf_counter()
    for night in range(1, args.nights + 1):
        err, chosen = nightly(change, night, default, window, scale)
        err_steady, _ = nightly(still, night, default, window, scale)
        same, _ = nightly(still, night, fixed_options(chosen), window, scale)
        fresh = nightly(change, night, default, window, scale, True)[0] if night >= 2 else None
        unrefitted = nightly(change, night, default, window, scale, refit=False)[0]
        old_err, old_chosen = nightly(change, night, before, window, scale)
        old_steady, _ = nightly(still, night, before, window, scale)
        rows.append((err, err_steady, old_err, old_steady, same))
        name = time.strftime("%a", time.gmtime(change[1][CHANGE_DAY + night].coverage[0][0]))
        weekdays.append(name not in ("Sat", "Sun"))
        print(
            f"{night:>5} {name:>8} {night:>8} | {err:>7.3f} {err_steady:>7.3f} {same:>6.3f} "
            f"{'-' if fresh is None else f'{fresh:.3f}':>8} "
            f"{unrefitted:>16.3f} | "
            f"{old_err:>18.3f} {old_steady:>18.3f} | {chosen}; {old_chosen}",
            flush=True,
        )
    print(f"absorbed (error <= {TOLERANCE:g} x steady): " + summary(rows, weekdays))
    print(
        f"absorbed (error <= {TOLERANCE:g} x steady or <= steady + {SLACK:g}): "
        + summary(rows, weekdays, SLACK)
    )
    same_structure = [(r[0], r[4]) for r in rows]
    print(
        f"absorbed (error <= {TOLERANCE:g} x same, the steady site with the change site's "
        f"structure): from {first_night(same_structure, weekdays)}"
    )
    print(f"{time.perf_counter() - started:.0f} s")
    return 0


def first_night(pairs: list[tuple[float, float]], weekdays: list[bool], slack: float = 0.0) -> str:
    """The first night from which every weekday's (error, reference) pair stays absorbed:
    the error within `TOLERANCE` times the reference, or within `slack` of it. Weekends
    are left out: nearly empty, their error is whether the model has the week, not the
    timetable."""
    judged = [(n, pair) for n, pair in enumerate(pairs, start=1) if weekdays[n - 1]]
    for i, (night, _) in enumerate(judged):
        if all(e <= max(TOLERANCE * ref, ref + slack) for _, (e, ref) in judged[i:]):
            return f"night {night}"
    return "not within the nights run"


def summary(rows: list[tuple[float, ...]], weekdays: list[bool], slack: float = 0.0) -> str:
    """When the change is absorbed against the steady site, with recency (the default) and
    without, and what recency costs the steady site."""
    with_recency = first_night([(r[0], r[1]) for r in rows], weekdays, slack)
    without = first_night([(r[2], r[3]) for r in rows], weekdays, slack)
    cost = np.mean([r[1] for r in rows]) / np.mean([r[3] for r in rows])
    return (
        f"with recency from {with_recency}, without from {without}; the steady site's mean "
        f"error with recency {cost:.3f}x its error without"
    )


if __name__ == "__main__":
    sys.exit(main())
