"""Weighted EM for Gaussian mixtures with full covariances and a known extra kernel.

scikit-learn's GaussianMixture takes no sample weights, and whyte needs them:
aggregated counts, binned compression, and the disc expansion all give each
point a weight. This is a vectorised numpy EM (log-sum-exp E-step, covariance
floor) with one addition: each point may stand for a kernel of known
covariance D around it (the 0.5 m disc of a person). The M-step then adds D to
every covariance (the second moment of the materialised disc points), and the
E-step uses the expected log-density over the kernel,
log N(z; μ, Σ) − ½ tr(Σ⁻¹ D), which is what EM on the materialised points
computes to first order (responsibilities constant across a disc).

All work is done in standardised coordinates (each axis divided by its
weighted standard deviation), so the floor `reg_covar` and the seeding
distances do not depend on units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

INITS = ("poisson", "kmeans++")
CHUNK = 16_384  # points per block where one pass suffices (290,000 at once: 8x slower)


@dataclass(frozen=True)
class Mixture:
    weights: np.ndarray  # (c,) mixing proportions
    means: np.ndarray  # (c, d)
    covariances: np.ndarray  # (c, d, d), D included
    loglik: float  # weighted mean log-likelihood per unit weight
    n_iter: int
    converged: bool


def fit_mixture(
    z: np.ndarray,
    w: np.ndarray,
    k: int,
    *,
    init: str = "poisson",
    seed: int = 0,
    n_init: int = 1,
    extra_cov: np.ndarray | None = None,
    floor: np.ndarray | None = None,
    max_iter: int = 200,
    tol: float = 1e-5,
    reg_covar: float = 1e-6,
    subsample: int | None = 20_000,
    refine_iter: int = 50,
) -> Mixture:
    """Fit a k-component mixture to points z (n, d) with weights w (n,).

    With `subsample`, each start first runs to convergence on a weighted
    random subsample of that many points, the best start is then refined on
    all points for at most `refine_iter` iterations: the full data only
    polishes an already converged solution (with `refine_iter` 0 the loglik
    is the subsample's). `floor` (d,) is a per-axis
    variance added to every covariance (in the data's units), on top of the
    relative `reg_covar`.
    """
    z = np.asarray(z, dtype=float)
    w = np.asarray(w, dtype=float)
    n = z.shape[0]
    if init not in INITS:
        raise ValueError(f"init must be one of {INITS}, got {init!r}")
    if not 1 <= k <= n:
        raise ValueError(f"need 1 <= clusters <= points, got clusters={k} for {n} points")
    centre, scale, zs, ds, reg = _scaled(z, w, extra_cov, floor, reg_covar)
    rng = np.random.default_rng(seed)
    pick, work_w = _subsample(w, subsample, rng)
    work_z = zs if pick is None else zs[pick]
    work_f = _features(work_z)
    best = None
    for _ in range(max(1, n_init)):
        seeds = seed_means(work_z, work_w, k, init, rng)
        params = _m_step(work_f, work_w, _hard_resp(work_z, seeds).T, ds, reg)
        params, ll, it, ok = _em(work_f, work_w, params, ds, reg, max_iter, tol)
        if best is None or ll > best[1]:
            best = (params, ll, it, ok)
    params, ll, it, ok = best
    if pick is not None and refine_iter > 0:  # else the loglik is the subsample's
        params, ll, it2, ok = _em(_features(zs), w, params, ds, reg, refine_iter, tol)
        it += it2
    pi, mu, cov = params
    return Mixture(pi, centre + mu * scale, cov * np.outer(scale, scale), ll, it, ok)


def refine(
    z: np.ndarray,
    w: np.ndarray,
    start: Mixture,
    *,
    extra_cov=None,
    floor=None,
    max_iter: int = 50,
    tol: float = 1e-5,
    reg_covar: float = 1e-6,
) -> Mixture:
    """Continue EM on all points from a fitted mixture (same scaling as `fit_mixture`)."""
    z = np.asarray(z, dtype=float)
    w = np.asarray(w, dtype=float)
    centre, scale, zs, ds, reg = _scaled(z, w, extra_cov, floor, reg_covar)
    params = (
        start.weights,
        (start.means - centre) / scale,
        start.covariances / np.outer(scale, scale),
    )
    params, ll, it, ok = _em(_features(zs), w, params, ds, reg, max_iter, tol)
    pi, mu, cov = params
    return Mixture(pi, centre + mu * scale, cov * np.outer(scale, scale), ll, start.n_iter + it, ok)


def extend(
    z: np.ndarray,
    w: np.ndarray,
    start: Mixture,
    *,
    seed: int = 0,
    extra_cov: np.ndarray | None = None,
    floor: np.ndarray | None = None,
    max_iter: int = 200,
    tol: float = 1e-5,
    reg_covar: float = 1e-6,
    subsample: int | None = 20_000,
) -> Mixture:
    """Fit from a mixture fitted on the leading dimensions of z: a warm start.

    The start's responsibilities on its own dimensions give the first M-step
    in all of z's, then EM runs to convergence (on a weighted subsample as
    `fit_mixture`'s, whose loglik it reports). So a challenger with one more
    period, or another floor, starts from its incumbent's solution instead of
    from random seeds, and needs no second start.
    """
    z = np.asarray(z, dtype=float)
    w = np.asarray(w, dtype=float)
    d0 = start.means.shape[1]
    if d0 > z.shape[1]:
        raise ValueError(f"the start has {d0} dimensions, the points {z.shape[1]}")
    centre, scale, zs, ds, reg = _scaled(z, w, extra_cov, floor, reg_covar)
    pick, work_w = _subsample(w, subsample, np.random.default_rng(seed))
    work_raw = z if pick is None else z[pick]
    own = None if extra_cov is None else np.asarray(extra_cov)[:d0, :d0]
    resp = posteriors(work_raw[:, :d0], start, own).T
    work_f = _features(zs if pick is None else zs[pick])
    params = _m_step(work_f, work_w, resp, ds, reg)
    params, ll, it, ok = _em(work_f, work_w, params, ds, reg, max_iter, tol)
    pi, mu, cov = params
    return Mixture(pi, centre + mu * scale, cov * np.outer(scale, scale), ll, it, ok)


def resized(start: Mixture, k: int) -> Mixture:
    """A start of k components made from a fitted mixture, for `extend`.

    Fewer: the k heaviest, reweighted. More: the heaviest component is split
    in two along its widest axis, again and again: halves of its weight at
    μ ± ½√λ v (λ, v its largest eigenpair) with Σ − ¼λvvᵀ each, which keeps
    the pair's mean and covariance those of the component it replaces.
    """
    weights, means, covs = list(start.weights), list(start.means), list(start.covariances)
    if k < len(weights):
        keep = np.sort(np.argsort(weights)[::-1][:k])
        weights, means, covs = ([a[i] for i in keep] for a in (weights, means, covs))
    while len(weights) < k:
        j = int(np.argmax(weights))
        lam, vec = np.linalg.eigh(covs[j])
        offset = 0.5 * np.sqrt(lam[-1]) * vec[:, -1]
        half_cov = covs[j] - 0.25 * lam[-1] * np.outer(vec[:, -1], vec[:, -1])
        weights[j] /= 2
        weights.append(weights[j])
        means.append(means[j] + offset)
        means[j] = means[j] - offset
        covs[j] = half_cov
        covs.append(half_cov)
    w = np.asarray(weights)
    return Mixture(w / w.sum(), np.array(means), np.array(covs), start.loglik, 0, False)


def posteriors(z: np.ndarray, mix: Mixture, extra_cov: np.ndarray | None = None) -> np.ndarray:
    """Responsibilities (n, c) of each component for each point (same E-step as the fit)."""
    z = np.asarray(z, float)
    d = z.shape[1]
    centre, scale = _weighted_moments(z, np.ones(z.shape[0]))  # the features' precision
    ds = np.zeros((d, d)) if extra_cov is None else np.asarray(extra_cov)
    outer = np.outer(scale, scale)
    params = (mix.weights, (mix.means - centre) / scale, mix.covariances / outer)
    out = np.empty((z.shape[0], mix.means.shape[0]))
    for lo in range(0, z.shape[0], CHUNK):  # features of a chunk stay in cache
        part = _features((z[lo : lo + CHUNK] - centre) / scale)
        out[lo : lo + CHUNK] = np.exp(_e_step(part, params, ds / outer)[0]).T
    return out


def seed_means(
    z: np.ndarray, w: np.ndarray, k: int, init: str, rng: np.random.Generator
) -> np.ndarray:
    """Initial centres: k-means++ (scikit-learn) or the paper's Algorithm 1."""
    if init == "kmeans++":
        # Imported here: scikit-learn takes 0.9 s to import, most of a selection worker's start.
        from sklearn.cluster import kmeans_plusplus

        state = int(rng.integers(2**31 - 1))
        centres, _ = kmeans_plusplus(z, k, sample_weight=w, random_state=state)
        return centres
    return poisson_seeds(z, w, k, rng)


def poisson_seeds(
    z: np.ndarray, w: np.ndarray, k: int, rng: np.random.Generator, lam: int = 10
) -> np.ndarray:
    """Algorithm 1 of the paper: draw λk points, drop (λ−1)k redundant ones.

    Repeatedly find the closest pair and drop the one of the two whose summed
    distance to all remaining points is smaller (the more central one), so
    the k survivors are spread out but drawn where the data are dense.
    """
    m = min(lam * k, z.shape[0])
    pick = rng.choice(z.shape[0], size=m, replace=False, p=w / w.sum())
    pts = z[pick]
    dist = np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1))
    alive = np.ones(m, dtype=bool)
    for _ in range(m - k):
        sub = np.where(alive)[0]
        dd = dist[np.ix_(sub, sub)] + np.diag(np.full(sub.size, np.inf))
        a, b = np.unravel_index(np.argmin(dd), dd.shape)
        total = dist[np.ix_(sub, sub)].sum(axis=1)
        alive[sub[a] if total[a] < total[b] else sub[b]] = False
    return pts[alive]


