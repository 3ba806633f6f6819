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
from sklearn.cluster import kmeans_plusplus

INITS = ("poisson", "kmeans++")


@dataclass(frozen=True)
class Mixture:
    weights: np.ndarray  # (c,) mixing proportions
    means: np.ndarray  # (c, d)
    covariances: np.ndarray  # (c, d, d), D included
    loglik: float  # weighted mean log-likelihood per unit weight
    n_iter: int
    converged: bool


def fit_mixture(z: np.ndarray, w: np.ndarray, k: int, *, init: str = "poisson",
                seed: int = 0, n_init: int = 1, extra_cov: np.ndarray | None = None,
                floor: np.ndarray | None = None, max_iter: int = 200, tol: float = 1e-5,
                reg_covar: float = 1e-6, subsample: int | None = 20_000,
                refine_iter: int = 50) -> Mixture:
    """Fit a k-component mixture to points z (n, d) with weights w (n,).

    With `subsample`, each start first runs to convergence on a weighted
    random subsample of that many points, the best start is then refined on
    all points for at most `refine_iter` iterations: the full data only
    polishes an already converged solution. `floor` (d,) is a per-axis
    variance added to every covariance (in the data's units), on top of the
    relative `reg_covar`.
    """
    z = np.asarray(z, dtype=float)
    w = np.asarray(w, dtype=float)
    n, d = z.shape
    if init not in INITS:
        raise ValueError(f"init must be one of {INITS}, got {init!r}")
    if not 1 <= k <= n:
        raise ValueError(f"need 1 <= clusters <= points, got clusters={k} for {n} points")
    centre, scale = _weighted_moments(z, w)
    zs = (z - centre) / scale
    ds = np.zeros((d, d)) if extra_cov is None else np.asarray(extra_cov) / np.outer(scale, scale)
    reg = reg_covar + (np.zeros(d) if floor is None else np.asarray(floor, float) / scale**2)
    rng = np.random.default_rng(seed)
    work_z, work_w = zs, w
    if subsample and n > subsample:
        pick = rng.choice(n, size=subsample, replace=False, p=w / w.sum())
        work_z, work_w = zs[pick], np.full(subsample, w.sum() / subsample)
    best = None
    for _ in range(max(1, n_init)):
        seeds = seed_means(work_z, work_w, k, init, rng)
        resp = _hard_resp(work_z, seeds)
        params = _m_step(work_z, work_w, resp, ds, reg)
        params, ll, it, ok = _em(work_z, work_w, params, ds, reg, max_iter, tol)
        if best is None or ll > best[1]:
            best = (params, ll, it, ok)
    params, ll, it, ok = best
    if work_z is not zs:
        params, ll, it2, ok = _em(zs, w, params, ds, reg, refine_iter, tol)
        it += it2
    pi, mu, cov = params
    return Mixture(pi, centre + mu * scale, cov * np.outer(scale, scale), ll, it, ok)


def refine(z: np.ndarray, w: np.ndarray, start: Mixture, *, extra_cov=None, floor=None,
           max_iter: int = 50, tol: float = 1e-5, reg_covar: float = 1e-6) -> Mixture:
    """Continue EM on all points from a fitted mixture (same scaling as `fit_mixture`)."""
    z = np.asarray(z, dtype=float)
    w = np.asarray(w, dtype=float)
    d = z.shape[1]
    centre, scale = _weighted_moments(z, w)
    zs = (z - centre) / scale
    ds = np.zeros((d, d)) if extra_cov is None else np.asarray(extra_cov) / np.outer(scale, scale)
    reg = reg_covar + (np.zeros(d) if floor is None else np.asarray(floor, float) / scale**2)
    params = (start.weights, (start.means - centre) / scale,
              start.covariances / np.outer(scale, scale))
    params, ll, it, ok = _em(zs, w, params, ds, reg, max_iter, tol)
    pi, mu, cov = params
    return Mixture(pi, centre + mu * scale, cov * np.outer(scale, scale), ll,
                   start.n_iter + it, ok)


