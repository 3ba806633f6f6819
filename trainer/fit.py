"""Fitting the warped-hypertime model: the paper's iterative algorithm.

    periods = []
    fit a mixture in space (c clusters) → weights α_j = m_j / v_j → RMSD (eq. 6)
    repeat:
        residual R(t_k) = model − data counts per observed time bin
        T = strongest unused period of R (periods.py)
        fit the mixture in space-hypertime with periods + [T] → RMSD
        keep T while the RMSD falls; else stop
    return the best model

Everything that is summed over bins (volumes, histograms, residuals, RMSD)
runs over the observed domain only (`Domain`), so unobserved time teaches
nothing. Bins are real time; what goes onto the circles (detections, bin
centres, the period search's times) is the site's wall-clock time
(`Domain.tz`), and the model keeps that clock (`WhyteModel.clock_tz`). The
disc expansion is never materialised for the mixture: the disc's
covariance enters the EM (em.py); histograms spread each detection over the
disc stencil.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
from threadpoolctl import threadpool_limits

from whyte.query.model import WhyteModel, check_unix_seconds
from whyte.query.watch import WATCH_BIN_S, DailyWatch
from whyte.trainer.clustering import (
    FitData,
    fit_from,
    predicted_histogram,
    prepare,
    with_layer,
    with_levels,
)
from whyte.trainer.domain import DAY_S, Domain, merge_spans, near_mask
from whyte.trainer.em import Mixture
from whyte.trainer.options import FitOptions
from whyte.trainer.periods import candidate_periods, shortlist, strongest_period
from whyte.trainer.select import select_structure, shifted_day_dispersion

Progress = Callable[[str], None] | None


def fit(
    t,
    x,
    y,
    weights=None,
    domain: Domain | None = None,
    options: FitOptions | None = None,
    progress: Progress = None,
) -> WhyteModel:
    """Fit a warped-hypertime model to detections (t Unix s, x, y m, optional weights).

    `domain` says where and when was observed (default: estimated from the
    data). `progress`, if given, receives one line of text per step.
    """
    # The EM's matrix products are n × d by d × d with d <= 10: BLAS threads
    # only fight (measured 3.5x slower with two threads on two busy cores).
    with threadpool_limits(limits=1, user_api="blas"):
        return _fit(t, x, y, weights, domain, options or FitOptions(), progress)


def _fit(t, x, y, weights, domain, opt: FitOptions, progress: Progress) -> WhyteModel:
    started = time.perf_counter()
    t, x, y, w = validate_detections(t, x, y, weights)
    if domain is None:
        domain = Domain.from_data(t, x, y)
    domain = with_space(domain, x, y, opt)
    data = prepare(t, x, y, w, domain, opt)
    selection, record, start, dispersion = None, None, None, {}
    if opt.select:
        opt, record, start, dispersion = select_structure(t, x, y, w, domain, opt, progress)
    data = replace(data, half_life_s=opt.half_life_s)
    k = opt.clusters
    if k is None:
        k, selection = choose_clusters(t, x, y, w, domain, opt, progress)
    model = search(data, int(k), opt, progress, start)
    if opt.weekday_levels:
        model = with_levels(model, data)
    if opt.spatial_prior > 0:
        model = with_layer(model, data, opt.spatial_prior)
    watched = data.domain.wall_clock.local(data.domain.counted)  # hours of the site's day
    model = model.with_watch(DailyWatch.from_spans(watched, WATCH_BIN_S))
    if record is not None and not record["folds"]:  # one observed day: no later day held out
        dispersion = shifted_day_dispersion(model, t, x, y, w, domain, opt)
    meta = dict(model.metadata)
    meta["fit_s"] = round(time.perf_counter() - started, 3)
    if selection is not None:
        meta["k_scores"] = selection
    if record is not None:
        meta["selection"] = record
    meta.update(dispersion)  # the answers' intervals (trainer/dispersion.py)
    return model.with_metadata(meta)


def validate_detections(t, x, y, weights=None):
    """Float arrays (t, x, y, w); clear ValueErrors for bad input."""
    arrays = []
    for name, a in (("t", t), ("x", x), ("y", y)):
        try:
            arr = np.asarray(a, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be numeric") from None
        if arr.ndim != 1:
            raise ValueError(f"{name} must be 1-dimensional, got shape {arr.shape}")
        arrays.append(arr)
    t, x, y = arrays
    if not (t.size == x.size == y.size):
        raise ValueError(f"t, x, y must have the same length, got {t.size}, {x.size}, {y.size}")
    if t.size == 0:
        raise ValueError("no detections to fit")
    for name, arr in (("t", t), ("x", x), ("y", y)):
        bad = ~np.isfinite(arr)
        if bad.any():
            raise ValueError(
                f"{name} has {int(bad.sum())} non-finite values (NaN or inf), "
                f"first at index {int(np.argmax(bad))}"
            )
    check_unix_seconds(t)
    if weights is None:
        w = np.ones(t.size)
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != t.shape:
            raise ValueError(f"weights must have the shape of t {t.shape}, got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError("weights must be finite")
        if np.any(w < 0):
            raise ValueError(f"weights must be >= 0, got {int((w < 0).sum())} negative")
        if not w.sum() > 0:
            raise ValueError("weights sum to zero: nothing to fit")
    return t, x, y, w


def search(
    data: FitData, k: int, opt: FitOptions, progress: Progress = None, start: Mixture | None = None
) -> WhyteModel:
    """The iterative period search; returns the model with the lowest RMSD.

    With fixed periods, `start` (the selection's winner on its newest fold, of
    k components and these periods) is the EM's warm start.
    """
    say = progress or (lambda _line: None)
    if opt.periods_s is not None:
        model, rmsd, _, _ = fit_from(data, tuple(opt.periods_s), k, opt, start)
        say(f"fixed periods {_hours(opt.periods_s)}: RMSD {rmsd:.4g}")
        return _annotate(model, data, k, opt, [], [rmsd], list(opt.periods_s))
    span = data.domain.span
    candidates = candidate_periods(opt.min_period_s, opt.max_period_s, span[1] - span[0])
    periods: list[float] = []
    best, best_rmsd, residual = fit_periods(data, (), k, opt)
    say(f"static model, {k} clusters: RMSD {best_rmsd:.4g}")
    tried, rmsds = [], [best_rmsd]
    while len(periods) < opt.max_periods:
        period = _next_period(data, residual, candidates, periods, k, opt, say)
        if period is None:
            break
        model, rmsd, res_new = fit_periods(data, (*periods, period), k, opt)
        tried.append(period)
        rmsds.append(rmsd)
        better = rmsd < best_rmsd
        say(
            f"period {period / 3600:.4g} h: RMSD {rmsd:.4g} "
            f"({'kept' if better else 'rejected, stop'})"
        )
        if not better:
            break
        periods.append(period)
        best, best_rmsd, residual = model, rmsd, res_new
    return _annotate(best, data, k, opt, tried, rmsds, periods)


def _next_period(data, residual, candidates, periods, k, opt, say) -> float | None:
    """The strongest unused period; with screening, the shortlisted one of lowest RMSD."""
    if opt.screen <= 0:
        return strongest_period(data.tc_wall, residual, data.frac, candidates, periods)[0]
    picks = shortlist(data.tc_wall, residual, data.frac, candidates, periods, opt.screen)
    if len(picks) <= 1:
        return picks[0] if picks else None
    scores = {p: fit_periods(data, (*periods, p), k, opt, quick=True)[1] for p in picks}
    say("screened " + ", ".join(f"{p / 3600:.4g} h (RMSD {r:.4g})" for p, r in scores.items()))
    return min(scores, key=scores.get)


def fit_periods(
    data: FitData, periods: tuple[float, ...], k: int, opt: FitOptions, quick: bool = False
) -> tuple[WhyteModel, float, np.ndarray]:
    """One clustering step: mixture in space-hypertime, weights over the domain.

    Each of `n_init` starts converges on the subsample; the start whose
    model has the lowest RMSD (the algorithm's own criterion, eq. 6) is
    refined on all detections. Returns the model, its RMSD over the observed
    bins (root of the mean square) and the residual model − data per time
    bin. `quick` stops before the refinement (for screening candidates).
    """
    return fit_from(data, periods, k, opt, quick=quick)[:3]


def holdout_rmsd(model: WhyteModel, data: FitData) -> float:
    diff = (predicted_histogram(model, data) - data.hist) * data.inside
    return float(np.sqrt(np.sum(diff * diff) / max(1, data.tc.size * int(data.inside.sum()))))


def choose_clusters(
    t, x, y, w, domain: Domain, opt: FitOptions, progress: Progress = None
) -> tuple[int, dict]:
    """Pick the cluster count with the lowest RMSD on held-out data.

    With two or more observed days, every fourth day (at least one) is held
    out. With one day, Poisson thinning: each detection goes to one of two
    halves at random; both halves are independent Poisson samples of the
    same half-rate process, so a model fitted on one is scored on the other.
    """
    say = progress or (lambda _line: None)
    clock = domain.wall_clock
    day_of = np.floor(clock.local(t) / DAY_S)  # local days, from wall-clock midnight
    days = np.unique(day_of)
    rng = np.random.default_rng(opt.seed)
    if days.size >= 2:
        held = days[3::4] if days.size >= 4 else days[-1:]
        held_spans = np.column_stack([clock.utc(held * DAY_S), clock.utc((held + 1) * DAY_S)])
        test_mask = np.isin(day_of, held)
        train_dom = domain.within(_complement(held_spans, domain.span))
        test_dom = domain.within(held_spans)
        train = (t[~test_mask], x[~test_mask], y[~test_mask], w[~test_mask], train_dom)
        test = (t[test_mask], x[test_mask], y[test_mask], w[test_mask], test_dom)
        how = f"held-out days {len(held)} of {days.size}"
    else:
        half = _thin(w, rng)
        train = (t, x, y, half, domain)
        test = (t, x, y, w - half, domain)
        how = "Poisson thinning (one day)"
    sub = replace(opt, clusters=None)
    train_data = prepare(*train[:4], train[4], sub)
    test_data = prepare(*test[:4], test[4], sub)
    scores = {}
    lo, hi = opt.cluster_range
    for k in range(lo, hi + 1):
        if k > train_data.w.size:
            break
        model = search(train_data, k, sub)
        scores[k] = holdout_rmsd(model, test_data)
        say(f"{k} clusters: held-out RMSD {scores[k]:.4g} ({how})")
    best = min(scores, key=scores.get)
    return best, {str(k): round(v, 6) for k, v in scores.items()}


# -- helpers ------------------------------------------------------------------
def with_space(domain: Domain, x, y, opt: FitOptions) -> Domain:
    """Add a cell mask near detections when asked and the domain has none."""
    if opt.space != "data" or domain.space_mask is not None:
        return domain
    cell = min(0.25, opt.cell_m)
    mask = near_mask(x, y, domain.bounds, 1.0, cell)
    return domain.with_space(mask, cell)


def _annotate(model, data, k, opt, tried, rmsds, periods) -> WhyteModel:
    meta = {
        "clusters": k,
        "periods_s": [float(p) for p in periods],
        "tried_s": [float(p) for p in tried],
        "rmsd": [round(float(r), 6) for r in rmsds],
        "n": round(float(data.w.sum()), 3),
        "dropped": round(data.dropped, 3),
        "loglik": model.metadata.get("loglik"),
        "init": opt.init,
        "disc_m": opt.disc_diameter_m,
        "coverage": data.domain.summary(),
    }
    return model.with_metadata(meta)


def _complement(spans, span) -> np.ndarray:
    from whyte.trainer.domain import subtract_spans

    return subtract_spans([span], merge_spans(spans))


def _thin(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Binomial thinning: integer weights split binomially, others by a fair coin."""
    whole = np.isclose(w, np.round(w))
    half = np.where(rng.random(w.size) < 0.5, w, 0.0)
    half[whole] = rng.binomial(np.round(w[whole]).astype(np.int64), 0.5)
    return half


def _hours(periods) -> str:
    return "[" + ", ".join(f"{p / 3600:.4g} h" for p in periods) + "]"
