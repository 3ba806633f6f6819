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

DAY_S = 86_400.0


def candidate_periods(
    min_period_s: float,
    max_period_s: float,
    span_s: float | None = None,
    prior_s: tuple[float, ...] = (DAY_S,),
    min_cycles: float = 1.5,
) -> np.ndarray:
    """T_max / τ for τ = 1 … ⌊T_max / T_min⌋, longest first.

    With `span_s` (the training time line's length), a candidate needs
    `min_cycles` whole cycles of it — fewer cannot tell a period from a
    trend, and a period seen once pairs with the others' phases in one way
    only, so the next day lands where the model has no data (seen on one
    Lincoln day: 24 h + 7.15 h predicted 7 detections for a day of 22,449).
    The `prior_s` periods (the day) and their divisors (12 h, 8 h, …, which
    repeat daily) stay candidates whatever the span: human presence keeps
    the day even when the training data are a single working day.
    """
    if not (0 < min_period_s <= max_period_s):
        raise ValueError(
            f"need 0 < min_period_s <= max_period_s, got {min_period_s}, {max_period_s}"
        )
    tau = np.arange(1, int(np.floor(max_period_s / min_period_s + 1e-9)) + 1)
    periods = max_period_s / tau
    if span_s is not None:
        keep = periods * min_cycles <= span_s * (1 + 1e-9)
        for prior in prior_s:
            ratio = prior / periods
            keep |= (ratio > 1 - 1e-9) & np.isclose(ratio, np.round(ratio), rtol=0, atol=1e-9)
        periods = periods[keep]
    return periods


def amplitude_spectrum(
    t: np.ndarray,
    residual: np.ndarray,
    weight: np.ndarray,
    periods_s: np.ndarray,
    ridge: float = 1e-9,
) -> np.ndarray:
    """Least-squares sinusoid amplitude of `residual` at each period (weighted bins)."""
    return _least_squares(t, residual, weight, periods_s, ridge)[0]


def power_spectrum(
    t: np.ndarray,
    residual: np.ndarray,
    weight: np.ndarray,
    periods_s: np.ndarray,
    ridge: float = 1e-9,
) -> np.ndarray:
    """Share of the residual's weighted variance a sinusoid of each period explains (0..1).

    This is what the search ranks by: unlike the amplitude it cannot be
    inflated by a period much longer than the observed stretches (where cos,
    sin and the offset are nearly collinear); on uniform gap-free samples it
    is proportional to |γ_τ|², so it ranks as the paper's spectrum does.
    """
    return _least_squares(t, residual, weight, periods_s, ridge)[1]


def _least_squares(t, residual, weight, periods_s, ridge):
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
    mean_ss = wr.sum() ** 2 / max(s1, 1e-300)
    total_ss = float(wr @ r) - mean_ss
    explained = np.einsum("yk,yk->y", coef, rhs) - mean_ss
    power = np.clip(explained / total_ss, 0.0, 1.0) if total_ss > 0 else np.zeros(y)
    return np.hypot(coef[:, 1], coef[:, 2]), power


def fremen_spectrum(t: np.ndarray, residual: np.ndarray, periods_s: np.ndarray) -> np.ndarray:
    """The paper's plain |γ_τ| = |(1/K) Σ R(t_k) exp(−2πi t_k / T_τ)| (for comparison)."""
    omega = 2 * np.pi / np.asarray(periods_s, float)
    phase = np.outer(omega, np.asarray(t, float))
    r = np.asarray(residual, float)
    return np.abs((np.cos(phase) @ r - 1j * (np.sin(phase) @ r)) / max(r.size, 1))


def strongest_period(
    t, residual, weight, candidates_s, used_s=(), rel_tol: float = 1e-3, tie: float = 0.05
):
    """The unused candidate of largest amplitude; (period, amplitudes).

    Candidates within `tie` of the largest amplitude are near-ties, settled
    by the share of variance they explain: on weekday-only data 7 d and its
    sub-harmonic 56 h have the same amplitude after the day is modelled, but
    7 d explains clearly more.
    """
    amps, power = _least_squares(t, residual, weight, candidates_s, 1e-9)
    used = np.asarray(list(used_s), float)
    free = np.array(
        [used.size == 0 or bool(np.all(np.abs(p - used) > rel_tol * used)) for p in candidates_s],
        dtype=bool,
    )
    if not free.any():
        return None, amps
    best = np.max(amps[free])
    near = free & (amps >= (1.0 - tie) * best)
    i = int(np.argmax(np.where(near, power, -np.inf)))
    return float(candidates_s[i]), amps


def shortlist(
    t, residual, weight, candidates_s, used_s=(), per_ranking: int = 2, rel_tol: float = 1e-3
) -> list[float]:
    """The top unused candidates by amplitude, then by explained variance (no repeats).

    The two rankings disagree on gappy data in telling ways: inside a 9-hour
    daily window the amplitude ranks 24 h first (its sinusoid must be large
    to bend across the window) while the explained variance prefers the
    window's own 4-hour comb; after the day is modelled, weekday-only data
    make 7 d and 56 h tie in amplitude while 7 d explains clearly more
    variance. The fit settles between the shortlisted periods by RMSD.
    """
    used = np.asarray(list(used_s), float)
    amps, power = _least_squares(t, residual, weight, candidates_s, 1e-9)
    picks: list[float] = []
    for score in (amps, power):
        taken = 0
        for i in np.argsort(-score, kind="stable"):
            if taken >= per_ranking:
                break
            period = float(candidates_s[i])
            if used.size and np.any(np.abs(period - used) <= rel_tol * used):
                continue
            taken += 1
            if period not in picks:
                picks.append(period)
    return picks
