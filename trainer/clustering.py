"""One clustering step of the fit: a given structure fitted to prepared data.

`prepare` lays detections on the observed bins of their domain (`FitData`);
`fit_from` fits a mixture of k components in the space-hypertime of given
periods, its weights α_j = m_j / v_j over the observed domain (eq. 7, 8),
its RMSD (eq. 6) and residual per time bin; `predicted_histogram` is a
model's counts on held-out bins. The period search (`fit.py`) and the
structure selection (`select.py`) both run these steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from whyte.core.local_days import weekday_of
from whyte.query.disc import disc_covariance, disc_stencil
from whyte.query.levels import MAX_LEVEL, MIN_LEVEL, WeekdayLevels
from whyte.query.model import WhyteModel, project_time
from whyte.trainer.domain import DAY_S, Domain
from whyte.trainer.em import Mixture, extend, fit_mixture, poisson_refine, posteriors, refine
from whyte.trainer.options import FitOptions
from whyte.trainer.spatial import fit_layer

KEEP_MEMBERSHIPS = 1 << 24  # grid values (128 MiB) up to which one pass serves α and the RMSD
LEVEL_PRIOR = 30.0  # detections: a weekday seen this little stays near the mixture's level


@dataclass
class FitData:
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
    half_life_s: float = 0.0  # >0: the kernels' fit weighs older days less (`recency`)

    def recency(self, t: np.ndarray, weekly: bool = False) -> np.ndarray:
        """Each time's weight in the kernels' fit: 2^(-age / half_life_s), the age counted
        back from the end of the domain (all 1 without a half-life).

        Only where and when people come (the kernels: EM) follows the newest
        days; how many (α_j = m_j / v_j, eq. 7-8) still counts every day alike,
        so the volumes are not forgotten with the shape. (Weighting α too let a
        daily model's level follow the last, nearly empty weekend.) `weekly`
        (a model with the week): each weekday keeps its share of the fit, the
        newest of its days counting most, so the kernels' weekly phases are
        not pulled to the newest weekdays. The Poisson refinement fits kernels
        and α together: it weighs the detections and the exposure alike, so
        its α stay rates.
        """
        if self.half_life_s <= 0:
            return np.ones_like(t)
        weights = np.exp2(-(self.domain.span[1] - t) / self.half_life_s)
        if not weekly:
            return weights
        per_bin = np.exp2(-(self.domain.span[1] - self.tc) / self.half_life_s)
        day_of_bin = weekday_of(self.tc_wall)
        exposure = np.bincount(day_of_bin, weights=self.frac, minlength=7)
        weighted = np.bincount(day_of_bin, weights=self.frac * per_bin, minlength=7)
        mean = np.where(exposure > 0, weighted / np.maximum(exposure, 1e-300), 1.0)
        return weights / mean[weekday_of(self.domain.wall_clock.local(t))]


def prepare(t, x, y, w, domain: Domain, opt: FitOptions) -> FitData:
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
    return FitData(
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


def fit_from(
    data: FitData,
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
    em_w = data.w * data.recency(data.t, weekly=has_week(periods))
    d = z.shape[1]
    extra = np.zeros((d, d))
    extra[0, 0] = extra[1, 1] = disc_covariance(opt.disc_diameter_m)
    floor = hypertime_floor(periods, opt.bin_s, opt.time_floor_s)
    em_opt = dict(
        extra_cov=extra, floor=floor, max_iter=opt.max_iter, tol=opt.tol, reg_covar=opt.reg_covar
    )
    if start is not None:
        mix = extend(z, em_w, start, seed=opt.seed, subsample=opt.subsample, **em_opt)
        best = (*_assemble(data, z, mix, periods, extra, opt), mix)
    else:
        best = None
        for attempt in range(1 if quick else opt.n_init):
            mix = fit_mixture(
                z,
                em_w,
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
        mix = refine(z, em_w, mix, **em_opt)
    model, rmsd, residual = _assemble(data, z, mix, periods, extra, opt)
    if opt.poisson_iter <= 0:
        return model, rmsd, residual, mix
    zb, fb = _domain_points(data, periods)
    zp, wp = _poisson_sample(z, em_w, opt)
    span = data.domain.span
    probe = np.arange(span[0], span[1] + 14 * DAY_S, 0.5 * opt.bin_s)  # two weeks past the end
    means, covs, alpha, _ = poisson_refine(
        zp,
        wp,
        zb,
        fb,
        model.means_,
        model.covariances_,
        model.alphas_,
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


def _domain_points(data: FitData, periods) -> tuple[np.ndarray, np.ndarray]:
    """Space-hypertime centres of the observed bins and their covered fractions."""
    gx, gy = np.meshgrid(data.xc, data.yc, indexing="ij")
    xs, ys = gx[data.inside], gy[data.inside]
    k = data.tc.size
    zb = np.column_stack(
        [np.tile(xs, k), np.tile(ys, k), project_time(np.repeat(data.tc_wall, xs.size), periods)]
    )
    return zb, np.repeat(data.frac * data.recency(data.tc, has_week(periods)), xs.size)


def _assemble(data: FitData, z, mix, periods, extra, opt: FitOptions, given=None):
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
            dens = np.tensordot(model.alphas_, kept[i], axes=1)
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


def predicted_histogram(model: WhyteModel, data: FitData) -> np.ndarray:
    """Model counts on the data's observed bins (K, nx, ny), zero outside the domain."""
    pred = model.grid_density(data.xc, data.yc, data.tc) * data.frac[:, None, None]
    return pred * data.inside


def with_layer(model: WhyteModel, data: FitData, prior: float) -> WhyteModel:
    """The model with a spatial layer fitted on the data's watch (trainer/spatial.py)."""
    observed = np.sum(data.hist * data.inside, axis=0)
    predicted = np.sum(predicted_histogram(model.with_spatial(None), data), axis=0)
    origin = (data.domain.bounds[0], data.domain.bounds[2])  # the cell grid's corner
    layer = fit_layer(observed, predicted, data.inside, origin, model.cell_m, prior)
    return model.with_spatial(layer)


def with_levels(model: WhyteModel, data: FitData) -> WhyteModel:
    """The model with a level per weekday fitted on the data's watch (query/levels.py).

    With the observed counts y_d and the mixture's predicted counts μ_d over
    the watched bins of weekday d and a Gamma(a, a) prior on the level (mean
    1: the mixture is right unless the data say otherwise), the posterior
    mean is (y_d + a) / (μ_d + a); a weekday never watched keeps 1, and a
    level is clipped to the range a snapshot holds (a weekday the mixture
    misses entirely cannot be repaired by its level alone).
    """
    day = weekday_of(data.tc_wall)
    observed = np.bincount(day, weights=np.sum(data.hist * data.inside, axis=(1, 2)), minlength=7)
    unlevelled = model.with_levels(None)  # the levels go on top of everything else
    predicted = np.bincount(
        day, weights=np.sum(predicted_histogram(unlevelled, data), axis=(1, 2)), minlength=7
    )
    levels = (observed + LEVEL_PRIOR) / (predicted + LEVEL_PRIOR)
    return model.with_levels(WeekdayLevels(np.clip(levels, MIN_LEVEL, MAX_LEVEL)))


def has_week(periods) -> bool:
    """True if the periods reach beyond a day: the model tells weekdays apart (recency then
    keeps each weekday's share, `FitData.recency`)."""
    return bool(periods) and max(periods) > DAY_S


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


def _time_chunks(data: FitData, budget: int = 1 << 22):
    per_bin = max(1, data.xc.size * data.yc.size * 3)
    step = max(1, budget // per_bin)
    for lo in range(0, data.tc.size, step):
        yield slice(lo, lo + step)
