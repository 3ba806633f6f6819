"""Benchmark of the model core: full fit, the plain way, and map prediction.

    python bench/bench_fit.py [--skip-plain] [--stability] [--seeds 10]

A seeded simulator of two weeks at the paper's scale (about 32,000
detections a day at a T junction, watched 09:00–18:00 on weekdays: nights
unobserved), 0.5 m disc expansion, 3 clusters, period search on.

- whyte: `trainer.fit.fit` (weighted EM with the disc as a known kernel);
- plain: the same search steps done the plain way — scikit-learn's
  GaussianMixture on the materialised expanded points (19 per detection),
  same clusters and the same hypertime dimensions as whyte's steps;
- maps: a 200 × 200 map at one time, and 24 hourly maps (medians);
- `--stability`: final log-likelihood and RMSD spread over seeds for both
  initialisations (poisson = the paper's Algorithm 1, kmeans++).

Targets: fit ≤ 10 s and ≤ 2 GiB peak RSS; one map ≤ 5 ms; 24 maps ≤ 100 ms.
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

from whyte.ingest.sim import BOUNDS, Simulator
from whyte.query.core.processes import peak_rss_bytes
from whyte.query.model import project_time
from whyte.store.expansion import expand
from whyte.trainer.domain import Domain
from whyte.trainer.fit import FitOptions, fit, fit_periods, prepare

MONDAY = 1_700_438_400.0  # 2023-11-20 00:00 UTC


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


def bench_fit(det, domain):
    t0, c0 = time.perf_counter(), time.process_time()
    model = fit(
        det.t,
        det.x,
        det.y,
        domain=domain,
        options=FitOptions(clusters=3),
        progress=lambda line: print("  " + line),
    )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(
        f"  (CPU {cpu:.2f} s; 1-minute load average {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores)"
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
    parser.add_argument("--days", type=int, default=14)
    args = parser.parse_args(argv)

    sim = Simulator(seed=7, detections_per_day=32_000.0)
    det = sim.sample(MONDAY, args.days)  # weekdays 09:00-18:00: nights and weekends unobserved
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    print(
        f"data: {len(det):,} detections over {args.days} days "
        f"({len(det.coverage)} watched days, 09:00-18:00)"
    )

    model, wall = bench_fit(det, domain)
    rss = peak_rss_mib()
    print(
        f"whyte fit: {wall:.2f} s wall, peak RSS {rss:.0f} MiB; {model}; "
        f"RMSD {model.metadata['rmsd']}"
    )
    one, day = bench_maps(model)
    print(
        f"map 200x200 at one time: {one:.2f} ms (median of 50); "
        f"24 hourly maps: {day:.1f} ms (median of 10)"
    )
    ok = wall <= 10.0 and rss <= 2048 and one <= 5.0 and day <= 100.0
    if not args.skip_plain:
        plain = bench_plain(det, model, args.plain_points)
        print(
            f"plain way (sklearn GaussianMixture on {args.plain_points}-point discs): "
            f"{plain:.1f} s for the mixture steps alone; ratio plain/whyte {plain / wall:.1f}x; "
            f"peak RSS now {peak_rss_mib():.0f} MiB"
        )
    if args.stability:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1, user_api="blas")  # as fit() does
        masked = fit_domain(model, domain, det)
        bench_stability(det, masked, tuple(model.periods_s), args.seeds, FitOptions().n_init)
        for n_init in (1, 3):
            bench_stability(det, masked, (86_400.0, 604_800.0), args.seeds, n_init)
    print(
        "targets (fit <= 10 s, RSS <= 2 GiB, map <= 5 ms, 24 maps <= 100 ms):",
        "met" if ok else "NOT met",
    )
    return 0


def fit_domain(model, domain, det):
    """The domain fit() used (it adds the cell mask near detections)."""
    from whyte.trainer.fit import _with_space

    return _with_space(domain, det.x, det.y, FitOptions())


if __name__ == "__main__":
    raise SystemExit(main())
