"""Issue 12, point 2: the Poisson objective against today's EM, same structure, same data.

    python bench/compare_poisson.py [--iters 10 100] [--clusters 3 8] [--repeats 1]
                                    [--per-day 8000] [--skip-lincoln] [--skip-sim]

Each case fits one fixed structure (`--clusters`, default 3; the periods
named in the table) three ways with `trainer.fit.fit` (no structure selection, no period
search): EM alone (`poisson_iter=0`), EM then the selection's 10 iterations
of the Poisson refinement (`trainer/em.py: poisson_refine`, with its peak
guard), and EM then the refinement run to convergence (`--iters`' largest:
it stops earlier when the likelihood stops rising). Printed per fit:

- `train IPP`: the inhomogeneous-Poisson log-likelihood of the training
  detections over the observed domain, Σ log λ(z_i) − ∫_observed λ, with λ
  the model's density per basic volume at each detection and the integral
  its predicted counts summed over the observed training bins
  (`fit.predicted_histogram`); higher is better;
- `dev/bin` and `RMSD`: the held-out mean Poisson deviance and RMSD over the
  test day's observed bins (`select.poisson_deviance`, `fit.holdout_rmsd`:
  the structure selection's held-out scores); lower is better;
- `fit s`: wall time of the fit (median of `--repeats`);
- the ratio of each to EM's in the same run.

Cases: (a) the three May rotations of the Lincoln data
(../shared/data/lincoln/2017-05-2{4,5,6}.txt, clipped to their common
extent x −8…12, y −3…17 m like `bench/bench_fit.py`): train on two, test on
the third, a test day before the training moved on by whole weeks, as
`whyte-trainer evaluate --protocol lodo`; skipped with a message when the
files are absent; (b) the seeded simulator (ingest/sim.py: ten training
days, weekends included, watched 09:00–18:00, with its daily and weekly
rhythm; the next two days held out).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from whyte.formats.files import read_detections, watched_spans
from whyte.ingest.sim import BOUNDS, Simulator
from whyte.query.model import WhyteModel
from whyte.trainer.domain import Domain
from whyte.trainer.evaluation.protocols import rotations
from whyte.trainer.fit import (
    FitOptions,
    fit,
    holdout_rmsd,
    predicted_histogram,
    prepare,
    with_space,
)
from whyte.trainer.select import poisson_deviance

MONDAY = 1_700_438_400.0  # 2023-11-20 00:00 UTC
LINCOLN = Path(__file__).resolve().parents[2] / "shared" / "data" / "lincoln"
LINCOLN_DAYS = ("2017-05-24.txt", "2017-05-25.txt", "2017-05-26.txt")
LINCOLN_BOUNDS = (-8.0, 12.0, -3.0, 17.0)  # the two processing runs' common extent
DAY_S = 86_400.0
WEEK_S = 7 * DAY_S


@dataclass(frozen=True)
class Case:
    name: str
    train: tuple[np.ndarray, np.ndarray, np.ndarray]  # t, x, y
    test: tuple[np.ndarray, np.ndarray, np.ndarray]
    train_spans: np.ndarray  # (n, 2) watched
    test_spans: np.ndarray
    bounds: tuple[float, float, float, float]
    periods_s: tuple[float, ...]


def lincoln_cases() -> list[Case]:
    """The three May rotations (lodo), or [] with a message when the data is absent."""
    missing = [n for n in LINCOLN_DAYS if not (LINCOLN / n).exists()]
    if missing:
        print(f"Lincoln: skipped, {', '.join(missing)} not found in {LINCOLN}")
        return []
    days = [read_detections(LINCOLN / n).clipped(LINCOLN_BOUNDS) for n in LINCOLN_DAYS]
    cases = []
    for rot in rotations(days, "lodo"):
        train_t = np.concatenate([d.t for d in rot.train])
        train_x = np.concatenate([d.x for d in rot.train])
        train_y = np.concatenate([d.y for d in rot.train])
        cases.append(
            Case(
                f"Lincoln, test {rot.label}",
                (train_t, train_x, train_y),
                (rot.test.t, rot.test.x, rot.test.y),
                np.concatenate([watched_spans(d, "UTC") for d in rot.train]),
                watched_spans(rot.test, "UTC"),
                LINCOLN_BOUNDS,
                (DAY_S,),
            )
        )
    return cases


def sim_cases(per_day: float) -> list[Case]:
    """Ten simulated days (Monday on, weekends too) for training, the next two for testing."""
    det = Simulator(seed=1, detections_per_day=per_day).sample(
        MONDAY, 12, watch=(9.0, 18.0), weekdays_only=False
    )
    cut = MONDAY + 10 * DAY_S
    train, test = det.t < cut, det.t >= cut
    spans = np.asarray(det.coverage, float)
    out = []
    for periods in ((DAY_S,), (DAY_S, WEEK_S)):
        out.append(
            Case(
                f"simulator {per_day:.0f}/day",
                (det.t[train], det.x[train], det.y[train]),
                (det.t[test], det.x[test], det.y[test]),
                spans[spans[:, 0] < cut],
                spans[spans[:, 0] >= cut],
                BOUNDS,
                periods,
            )
        )
    return out


def train_ipp(model: WhyteModel, data) -> float:
    """Σ w_i log λ(z_i) − ∫_observed λ over the training data's observed bins."""
    lam = model.density(data.x, data.y, data.t)
    return float(data.w @ np.log(np.maximum(lam, 1e-300)) - predicted_histogram(model, data).sum())


