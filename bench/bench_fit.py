"""Benchmark of the model core: fit with and without structure selection, the plain way, maps.

    python bench/bench_fit.py [--sim] [--repeats 3] [--skip-plain] [--stability] [--seeds 10]

Data: ten weekdays tiled from the real Lincoln days (../shared/data/lincoln:
24, 25, 26 May clipped to x -8..12, y -3..17 m, laid on Monday to Friday of
two weeks, about 290,000 detections) when they are present, else (or with
`--sim`) a seeded simulator of two weeks at the paper's scale (about 32,000
detections a day at a T junction, watched 09:00–18:00 on weekdays: nights
unobserved). 0.5 m disc expansion. The first line says which.

- whyte: `trainer.fit.fit` with the structure selection (default) and
  without it (3 clusters, period search), in the same run, alternating,
  `--repeats` times each: medians (the CPU is shared: figures are noisy);
- plain: the same search steps done the plain way — scikit-learn's
  GaussianMixture on the materialised expanded points (19 per detection),
  same clusters and the same hypertime dimensions as whyte's steps;
- maps: a 200 × 200 map at one time, and 24 hourly maps (medians);
- `--stability`: final log-likelihood and RMSD spread over seeds for both
  initialisations (poisson = the paper's Algorithm 1, kmeans++).

Targets: fit with selection ≤ 5 s (issue 12), without ≤ 10 s, ≤ 2 GiB peak
RSS; one map ≤ 5 ms; 24 maps ≤ 100 ms; the selected model's snapshot ≤ 16 KiB
(issue 17).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from whyte.core.processes import peak_rss_bytes
from whyte.ingest.sim import BOUNDS, Simulator
from whyte.query.model import project_time
from whyte.query.snapshot import dumps
from whyte.store.expansion import expand
from whyte.trainer.domain import Domain
from whyte.trainer.fit import FitOptions, fit, fit_periods, prepare

MONDAY = 1_700_438_400.0  # 2023-11-20 00:00 UTC
LINCOLN = Path(__file__).resolve().parents[2] / "shared" / "data" / "lincoln"
LINCOLN_DAYS = ("2017-05-24.txt", "2017-05-25.txt", "2017-05-26.txt")
LINCOLN_BOUNDS = (-8.0, 12.0, -3.0, 17.0)  # the paper's common extent of the two runs
DAY_S = 86_400.0


class Tiled:
    """Detections and coverage laid on ten weekdays (the simulator's Detections shape)."""

    def __init__(self, t, x, y, coverage) -> None:
        self.t, self.x, self.y, self.coverage = t, x, y, coverage

    def __len__(self) -> int:
        return int(self.t.size)


def tiled_lincoln() -> Tiled | None:
    """Ten weekdays (Monday..Friday of two weeks) cycling through the real days, or None."""
    if not all((LINCOLN / name).exists() for name in LINCOLN_DAYS):
        return None
    x0, x1, y0, y1 = LINCOLN_BOUNDS
    real = []
    for name in LINCOLN_DAYS:
        d = np.loadtxt(LINCOLN / name, usecols=(0, 1, 2))
        keep = (d[:, 1] >= x0) & (d[:, 1] <= x1) & (d[:, 2] >= y0) & (d[:, 2] <= y1)
        real.append(d[keep])
    parts, coverage = [], []
    for i in range(10):
        src = real[i % 3]
        target = MONDAY + DAY_S * (i % 5 + 7 * (i // 5))
        shift = target - np.floor(src[:, 0].min() / DAY_S) * DAY_S
        parts.append(src + np.array([shift, 0.0, 0.0]))
        coverage.append((src[:, 0].min() + shift, src[:, 0].max() + shift))
    d = np.concatenate(parts)
    return Tiled(d[:, 0], d[:, 1], d[:, 2], np.array(coverage))


def peak_rss_mib() -> float:
    return peak_rss_bytes() / 2**20


def median_ms(fn, repeats: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return statistics.median(times)


def bench_fit(det, domain, select: bool, verbose: bool):
    t0, c0 = time.perf_counter(), time.process_time()
    model = fit(
        det.t,
        det.x,
        det.y,
        domain=domain,
        options=FitOptions(clusters=3, select=select),
        progress=(lambda line: print("  " + line)) if verbose else None,
    )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(
        f"  {'with' if select else 'without'} selection: {wall:.2f} s wall (CPU of this "
        f"process {cpu:.2f} s; 1-minute load average {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores); {model}"
    )
    return model, wall


def bench_plain(det, model, points: int) -> float:
    """sklearn GaussianMixture on the materialised discs, for each of whyte's search steps."""
    from sklearn.mixture import GaussianMixture

    t, x, y, _ = expand(det.t, det.x, det.y, diameter_m=0.5, points=points)
    steps = [()]
    tried = model.metadata["tried_s"]
    for k in range(len(tried)):
        steps.append(tuple(tried[: k + 1]))
    total = 0.0
    for periods in steps:
        z = np.column_stack([x, y, project_time(t, periods)])
        t0 = time.perf_counter()
        gmm = GaussianMixture(3, covariance_type="full", random_state=0).fit(z)
        gmm.predict_proba(z)  # the m_j of eq. 7
        step = time.perf_counter() - t0
        total += step
        print(
            f"  plain step {len(periods)} period(s), {z.shape[0]:,} points × {z.shape[1]} dims: "
            f"{step:.1f} s ({gmm.n_iter_} iterations)"
        )
        del z, gmm
    return total


def bench_maps(model) -> tuple[float, float]:
    xe = np.linspace(BOUNDS[0], BOUNDS[1], 201)
    ye = np.linspace(BOUNDS[2], BOUNDS[3], 201)
    t = MONDAY + 9 * 86_400 + 12.5 * 3600
    one = median_ms(lambda: model.map(xe, ye, t), 50)
    hours = MONDAY + 9 * 86_400 + np.arange(24) * 3600.0
    day = median_ms(lambda: model.map(xe, ye, hours), 10)
    return one, day


def bench_stability(det, domain, periods, seeds: int, n_init: int) -> None:
    opt = FitOptions(clusters=3)
    data = prepare(det.t, det.x, det.y, np.ones(len(det)), domain, opt)
    hours = [round(float(p) / 3600, 2) for p in periods]
    print(f"stability over {seeds} seeds, periods {hours} h, n_init {n_init}:")
    for init in ("poisson", "kmeans++"):
        lls, rmsds, times = [], [], []
        for seed in range(seeds):
            t0 = time.perf_counter()
            model, rmsd, _ = fit_periods(
                data, periods, 3, FitOptions(init=init, seed=seed, n_init=n_init)
            )
            times.append(time.perf_counter() - t0)
            lls.append(model.metadata["loglik"])
            rmsds.append(rmsd)
        print(
            f"  {init:9s}: loglik mean {np.mean(lls):.4f} sd {np.std(lls):.2e} "
            f"range {np.ptp(lls):.2e}; RMSD mean {np.mean(rmsds):.4f} sd {np.std(rmsds):.2e} "
            f"range {np.ptp(rmsds):.2e} (max/min {max(rmsds) / min(rmsds):.4f}); "
            f"{np.median(times):.2f} s/fit"
        )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-plain", action="store_true", help="skip the plain-way fit")
    parser.add_argument("--plain-points", type=int, default=19, help="disc points (plain way)")
    parser.add_argument("--stability", action="store_true", help="measure seeding stability")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--days", type=int, default=14, help="simulator days")
    parser.add_argument("--sim", action="store_true", help="the simulator even if data exist")
    parser.add_argument("--repeats", type=int, default=3, help="fits of each kind (medians)")
    args = parser.parse_args(argv)

    det = None if args.sim else tiled_lincoln()
    if det is not None:
        domain = Domain.from_coverage(det.coverage, LINCOLN_BOUNDS)
        print(f"data: REAL Lincoln days tiled on ten weekdays: {len(det):,} detections")
    else:
        sim = Simulator(seed=7, detections_per_day=32_000.0)
        det = sim.sample(MONDAY, args.days)  # weekdays 09:00-18:00: nights, weekends unobserved
        domain = Domain.from_coverage(det.coverage, BOUNDS)
        print(
            f"data: SIMULATOR, {len(det):,} detections over {args.days} days "
            f"({len(det.coverage)} watched days, 09:00-18:00)"
        )
    walls: dict[bool, list[float]] = {True: [], False: []}
    for rep in range(max(1, args.repeats)):
        for select in (False, True):
            model, wall = bench_fit(det, domain, select, verbose=rep == 0)
            walls[select].append(wall)
            if not select:
                searched = model  # the plain-way comparison replays its search steps
            if select and rep == 0:
                print(f"  selection record: {model.metadata.get('selection')}")
                snapshot_bytes = len(dumps(model, 1))
                layer = "none" if model.spatial is None else f"{model.spatial.shape} cells"
                print(f"  snapshot: {snapshot_bytes:,} B (spatial layer: {layer})")
    wall = statistics.median(walls[False])
    wall_sel = statistics.median(walls[True])
    rss = peak_rss_mib()
    print(
        f"whyte fit without selection: {wall:.2f} s, with selection: {wall_sel:.2f} s "
        f"(medians of {len(walls[True])}; ratio {wall_sel / wall:.2f}x); "
        f"peak RSS {rss:.0f} MiB; {model}"
    )
    one, day = bench_maps(model)
    print(
        f"map 200x200 at one time: {one:.2f} ms (median of 50); "
        f"24 hourly maps: {day:.1f} ms (median of 10)"
    )
    ok = wall <= 10.0 and wall_sel <= 5.0 and rss <= 2048 and one <= 5.0 and day <= 100.0
    ok = ok and snapshot_bytes <= 16 * 1024
    if not args.skip_plain:
        plain = bench_plain(det, searched, args.plain_points)
        print(
            f"plain way (sklearn GaussianMixture on {args.plain_points}-point discs): "
            f"{plain:.1f} s for the mixture steps alone; ratio plain/whyte {plain / wall:.1f}x; "
            f"peak RSS now {peak_rss_mib():.0f} MiB"
        )
    if args.stability:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1, user_api="blas")  # as fit() does
        masked = fit_domain(model, domain, det)
        bench_stability(det, masked, tuple(model.periods_), args.seeds, FitOptions().n_init)
        for n_init in (1, 3):
            bench_stability(det, masked, (86_400.0, 604_800.0), args.seeds, n_init)
    print(
        "targets (fit with selection <= 5 s, without <= 10 s, RSS <= 2 GiB, map <= 5 ms, "
        "24 maps <= 100 ms, snapshot <= 16 KiB):",
        "met" if ok else "NOT met",
    )
    return 0


def fit_domain(model, domain, det):
    """The domain fit() used (it adds the cell mask near detections)."""
    from whyte.trainer.fit import with_space

    return with_space(domain, det.x, det.y, FitOptions())


if __name__ == "__main__":
    raise SystemExit(main())