def posteriors(z: np.ndarray, mix: Mixture, extra_cov: np.ndarray | None = None) -> np.ndarray:
    """Responsibilities (n, c) of each component for each point (same E-step as the fit)."""
    d = z.shape[1]
    ds = np.zeros((d, d)) if extra_cov is None else np.asarray(extra_cov)
    log_r, _ = _e_step(np.asarray(z, float), (mix.weights, mix.means, mix.covariances), ds)
    return np.exp(log_r)


def seed_means(z: np.ndarray, w: np.ndarray, k: int, init: str,
               rng: np.random.Generator) -> np.ndarray:
    """Initial centres: k-means++ (scikit-learn) or the paper's Algorithm 1."""
    if init == "kmeans++":
        state = int(rng.integers(2**31 - 1))
        centres, _ = kmeans_plusplus(z, k, sample_weight=w, random_state=state)
        return centres
    return poisson_seeds(z, w, k, rng)


def poisson_seeds(z: np.ndarray, w: np.ndarray, k: int, rng: np.random.Generator,
                  lam: int = 10) -> np.ndarray:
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
def _em(z, w, params, ds, reg, max_iter, tol):
    ll_old, converged, it = -np.inf, False, 0
    wsum = w.sum()
    for it in range(1, max_iter + 1):  # noqa: B007 (it is reported)
        log_r, log_norm = _e_step(z, params, ds)
        ll = float(w @ log_norm) / wsum
        params = _m_step(z, w, np.exp(log_r), ds, reg)
        if abs(ll - ll_old) < tol:
            converged = True
            break
        ll_old = ll
    _, log_norm = _e_step(z, params, ds)
    return params, float(w @ log_norm) / wsum, it, converged


def _e_step(z, params, ds):
    pi, mu, cov = params
    n, d = z.shape
    c = mu.shape[0]
    log_p = np.empty((n, c))
    for j in range(c):
        chol = np.linalg.cholesky(cov[j])
        prec_chol = np.linalg.solve(chol, np.eye(d)).T  # Σ⁻¹ = P Pᵀ
        y = (z - mu[j]) @ prec_chol
        maha = np.einsum("nd,nd->n", y, y)
        log_det = np.sum(np.log(np.diag(prec_chol)))
        kernel = 0.5 * np.sum((prec_chol @ prec_chol.T) * ds)  # ½ tr(Σ⁻¹ D)
        log_p[:, j] = np.log(max(pi[j], 1e-300)) - 0.5 * (d * np.log(2 * np.pi) + maha) \
            + log_det - kernel
    top = log_p.max(axis=1, keepdims=True)
    log_norm = top[:, 0] + np.log(np.exp(log_p - top).sum(axis=1))
    return log_p - log_norm[:, None], log_norm


def _m_step(z, w, resp, ds, reg):
    _n, d = z.shape
    wr = resp * w[:, None]
    nk = wr.sum(axis=0) + 10 * np.finfo(float).eps
    mu = (wr.T @ z) / nk[:, None]
    cov = np.empty((mu.shape[0], d, d))
    for j in range(mu.shape[0]):
        diff = z - mu[j]
        cov[j] = (wr[:, j, None] * diff).T @ diff / nk[j]
        cov[j] += ds
        cov[j][np.diag_indices(d)] += reg
    return nk / nk.sum(), mu, cov


def _hard_resp(z, seeds):
    d2 = ((z[:, None, :] - seeds[None, :, :]) ** 2).sum(-1)
    resp = np.zeros((z.shape[0], seeds.shape[0]))
    resp[np.arange(z.shape[0]), np.argmin(d2, axis=1)] = 1.0
    return resp


def _weighted_moments(z, w):
    wsum = w.sum()
    centre = (w @ z) / wsum
    var = (w @ (z - centre) ** 2) / wsum
    scale = np.sqrt(np.maximum(var, 1e-12))
    return centre, scale