def run_case(case: Case, k: int, iters: list[int], repeats: int) -> list[dict]:
    base = FitOptions(clusters=k, periods_s=case.periods_s, select=False)
    every = np.concatenate([case.train_spans, case.test_spans])
    domain = with_space(Domain.from_coverage(every, case.bounds), *case.train[1:], base)
    train_dom, test_dom = domain.within(case.train_spans), domain.within(case.test_spans)
    train = prepare(*case.train, np.ones(case.train[0].size), train_dom, base)
    test = prepare(*case.test, np.ones(case.test[0].size), test_dom, base)
    bins = test.tc.size * int(test.inside.sum())
    rows = []
    for n in iters:
        opt = FitOptions(clusters=k, periods_s=case.periods_s, select=False, poisson_iter=n)
        times, model = [], None
        for _ in range(repeats):
            started = time.perf_counter()
            model = fit(*case.train, domain=train_dom, options=opt)
            times.append(time.perf_counter() - started)
        pred = predicted_histogram(model, test)
        rows.append(
            {
                "iters": n,
                "ipp": train_ipp(model, train),
                "dev": poisson_deviance(pred, test.hist * test.inside, test.inside) / bins,
                "rmsd": holdout_rmsd(model, test),
                "s": statistics.median(times),
                "alpha_max": float(np.max(model.alphas_)),
            }
        )
    return rows


def show(case: Case, k: int, rows: list[dict]) -> None:
    hours = " + ".join(f"{p / 3600:g} h" for p in case.periods_s)
    print(f"\n{case.name}: {case.train[0].size} training detections, {k} clusters, {hours}")
    print("  fit           train IPP    ΔIPP vs EM  dev/bin  ratio   RMSD    ratio   fit s  ratio")
    em = rows[0]
    for r in rows:
        label = "EM" if r["iters"] == 0 else f"EM+Poisson {r['iters']}"
        print(
            f"  {label:<14}{r['ipp']:>11.1f}  {r['ipp'] - em['ipp']:>+10.1f}"
            f"  {r['dev']:>7.4f}  {r['dev'] / em['dev']:>5.3f}"
            f"  {r['rmsd']:>7.4f}  {r['rmsd'] / em['rmsd']:>5.3f}"
            f"  {r['s']:>6.2f}  {r['s'] / em['s']:>5.2f}"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--clusters", type=int, nargs="+", default=[3])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--per-day", type=float, default=8000.0)
    ap.add_argument("--skip-lincoln", action="store_true")
    ap.add_argument("--skip-sim", action="store_true")
    args = ap.parse_args(argv)
    iters = [0, *sorted(i for i in args.iters if i > 0)]
    cases = [] if args.skip_lincoln else lincoln_cases()
    cases += [] if args.skip_sim else sim_cases(args.per_day)
    for k in args.clusters:
        for case in cases:
            show(case, k, run_case(case, k, iters, max(1, args.repeats)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
