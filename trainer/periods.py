"""Period search: the FreMEn spectrum of the model's residual over observed time bins.

Candidate frequencies are ω_τ = τ / T_max for τ = 1 … ⌊T_max / T_min⌋ (paper,
sec. II-A). The paper's spectrum γ_τ = (1/K) Σ_k R(t_k) exp(−2πi t_k ω_τ)
is evaluated only over bins in the observed domain — but a plain transform of
gappy data aliases: a robot watching 8 hours a day turns the window itself
into a strong 24 h/12 h/8 h comb, and a plain implementation picked 12 h on
the Lincoln days. So the amplitude of each candidate is the least-squares
fit R(t_k) ≈ c + a cos ω t_k + b sin ω t_k over the observed bins, weighted
by their covered fractions (a generalised Lomb–Scargle periodogram): the
free offset c absorbs the window's mean, and fitting (a, b) jointly instead
of projecting corrects for cos and sin not being orthogonal on the gappy
sample. With uniform, gap-free sampling it reduces to 2|γ_τ|.
"""

from __future__ import annotations

import numpy as np


def candidate_periods(min_period_s: float, max_period_s: float) -> np.ndarray:
    """T_max / τ for τ = 1 … ⌊T_max / T_min⌋, longest first."""
    if not (0 < min_period_s <= max_period_s):
        raise ValueError(f"need 0 < min_period_s <= max_period_s, got {min_period_s}, "
                         f"{max_period_s}")
    tau = np.arange(1, int(np.floor(max_period_s / min_period_s + 1e-9)) + 1)
    return max_period_s / tau


def amplitude_spectrum(t: np.ndarray, residual: np.ndarray, weight: np.ndarray,
                       periods_s: np.ndarray, ridge: float = 1e-9) -> np.ndarray:
    """Least-squares sinusoid amplitude of `residual` at each period (weighted bins)."""
    t = np.asarray(t, float)
    r = np.asarray(residual, float)
    w = np.asarray(weight, float)
    omega = 2 * np.pi / np.asarray(periods_s, float)
    t0 = t.mean() if t.size else 0.0
    phase = np.outer(omega, t - t0)  # (Y, K); centred times keep the phases small
    cos, sin = np.cos(phase), np.sin(phase)
    s1 = w.sum()
    wc, ws = cos @ w, sin @ w
    wcc, wss, wcs = (cos * cos) @ w, (sin * sin) @ w, (cos * sin) @ w
    y = omega.size
    normal = np.empty((y, 3, 3))
    normal[:, 0, 0] = s1
    normal[:, 0, 1] = normal[:, 1, 0] = wc
    normal[:, 0, 2] = normal[:, 2, 0] = ws
    normal[:, 1, 1], normal[:, 2, 2] = wcc, wss
    normal[:, 1, 2] = normal[:, 2, 1] = wcs
    normal += ridge * max(s1, 1.0) * np.eye(3)
    wr = w * r
    rhs = np.stack([np.full(y, wr.sum()), cos @ wr, sin @ wr], axis=1)
    coef = np.linalg.solve(normal, rhs[..., None])[..., 0]
    return np.hypot(coef[:, 1], coef[:, 2])


def fremen_spectrum(t: np.ndarray, residual: np.ndarray, periods_s: np.ndarray) -> np.ndarray:
    """The paper's plain |γ_τ| = |(1/K) Σ R(t_k) exp(−2πi t_k / T_τ)| (for comparison)."""
    omega = 2 * np.pi / np.asarray(periods_s, float)
    phase = np.outer(omega, np.asarray(t, float))
    r = np.asarray(residual, float)
    return np.abs((np.cos(phase) @ r - 1j * (np.sin(phase) @ r)) / max(r.size, 1))


def strongest_period(t, residual, weight, candidates_s, used_s=(), rel_tol: float = 1e-3):
    """The candidate with the largest amplitude not already used; (period, spectrum)."""
    amps = amplitude_spectrum(t, residual, weight, candidates_s)
    order = np.argsort(-amps, kind="stable")
    used = np.asarray(list(used_s), float)
    for i in order:
        if used.size == 0 or np.all(np.abs(candidates_s[i] - used) > rel_tol * used):
            return float(candidates_s[i]), amps
    return None, amps