# -- EM internals (standardised coordinates) ----------------------------------
def _features(z: np.ndarray) -> np.ndarray:
    """[z, z_k z_l for k <= l] as rows (d + d(d+1)/2, n): every component's log-density and
    every M-step moment is then one matrix product with these, and the per-point
    reductions run along contiguous rows (measured 2.5x faster than a loop over
    components at 20,000 points in 10 dimensions). In standardised coordinates the
    cancellation in E[zzᵀ] − μμᵀ costs about 1e-15, far below the covariance floor."""
    n, d = z.shape
    out = np.empty((d + d * (d + 1) // 2, n))
    out[:d] = z.T
    row = d
    for k in range(d):  # np.triu_indices order: (k, k), (k, k + 1), …, (k, d − 1)
        np.multiply(out[k:d], out[k], out=out[row : row + d - k])
        row += d - k
    return out


def _em(f, w, params, ds, reg, max_iter, tol):
    ll_old, converged, it = -np.inf, False, 0
    wsum = w.sum()
    for it in range(1, max_iter + 1):  # noqa: B007 (it is reported)
        log_r, log_norm = _e_step(f, params, ds)
        ll = float(w @ log_norm) / wsum
        params = _m_step(f, w, np.exp(log_r), ds, reg)
        if abs(ll - ll_old) < tol:
            converged = True
            break
        ll_old = ll
    _, log_norm = _e_step(f, params, ds)
    return params, float(w @ log_norm) / wsum, it, converged


def _e_step(f, params, ds):
    """Log-responsibilities (c, n) and log-normalisers (n,) from the features `f`.

    log N(z; μ, Σ) − ½ tr(Σ⁻¹ D) = zᵀΣ⁻¹μ − ½ zᵀΣ⁻¹z + const, linear in the features.
    """
    pi, mu, cov = params
    d = mu.shape[1]
    iu = np.triu_indices(d)
    chol = np.linalg.cholesky(cov)  # all components at once: (c, d, d)
    inv_chol = np.linalg.inv(chol)
    prec = np.swapaxes(inv_chol, 1, 2) @ inv_chol
    b = np.einsum("cde,ce->cd", prec, mu)
    coef = np.concatenate([b, -np.where(iu[0] == iu[1], 0.5, 1.0) * prec[:, iu[0], iu[1]]], axis=1)
    log_det = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
    const = np.log(np.maximum(pi, 1e-300)) - 0.5 * (
        d * np.log(2 * np.pi) + log_det + np.sum(mu * b, axis=1) + np.sum(prec * ds, axis=(1, 2))
    )
    log_p = coef @ f + const[:, None]
    top = log_p.max(axis=0)
    log_norm = top + np.log(np.exp(log_p - top).sum(axis=0))
    return log_p - log_norm, log_norm


def _m_step(f, w, resp, ds, reg):
    d = ds.shape[0]
    wr = resp * w  # (c, n)
    nk = wr.sum(axis=1) + 10 * np.finfo(float).eps
    moments = (wr @ f.T) / nk[:, None]
    mu = moments[:, :d]
    iu = np.triu_indices(d)
    second = np.zeros((mu.shape[0], d, d))
    second[:, iu[0], iu[1]] = moments[:, d:]
    second[:, iu[1], iu[0]] = moments[:, d:]
    cov = second - mu[:, :, None] * mu[:, None, :] + ds
    cov[:, np.arange(d), np.arange(d)] += reg
    return nk / nk.sum(), mu, cov


def _hard_resp(z, seeds):
    d2 = ((z[:, None, :] - seeds[None, :, :]) ** 2).sum(-1)
    resp = np.zeros((z.shape[0], seeds.shape[0]))
    resp[np.arange(z.shape[0]), np.argmin(d2, axis=1)] = 1.0
    return resp


def _scaled(z, w, extra_cov, floor, reg_covar):
    """(centre, scale, standardised z, standardised D, per-axis floor) of a fit."""
    d = z.shape[1]
    centre, scale = _weighted_moments(z, w)
    outer = np.outer(scale, scale)
    ds = np.zeros((d, d)) if extra_cov is None else np.asarray(extra_cov) / outer
    reg = reg_covar + (np.zeros(d) if floor is None else np.asarray(floor, float) / scale**2)
    return centre, scale, (z - centre) / scale, ds, reg


def _subsample(w, subsample, rng) -> tuple[np.ndarray | None, np.ndarray]:
    """(indices, weights) of a weighted random sample of `subsample` points, each carrying
    an equal share of the weight, or (None, w) to use them all."""
    if not subsample or w.size <= subsample:
        return None, w
    pick = rng.choice(w.size, size=subsample, replace=False, p=w / w.sum())
    return pick, np.full(subsample, w.sum() / subsample)


def _weighted_moments(z, w):
    wsum = w.sum()
    centre = (w @ z) / wsum
    var = (w @ (z - centre) ** 2) / wsum
    scale = np.sqrt(np.maximum(var, 1e-12))
    return centre, scale


# -- Poisson-process refinement over the observed domain -----------------------
def poisson_refine(
    z: np.ndarray,
    w: np.ndarray,
    zb: np.ndarray,
    fb: np.ndarray,
    means: np.ndarray,
    covariances: np.ndarray,
    alpha: np.ndarray,
    *,
    extra_cov: np.ndarray | None = None,
    iters: int = 10,
    tol: float = 1e-7,
    seen_h: np.ndarray | None = None,
    probe_h: np.ndarray | None = None,
    peak_ratio: float = 2.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Refit the kernels to the inhomogeneous-Poisson likelihood on the observed domain.

    ρ(z) = Σ_j α_j u_j(z) with u_j the unnormalised Gaussian kernel;
    L = Σ_i w_i log ρ(z_i) − Σ_β f_β ρ(z_β) over the observed bin centres z_β
    (covered fractions f_β). EM: posteriors r_ij = α_j u_j(z_i) / ρ(z_i); for
    each kernel a damped Newton step on its M-step objective
    Σ_i w_i r_ij log u_j(z_i) − m_j log v_j, concave in the natural parameters
    (b = Σ⁻¹μ, Σ⁻¹) — its optimum matches the data's moments with the
    kernel's moments *over the observed bins*, which the mixture likelihood
    cannot see — kept only if L rises and the kernel stays anchored
    (`_plausible`) and, given the hypertime points of the observed times
    `seen_h` and of probe times over all of the week `probe_h`, its peak over
    all times is at most `peak_ratio` times its peak over the observed times
    (`kernel_peak_ratio`: a narrow kernel whose tail alone touches the observed
    bins once got α = 1.4e28 and predicted 5.5e9 detections/h at 04:00, an
    hour never observed); then α_j = m_j / v_j. The circle
    identity cos² + sin² = 1 makes one direction per period irrelevant; it is
    projected out. Returns (means, covariances, alpha, L).
    """
    c, d = means.shape
    extra = np.zeros((d, d)) if extra_cov is None else np.asarray(extra_cov, float)
    shift = np.zeros(d)
    shift[:2] = (w @ z[:, :2]) / w.sum()  # centring keeps the quadratic statistics small
    z, zb = z - shift, zb - shift
    mu, cov, alpha = means - shift, covariances.copy(), np.asarray(alpha, float).copy()
    ti, iu = _quad_stats(z)
    tb, _ = _quad_stats(zb)
    factor = np.where(iu[0] == iu[1], 1.0, 2.0)
    dq = np.concatenate([np.zeros(d), -0.5 * extra[iu] * factor])
    proj = _null_projector(d, iu)
    lo, hi = zb[:, :2].min(axis=0), zb[:, :2].max(axis=0)
    lui = np.empty((c, z.shape[0]))  # log kernels at the detections, a row per kernel
    lub = np.empty((c, zb.shape[0]))  # and at the bins
    for j in range(c):
        lui[j], lub[j] = _log_kernel(ti, tb, mu[j], cov[j], extra, iu)
    v = np.exp(lub) @ fb
    ll, r = _poisson_ll(lui, alpha, v, w)
    for _ in range(iters):
        start = ll
        m = r @ w
        for j in range(c):
            new = _newton_kernel(ti, tb, fb, w * r[j] / m[j], dq, proj, mu[j], cov[j], iu)
            if new is None:
                continue
            mu_j, cov_j = new
            if not _plausible(mu_j, lo, hi):
                continue
            if seen_h is not None and kernel_peak_ratio(mu_j, cov_j, seen_h, probe_h) > peak_ratio:
                continue
            col_i, col_b = _log_kernel(ti, tb, mu_j, cov_j, extra, iu)
            v_j = float(fb @ np.exp(col_b))
            if not (v_j > 1e-300 and m[j] < 1e30 * v_j):
                continue
            trial_i, trial_v, trial_a = lui.copy(), v.copy(), alpha.copy()
            trial_i[j], trial_v[j], trial_a[j] = col_i, v_j, m[j] / v_j
            trial_ll, trial_r = _poisson_ll(trial_i, trial_a, trial_v, w)
            if np.isfinite(trial_ll) and trial_ll >= ll:
                mu[j], cov[j], alpha = mu_j, cov_j, trial_a
                lui, v, ll, r = trial_i, trial_v, trial_ll, trial_r
                lub[j] = col_b
        alpha = (r @ w) / v
        ll, r = _poisson_ll(lui, alpha, v, w)
        if ll - start <= tol * max(1.0, abs(start)):
            break
    return mu + shift, cov, alpha, float(ll)


def _plausible(mu: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """A kernel stays anchored: its centre inside the domain's extent and the unit discs.

    Outside the observed domain the likelihood says nothing, and an
    unanchored kernel (centre far off, only its tail on the data) turns
    into a log-linear ramp that extrapolates without bound.
    """
    inside = bool(np.all(mu[:2] >= lo) and np.all(mu[:2] <= hi))
    hyper = mu[2:].reshape(-1, 2)
    return inside and bool(np.all(np.hypot(hyper[:, 0], hyper[:, 1]) <= 1.0))


def kernel_peak_ratio(mu: np.ndarray, cov: np.ndarray, seen_h: np.ndarray, probe_h) -> float:
    """A kernel's peak over all probe times / its peak over the observed times.

    Over space the kernel at a fixed time peaks at its time factor
    exp(-½ (h − μ_h)ᵀ Σ_hh⁻¹ (h − μ_h)) (Σ_hh: the hypertime block), so the
    ratio is that of the time factor's maxima, computed in logs.
    """
    if mu.size <= 2:
        return 1.0
    prec = np.linalg.inv(cov[2:, 2:])

    def top(h: np.ndarray) -> float:
        diff = h - mu[2:]
        return float(np.max(-0.5 * np.einsum("nd,de,ne->n", diff, prec, diff)))

    return float(np.exp(min(top(probe_h) - top(seen_h), 700.0)))


def _quad_stats(z: np.ndarray):
    """Sufficient statistics as rows (p, n): z, −½ z_k z_l for k <= l, off-diagonal doubled."""
    d = z.shape[1]
    iu = np.triu_indices(d)
    stats = _features(z)
    stats[d:] *= -0.5 * np.where(iu[0] == iu[1], 1.0, 2.0)[:, None]
    return stats, iu


def _null_projector(d: int, iu) -> np.ndarray:
    """Projector removing, per period, the direction P_cc + P_ss (constant on the circle)."""
    p = d + iu[0].size
    proj = np.eye(p)
    diag = {int(a): d + i for i, (a, b) in enumerate(zip(iu[0], iu[1], strict=True)) if a == b}
    for k in range((d - 2) // 2):
        n = np.zeros(p)
        n[diag[2 + 2 * k]] = n[diag[3 + 2 * k]] = np.sqrt(0.5)
        proj -= np.outer(n, n)
    return proj


def _log_kernel(ti, tb, mu, cov, extra, iu):
    """log u(z) = −½ (z − μ)ᵀ Σ⁻¹ (z − μ) at the detections (less ½ tr(Σ⁻¹ D)) and the bins,
    from their statistics: θ · t(z) − ½ μᵀ Σ⁻¹ μ with θ = (Σ⁻¹μ, Σ⁻¹ upper triangle), one
    matrix-vector product each."""
    prec = np.linalg.inv(cov)
    b = prec @ mu
    theta = np.concatenate([b, prec[iu]])
    offset = 0.5 * float(b @ mu)
    return theta @ ti - offset - 0.5 * np.sum(prec * extra), theta @ tb - offset


def _poisson_ll(lui, alpha, v, w):
    """L and the posteriors (c, n) from the log kernels (c, n) at the detections."""
    la = np.log(np.maximum(alpha, 1e-300))[:, None] + lui
    top = la.max(axis=0)
    lr = top + np.log(np.exp(la - top).sum(axis=0))
    return float(w @ lr - alpha @ v), np.exp(la - lr)


def _covariance_under(tb: np.ndarray, q: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Cov_q of the bins' statistics (`mean`: their mean under q), over the bins where q is
    at least 1e-12 of its peak (the rest change it by less; for a narrow kernel that
    skips most of 100,000 domain bins). Centred before the product: for a narrow
    kernel the covariance is a tiny difference of large second moments.
    (Estimating it from 8,192 bins drawn by q was faster still, but five refinement
    iterations then lowered the training RMSD 2 % instead of 3 %.)"""
    near = q >= 1e-12 * q.max()
    centred = tb[:, near] - mean[:, None]
    return (centred * q[near]) @ centred.T


def _newton_kernel(ti, tb, fb, a, dq, proj, mu, cov, iu):
    """One damped Newton step on a kernel's M-step objective; None if no ascent."""
    d = mu.size
    data_mean = ti @ a + dq
    prec = np.linalg.inv(cov)
    theta = np.concatenate([prec @ mu, prec[iu]])

    def objective(th):
        s = th @ tb
        top = s.max()
        return float(th @ data_mean - (top + np.log(fb @ np.exp(s - top)))), s

    g0, s = objective(theta)
    q = fb * np.exp(s - s.max())
    q /= q.sum()
    model_mean = tb @ q
    hess = _covariance_under(tb, q, model_mean)
    hess = proj @ hess @ proj + (np.eye(hess.shape[0]) - proj)
    hess += 1e-10 * np.trace(hess) * np.eye(hess.shape[0])
    try:
        step = np.linalg.solve(hess, proj @ (data_mean - model_mean))
    except np.linalg.LinAlgError:
        return None
    t = 1.0
    for _ in range(25):
        th = theta + t * step
        p = np.zeros((d, d))
        p[iu] = th[d:]
        p = p + p.T - np.diag(np.diag(p))
        if np.all(np.linalg.eigvalsh(p) > 0) and objective(th)[0] > g0:
            cov_new = np.linalg.inv(p)
            cov_new = 0.5 * (cov_new + cov_new.T)
            return cov_new @ th[:d], cov_new
        t *= 0.5
    return None
