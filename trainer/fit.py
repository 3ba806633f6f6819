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
from dataclasses import dataclass, replace

import numpy as np
from threadpoolctl import threadpool_limits

from whyte.core.settings import ModelSettings
from whyte.query.disc import DEFAULT_POINTS, disc_covariance, disc_stencil
from whyte.query.model import WhyteModel, project_time
from whyte.query.watch import WATCH_BIN_S, DailyWatch
from whyte.trainer.domain import DAY_S, Domain, _near_mask, merge_spans
from whyte.trainer.em import (
    INITS,
    Mixture,
    extend,
    fit_mixture,
    poisson_refine,
    posteriors,
    refine,
)
from whyte.trainer.periods import candidate_periods, shortlist, strongest_period
from whyte.trainer.select import STAGES, Tools, select_structure
from whyte.trainer.spatial import fit_layer

Progress = Callable[[str], None] | None
KEEP_MEMBERSHIPS = 1 << 24  # grid values (128 MiB) up to which one pass serves α and the RMSD
_MODEL = ModelSettings()  # the `[model]` defaults: one source for the settings and the fit


@dataclass(frozen=True)
class FitOptions:
    """Hyper-parameters of `fit` (defaults suit people in buildings); those that are settings
    take their defaults from the `[model]` section's."""

    clusters: int | None = _MODEL.clusters or None  # None: choose on held-out days (cluster_range)
    cluster_range: tuple[int, int] = (1, 6)
    min_period_s: float = _MODEL.min_period_s
    max_period_s: float = _MODEL.max_period_s
    max_periods: int = _MODEL.max_periods
    screen: int = 0  # >0: shortlist this many per ranking and pick by RMSD (slower)
    periods_s: tuple[float, ...] | None = None  # fixed periods: no search
    offer_periods_s: tuple[float, ...] = ()  # further periods the selection tries (e.g. shifts)
    disc_diameter_m: float = _MODEL.disc_diameter_m
    stencil_points: int = DEFAULT_POINTS
    init: str = _MODEL.init
    n_init: int = 3  # starts per step; the lowest training RMSD wins
    cell_m: float = _MODEL.cell_m
    bin_s: float = _MODEL.bin_s
    seed: int = _MODEL.seed
    max_iter: int = 300
    tol: float = 1e-5
    reg_covar: float = 1e-6
    subsample: int | None = 20_000
    refine_iter: int = (
        50  # EM iterations on all detections after the subsample (not before poisson_iter)
    )
    poisson_iter: int = 0  # Poisson-likelihood iterations over the observed domain (em.py)
    space: str = "data"  # "data": cells near detections; "bounds": the whole rectangle
    time_floor_s: float = 0.0  # temporal smoothing floor: least spread of a kernel in time, s
    spatial_prior: float = 0.0  # >0: a per-cell spatial layer of this Gamma prior (spatial.py)
    shift_folds_s: tuple[float, ...] = (3600.0, -3600.0)  # the selection's shifted test days
    select: bool = _MODEL.select  # choose the structure by forward validation (select.py)
    select_budget_s: float = _MODEL.select_budget_s  # wall-time bound of that search
    select_stages: tuple[str, ...] = STAGES  # what it varies

    def __post_init__(self) -> None:
        if self.clusters is not None and (
            isinstance(self.clusters, bool)
            or int(self.clusters) != self.clusters
            or self.clusters < 1
        ):
            raise ValueError(f"clusters must be a positive integer or None, got {self.clusters!r}")
        lo, hi = self.cluster_range
        if not 1 <= lo <= hi:
            raise ValueError(
                f"cluster_range must be (lo, hi) with 1 <= lo <= hi, got {self.cluster_range!r}"
            )
        if not 0 < self.min_period_s <= self.max_period_s:
            raise ValueError("need 0 < min_period_s <= max_period_s")
        if self.screen < 0:
            raise ValueError("screen must be >= 0")
        if self.max_periods < 0:
            raise ValueError("max_periods must be >= 0")
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
        if self.space not in ("data", "bounds"):
            raise ValueError(f"space must be 'data' or 'bounds', got {self.space!r}")
        for name in ("cell_m", "bin_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not (np.isfinite(self.disc_diameter_m) and self.disc_diameter_m >= 0):
            raise ValueError("disc_diameter_m must be >= 0")
        if not (np.isfinite(self.time_floor_s) and self.time_floor_s >= 0):
            raise ValueError("time_floor_s must be >= 0")
        if not self.select_budget_s > 0:
            raise ValueError("select_budget_s must be > 0")
        if not (np.isfinite(self.spatial_prior) and self.spatial_prior >= 0):
            raise ValueError("spatial_prior must be >= 0")
        if not all(np.isfinite(s) and s != 0 for s in self.shift_folds_s):
            raise ValueError("shift_folds_s must be finite and non-zero")
        unknown = set(self.select_stages) - set(STAGES)
        if unknown:
            raise ValueError(f"select_stages: unknown stage(s) {sorted(unknown)}")
        if self.periods_s is not None and any(not p > 0 for p in self.periods_s):
            raise ValueError("periods_s must all be > 0")


@dataclass
class _Data:
    """A training (or held-out) set laid on its observed bins."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    w: np.ndarray
    domain: Domain
    tc: np.ndarray  # (K,) time-bin centres
    t_wall: np.ndarray  # wall-clock seconds of t: what is projected
    tc_wall: np.ndarray  # (K,) wall-clock seconds of the bin centres
    frac: np.ndarray  # (K,) covered fraction of each bin
    xc: np.ndarray
    yc: np.ndarray
    inside: np.ndarray  # (nx, ny) cells in the spatial domain
    hist: np.ndarray  # (K, nx, ny) expanded detections per bin
    dropped: float  # weight outside the domain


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
    domain = _with_space(domain, x, y, opt)
    data = prepare(t, x, y, w, domain, opt)
    selection, record, start, dispersion = None, None, None, None
    if opt.select:
        tools = Tools(prepare, fit_from, predicted_histogram, with_layer)
        opt, record, start, dispersion = select_structure(t, x, y, w, domain, opt, tools, progress)
    k = opt.clusters
    if k is None:
        k, selection = choose_clusters(t, x, y, w, domain, opt, progress)
    model = search(data, int(k), opt, progress, start)
    if opt.spatial_prior > 0:
        model = with_layer(model, data, opt.spatial_prior)
    watched = data.domain.wall_clock.local(data.domain.counted)  # hours of the site's day
    model = model.with_watch(DailyWatch.from_spans(watched, WATCH_BIN_S))
    meta = dict(model.metadata)
    meta["fit_s"] = round(time.perf_counter() - started, 3)
    if selection is not None:
        meta["k_scores"] = selection
    if record is not None:
        meta["selection"] = record
    if dispersion is not None:
        meta["dispersion"] = dispersion  # the answers' intervals (trainer/dispersion.py)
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


def prepare(t, x, y, w, domain: Domain, opt: FitOptions) -> _Data:
    """Keep the detections inside the domain and histogram them over its bins."""
    keep = domain.contains_time(t) & domain.in_space(x, y) & (w > 0)
    dropped = float(w[~keep].sum())
    t, x, y, w = t[keep], x[keep], y[keep], w[keep]
    if w.sum() <= 0:
        raise ValueError("no detection falls inside the observed domain")
    tc, frac = domain.time_bins(opt.bin_s)
    xe, ye, inside = domain.cells(opt.cell_m)
    hist = _histogram(t, x, y, w, tc, xe, ye, opt)
    clock = domain.wall_clock
    return _Data(
        t,
        x,
        y,
        w,
        domain,
        tc,
        clock.local(t),
        clock.local(tc),
        frac,
        0.5 * (xe[:-1] + xe[1:]),
        0.5 * (ye[:-1] + ye[1:]),
        inside,
        hist,
        dropped,
    )


def search(
    data: _Data, k: int, opt: FitOptions, progress: Progress = None, start: Mixture | None = None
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
    data: _Data, periods: tuple[float, ...], k: int, opt: FitOptions, quick: bool = False
) -> tuple[WhyteModel, float, np.ndarray]:
    """One clustering step: mixture in space-hypertime, weights over the domain.

    Each of `n_init` starts converges on the subsample; the start whose
    model has the lowest RMSD (the algorithm's own criterion, eq. 6) is
    refined on all detections. Returns the model, its RMSD over the observed
    bins (root of the mean square) and the residual model − data per time
    bin. `quick` stops before the refinement (for screening candidates).
    """
    return fit_from(data, periods, k, opt, quick=quick)[:3]


def fit_from(
    data: _Data,
    periods: tuple[float, ...],
    k: int,
    opt: FitOptions,
    start: Mixture | None = None,
    quick: bool = False,
) -> tuple[WhyteModel, float, np.ndarray, Mixture]:
    """`fit_periods`, also returning the EM mixture, and warm-started from `start` if given:
    a mixture of k components fitted on a prefix of these periods (em.extend), in place of
    the `n_init` seeded starts."""
    z = np.column_stack([data.x, data.y, project_time(data.t_wall, periods)])
    d = z.shape[1]
    extra = np.zeros((d, d))
    extra[0, 0] = extra[1, 1] = disc_covariance(opt.disc_diameter_m)
    floor = hypertime_floor(periods, opt.bin_s, opt.time_floor_s)
    em_opt = dict(
        extra_cov=extra, floor=floor, max_iter=opt.max_iter, tol=opt.tol, reg_covar=opt.reg_covar
    )
    if start is not None:
        mix = extend(z, data.w, start, seed=opt.seed, subsample=opt.subsample, **em_opt)
        best = (*_assemble(data, z, mix, periods, extra, opt), mix)
    else:
        best = None
        for attempt in range(1 if quick else opt.n_init):
            mix = fit_mixture(
                z,
                data.w,
                k,
                init=opt.init,
                seed=opt.seed + 7919 * attempt,
                n_init=1,
                subsample=opt.subsample,
                refine_iter=0,
                **em_opt,
            )
            scored = (*_assemble(data, z, mix, periods, extra, opt), mix)
            if best is None or scored[1] < best[1]:
                best = scored
    if quick:
        return best
    mix = best[3]
    # The Poisson refinement refits the kernels on its own sample of `subsample`
    # detections: EM-polishing them on all detections first only costs time.
    if opt.poisson_iter <= 0 and opt.subsample is not None and data.w.size > opt.subsample:
        em_opt["max_iter"] = opt.refine_iter
        mix = refine(z, data.w, mix, **em_opt)
    model, rmsd, residual = _assemble(data, z, mix, periods, extra, opt)
    if opt.poisson_iter <= 0:
        return model, rmsd, residual, mix
    zb, fb = _domain_points(data, periods)
    zp, wp = _poisson_sample(z, data.w, opt)
    span = data.domain.span
    probe = np.arange(span[0], span[1] + 14 * DAY_S, 0.5 * opt.bin_s)  # two weeks past the end
    means, covs, alpha, _ = poisson_refine(
        zp,
        wp,
        zb,
        fb,
        model.means,
        model.covariances,
        model.alpha,
        extra_cov=extra,
        iters=opt.poisson_iter,
        seen_h=project_time(data.tc_wall, periods),
        probe_h=project_time(data.domain.wall_clock.local(probe), periods),
    )
    return (*_assemble(data, z, mix, periods, extra, opt, (means, covs, alpha)), mix)


def _poisson_sample(z: np.ndarray, w: np.ndarray, opt: FitOptions):
    """The detections the Poisson refinement sees: a weighted sample of `subsample` of them.

    Its Newton steps touch every point many times (line search), which on
    290,000 detections took a minute; the EM's subsample size carries the
    same information for a few kernels' moments.
    """
    if opt.subsample is None or w.size <= opt.subsample:
        return z, w
    rng = np.random.default_rng(opt.seed + 15_485_863)
    pick = rng.choice(w.size, size=opt.subsample, replace=False, p=w / w.sum())
    return z[pick], np.full(opt.subsample, w.sum() / opt.subsample)


def _domain_points(data: _Data, periods) -> tuple[np.ndarray, np.ndarray]:
    """Space-hypertime centres of the observed bins and their covered fractions."""
    gx, gy = np.meshgrid(data.xc, data.yc, indexing="ij")
    xs, ys = gx[data.inside], gy[data.inside]
    k = data.tc.size
    zb = np.column_stack(
        [np.tile(xs, k), np.tile(ys, k), project_time(np.repeat(data.tc_wall, xs.size), periods)]
    )
    return zb, np.repeat(data.frac, xs.size)


def _assemble(data: _Data, z, mix, periods, extra, opt: FitOptions, given=None):
    """Weights α_j = m_j / v_j over the observed domain, then RMSD and residual.

    `given` = (means, covariances, alpha) from the Poisson refinement, whose
    α already are m_j / v_j with the intensity's own posteriors.
    """
    meta = {"loglik": round(float(mix.loglik), 6)}
    clock = data.domain.tz
    kept: list[np.ndarray] = []  # the memberships, when small enough to keep for the RMSD
    if given is not None:
        model = WhyteModel(periods, *given, opt.cell_m, opt.bin_s, meta, clock_tz=clock)
    else:
        k = mix.means.shape[0]
        mass = data.w @ posteriors(z, mix, extra)  # m_j (eq. 7)
        unit = WhyteModel(
            periods, mix.means, mix.covariances, np.ones(k), opt.cell_m, opt.bin_s, clock_tz=clock
        )
        keep = k * data.tc.size * data.inside.size <= KEEP_MEMBERSHIPS
        volume = np.zeros(k)
        for sl in _time_chunks(data):
            u = unit.component_grid(data.xc, data.yc, data.tc[sl])
            cover = (data.frac[sl, None, None] * data.inside).ravel()
            volume += u.reshape(k, -1) @ cover  # v_j (eq. 8)
            if keep:
                kept.append(u)
        alpha = np.where(volume > 0, mass / np.maximum(volume, 1e-300), 0.0)
        model = WhyteModel(
            periods, mix.means, mix.covariances, alpha, opt.cell_m, opt.bin_s, meta, clock_tz=clock
        )
    sq, residual = 0.0, np.empty(data.tc.size)
    for i, sl in enumerate(_time_chunks(data)):
        if kept:
            dens = np.tensordot(model.alpha, kept[i], axes=1)
        else:
            dens = model.grid_density(data.xc, data.yc, data.tc[sl])
        diff = (dens * data.frac[sl, None, None] - data.hist[sl]) * data.inside
        sq += float(np.sum(diff * diff))
        residual[sl] = diff.sum(axis=(1, 2))
    rmsd = float(np.sqrt(sq / max(1, data.tc.size * int(data.inside.sum()))))
    return model, rmsd, residual


def hypertime_floor(periods, bin_s: float, time_floor_s: float = 0.0) -> np.ndarray:
    """Per-axis variance floor: no kernel narrower in phase than half a time bin.

    Hypertime points lie on circles, so a component can shrink across its
    circle without limit and the likelihood grows without bound; a phase
    resolution of half a bin (2π · bin_s / 2T per period) is all the data
    can tell anyway. Space needs no floor: the disc kernel is one.
    `time_floor_s` (the smoothing floor of the structure selection) raises
    it to a spread of that many seconds, 2π · time_floor_s / T in phase:
    a crowd that comes an hour later on another day still finds a kernel.
    """
    spread_s = max(0.5 * bin_s, time_floor_s)
    floor = [0.0, 0.0]
    for period in periods:
        floor += [(2 * np.pi * spread_s / period) ** 2] * 2
    return np.asarray(floor)


def predicted_histogram(model: WhyteModel, data: _Data) -> np.ndarray:
    """Model counts on the data's observed bins (K, nx, ny), zero outside the domain."""
    pred = model.grid_density(data.xc, data.yc, data.tc) * data.frac[:, None, None]
    return pred * data.inside


def with_layer(model: WhyteModel, data: _Data, prior: float) -> WhyteModel:
    """The model with a spatial layer fitted on the data's watch (trainer/spatial.py)."""
    observed = np.sum(data.hist * data.inside, axis=0)
    predicted = np.sum(predicted_histogram(model.with_spatial(None), data), axis=0)
    origin = (data.domain.bounds[0], data.domain.bounds[2])  # the cell grid's corner
    layer = fit_layer(observed, predicted, data.inside, origin, model.cell_m, prior)
    return model.with_spatial(layer)


def holdout_rmsd(model: WhyteModel, data: _Data) -> float:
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
def _histogram(t, x, y, w, tc, xe, ye, opt: FitOptions) -> np.ndarray:
    """Weight of the expanded detections in each (time bin, cell)."""
    nk, nx, ny = tc.size, xe.size - 1, ye.size - 1
    bin_id = np.floor(tc / opt.bin_s).astype(np.int64)
    det_id = np.floor(t / opt.bin_s).astype(np.int64)
    k = np.searchsorted(bin_id, det_id)
    ok_t = (k < nk) & (bin_id[np.minimum(k, nk - 1)] == det_id)
    dx, dy = disc_stencil(opt.disc_diameter_m, opt.stencil_points)
    hist = np.zeros(nk * nx * ny)
    share = w / dx.size
    for ox, oy in zip(dx, dy, strict=True):
        i = np.floor((x + ox - xe[0]) / opt.cell_m).astype(np.int64)
        j = np.floor((y + oy - ye[0]) / opt.cell_m).astype(np.int64)
        ok = ok_t & (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        flat = (k[ok] * nx + i[ok]) * ny + j[ok]
        hist += np.bincount(flat, weights=share[ok], minlength=hist.size)
    return hist.reshape(nk, nx, ny)


def _time_chunks(data: _Data, budget: int = 1 << 22):
    per_bin = max(1, data.xc.size * data.yc.size * 3)
    step = max(1, budget // per_bin)
    for lo in range(0, data.tc.size, step):
        yield slice(lo, lo + step)


def _with_space(domain: Domain, x, y, opt: FitOptions) -> Domain:
    """Add a cell mask near detections when asked and the domain has none."""
    if opt.space != "data" or domain.space_mask is not None:
        return domain
    cell = min(0.25, opt.cell_m)
    mask = _near_mask(x, y, domain.bounds, 1.0, cell)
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
