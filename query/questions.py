"""The questions a query peer answers, as pure functions of a model (numpy only).

- ``expected_near``: expected people detections in a square around a point
  during an interval;
- ``presence_map``: the predicted presence rate over an area at one time;
- ``best_times``: start times of a service of given duration at a point,
  ranked by the people it would meet (the scheduling question of the paper).

Every answer also says how sure it is and whether the model ever saw the
time asked about:

- *uncertainty*: a count answer (``Count``) carries a central interval
  (90 % by default) and the probability of at least one detection. The
  count is negative binomial, variance mean + dispersion x mean², with the
  dispersion the trainer measured on held-out training days for a box of the
  answer's size (snapshot field ``dtab``, query/dispersion.py; one value,
  ``dispersion``, in snapshots written before tables): detections arrive in
  groups (people walk together) and the model's rhythm is not exact, so real
  counts are more spread out than Poisson. A snapshot recording no
  dispersion answers as a Poisson count (1 - exp(-expected) for P(any)), as
  before (docs/query.md, "Intervals");
- *coverage*: the share of the question's time in hours the training data
  observed, the site declared closed, or nobody ever watched
  (``Exposure``; ``None`` when the snapshot records no coverage, format 1).
  ``best_times`` never ranks a start whose service would overlap unobserved
  hours; closed hours are known (empty) and can be proposed.

"Near (x, y)" is always the axis-aligned square of half-side ``radius_m``
centred on (x, y) — side 2 x radius_m — because the model integrates boxes
exactly (``WhyteModel.box_counts``).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from whyte.query.coverage import Exposure, WeekCoverage
from whyte.query.dispersion import DispersionTable, check_dispersion

__all__ = [
    "QUANTITIES",
    "BestTimes",
    "Count",
    "Exposure",
    "PresenceMap",
    "best_times",
    "check_dispersion",
    "count_interval",
    "count_intervals",
    "coverage_of",
    "dispersion_of",
    "expected_near",
    "model_bounds",
    "p_any",
    "poisson_interval",
    "poisson_intervals",
    "presence_counts",
    "presence_map",
]

DEFAULT_LEVEL = 0.9
QUANTITIES = ("rate", "count", "p-any")
PMF_BUDGET = 4_000_000  # pmf values summed at once when computing many intervals


def count_interval(
    mean: float, level: float = DEFAULT_LEVEL, dispersion: float = 0.0
) -> tuple[int, int]:
    """Central interval [low, high] of a count: P(N < low), P(N > high) <= (1-level)/2.

    The count is negative binomial with variance mean + dispersion·mean²
    (Poisson at dispersion 0). Counts are integers, so the interval holds at
    least `level` of the mass (more for small means: a Poisson mean of 0.02
    gives [0, 0], which holds 98 %).
    """
    lam = float(mean)
    if not (math.isfinite(lam) and lam >= 0):
        raise ValueError(f"a count's mean must be finite and >= 0, got {mean!r}")
    low, high = count_intervals(np.array([lam]), level, dispersion)
    return int(low[0]), int(high[0])


def count_intervals(
    means: Any, level: float = DEFAULT_LEVEL, dispersion: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """``count_interval`` for an array of means (the same bounds, vectorised).

    Means are taken in bands of magnitude so that each band sums its pmf only
    as far as its own largest mean needs (a map of small means stays cheap
    beside one busy cell)."""
    lam = np.asarray(means, dtype=float)
    if not (np.all(np.isfinite(lam)) and np.all(lam >= 0)):
        raise ValueError("a count's means must be finite and >= 0")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    alpha = check_dispersion(dispersion)
    flat = lam.ravel()
    low, high = np.zeros(flat.size, dtype=int), np.zeros(flat.size, dtype=int)
    order = np.argsort(flat, kind="stable")
    ranked = flat[order]
    tail = (1.0 - level) / 2.0
    edges = np.searchsorted(ranked, [0.0, *(2.0 ** np.arange(64)), np.inf], side="right")
    for lo, hi in itertools.pairwise(edges):
        if hi <= lo:
            continue
        top = _upper_reach(float(ranked[hi - 1]), alpha, tail)
        log_norm = _log_pmf_norm(top, alpha)
        step = max(1, PMF_BUDGET // (top + 1))
        for start in range(lo, hi, step):
            rows = order[start : min(hi, start + step)]
            low[rows], high[rows] = _quantiles(flat[rows], alpha, log_norm, tail)
    return low.reshape(lam.shape), high.reshape(lam.shape)


def poisson_interval(mean: float, level: float = DEFAULT_LEVEL) -> tuple[int, int]:
    """``count_interval`` of a Poisson count (dispersion 0)."""
    return count_interval(mean, level)


def poisson_intervals(means: Any, level: float = DEFAULT_LEVEL) -> tuple[np.ndarray, np.ndarray]:
    """``count_intervals`` of Poisson counts (dispersion 0)."""
    return count_intervals(means, level)


def _upper_reach(mean: float, alpha: float, tail: float) -> int:
    """A count above the (1 - tail) quantile of every mean up to `mean`: by Cantelli's
    inequality P(N >= mean + z sd) <= 1 / (1 + z²), so z > sqrt(1/tail) suffices."""
    sd = math.sqrt(mean + alpha * mean * mean)
    z = max(12.0, math.sqrt(1.0 / tail) + 1.0)
    return math.ceil(mean + z * sd + 12.0)


def _log_pmf_norm(top: int, alpha: float) -> np.ndarray:
    """The part of log P(N = k), k = 0..top, that does not depend on the mean:
    -log k! (Poisson), or log Γ(k + r) - log Γ(r) - log k! with r = 1/alpha."""
    k = np.arange(top + 1, dtype=float)
    log_k_factorial = np.concatenate([[0.0], np.cumsum(np.log(k[1:]))])
    if alpha == 0:
        return -log_k_factorial
    r = 1.0 / alpha
    rising = np.concatenate([[0.0], np.cumsum(np.log(k[:-1] + r))])  # log Γ(k+r)/Γ(r)
    return rising - log_k_factorial


def _quantiles(mu: np.ndarray, alpha: float, log_norm: np.ndarray, tail: float):
    """(low, high) of the central interval for the means `mu` (one band)."""
    k = np.arange(log_norm.size, dtype=float)
    positive = mu > 0
    safe = np.where(positive, mu, 1.0)
    if alpha == 0:
        log_pmf = log_norm + k * np.log(safe)[:, None] - safe[:, None]
    else:
        r = 1.0 / alpha
        log_q = np.log(safe / (safe + r))  # log of the success odds μ / (μ + r)
        log_pmf = log_norm + k * log_q[:, None] + (r * np.log(r / (safe + r)))[:, None]
    cdf = np.cumsum(np.exp(log_pmf), axis=1)
    below = np.concatenate([np.zeros((mu.size, 1)), cdf[:, :-1]], axis=1)
    slack = 1e-12  # rounding of the summed pmf
    low = np.sum(below <= tail + slack, axis=1) - 1  # the largest k with P(N<k) <= tail
    high = np.argmax(cdf >= 1.0 - tail - slack, axis=1)
    return np.where(positive, low, 0), np.where(positive, high, 0)


def p_any(mean: Any, dispersion: float = 0.0) -> Any:
    """Probability of at least one detection for a mean (array or scalar): 1 - exp(-mean)
    for a Poisson count, 1 - (1 + dispersion·mean)^(-1/dispersion) for a negative binomial."""
    mu = np.asarray(mean, dtype=float)
    alpha = check_dispersion(dispersion)
    if alpha == 0:
        return -np.expm1(-mu)
    return -np.expm1(-np.log1p(alpha * mu) / alpha)


def dispersion_of(model: Any, volume_m2s: float | None = None) -> float:
    """The over-dispersion of a model's counts in a box of `volume_m2s` (m² s): from the
    snapshot's table by box size (``dispersion_table``, query/dispersion.py) when it has
    one and a volume is given, else its one ``dispersion``; 0: Poisson (a snapshot
    written before dispersions were estimated)."""
    meta = getattr(model, "metadata", {}) or {}
    rows = meta.get("dispersion_table")
    if rows is not None and volume_m2s is not None:
        return DispersionTable.from_plain(rows).at(volume_m2s)
    return check_dispersion(meta.get("dispersion", 0.0))


def coverage_of(model: Any) -> WeekCoverage | None:
    """The hours of the week a model's answers rest on data, or None (not recorded).

    The snapshot's week bitmap; folded onto one day when every period of the
    model divides a day (its answer at Friday 12:00 is its answer at Thursday
    12:00, which was observed)."""
    week = (getattr(model, "metadata", {}) or {}).get("week")
    if week is None:
        return None
    coverage = WeekCoverage.from_plain(week)
    return coverage.folded_to_days() if _daily(model) else coverage


def _daily(model: Any) -> bool:
    """Every period divides a day (a model with no period repeats every day too)."""
    periods = np.asarray(getattr(model, "periods_", []), dtype=float)
    ratios = 86_400.0 / periods if periods.size else np.array([1.0])
    return bool(np.all(np.abs(ratios - np.round(ratios)) < 1e-6) and np.all(ratios >= 1 - 1e-9))


def exposure_of(model: Any, t0: float, t1: float) -> Exposure | None:
    coverage = coverage_of(model)
    return None if coverage is None else coverage.exposure(t0, t1)


@dataclass(frozen=True)
class Count:
    """An expected count with its interval and the coverage of the time asked.

    The interval is negative binomial with the model's `dispersion` (Poisson
    at 0: a snapshot that records none)."""

    expected: float
    low: int
    high: int
    level: float
    p_any: float  # probability of at least one detection
    exposure: Exposure | None  # None: the model records no coverage
    dispersion: float = 0.0  # variance = expected + dispersion * expected²

    @classmethod
    def of(
        cls,
        expected: float,
        exposure: Exposure | None,
        level: float = DEFAULT_LEVEL,
        dispersion: float = 0.0,
    ) -> Count:
        low, high = count_interval(expected, level, dispersion)
        chance = float(p_any(expected, dispersion))
        return cls(float(expected), low, high, float(level), chance, exposure, float(dispersion))

    def __float__(self) -> float:
        return self.expected

    @property
    def unobserved(self) -> bool | None:
        """True if part of the time was never observed; None if coverage is unknown."""
        return None if self.exposure is None else self.exposure.any_unobserved

    def as_dict(self) -> dict[str, Any]:
        return {
            "expected": self.expected,
            "interval": [self.low, self.high],
            "level": self.level,
            "dispersion": self.dispersion,
            "p_any": self.p_any,
            "coverage": None if self.exposure is None else self.exposure.as_dict(),
            "unobserved": self.unobserved,
        }


def _check_radius(radius_m: float) -> float:
    radius = float(radius_m)
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive number of metres, got {radius_m!r}")
    return radius


def _check_interval(t0: float, t1: float, what: str = "interval") -> None:
    if not (np.isfinite(t0) and np.isfinite(t1)):
        raise ValueError(f"{what} bounds must be finite times")
    if t1 <= t0:
        raise ValueError(f"{what} must end after it starts (got {t1 - t0:g} s)")


def expected_near(
    model: Any,
    x: float,
    y: float,
    t0: float,
    t1: float,
    radius_m: float = 1.0,
    level: float = DEFAULT_LEVEL,
) -> Count:
    """Detections in [x ± r] x [y ± r] during [t0, t1) (Unix seconds): expected, interval,
    P(at least one), and the share of [t0, t1) the model observed."""
    r = _check_radius(radius_m)
    _check_interval(t0, t1)
    expected = float(model.box_counts(x - r, x + r, y - r, y + r, t0, t1))
    dispersion = dispersion_of(model, (2 * r) ** 2 * (t1 - t0))
    return Count.of(expected, exposure_of(model, t0, t1), level, dispersion)


def model_bounds(
    model: Any, fallback: tuple[float, float, float, float]
) -> tuple[float, float, float, float]:
    """The area (xmin, xmax, ymin, ymax) a model covers: its metadata, else `fallback`.

    Looks at ``metadata["bounds"]`` then the trainer's ``metadata["coverage"]["bounds"]``.
    """
    meta = getattr(model, "metadata", {}) or {}
    coverage = meta.get("coverage") if isinstance(meta.get("coverage"), dict) else {}
    for value in (meta.get("bounds"), meta.get("bounds_m"), coverage.get("bounds")):
        if isinstance(value, list | tuple) and len(value) == 4:
            x0, x1, y0, y1 = (float(v) for v in value)
            if x0 < x1 and y0 < y1:
                return x0, x1, y0, y1
    return tuple(float(v) for v in fallback)  # type: ignore[return-value]


@dataclass(frozen=True)
class PresenceMap:
    """Predicted rate at cell centres: ``rate[i, j]`` for x cell i and y cell j."""

    t: float
    x_edges: np.ndarray
    y_edges: np.ndarray
    rate: np.ndarray  # (nx, ny) detections per m² per hour
    exposure: Exposure | None = None  # of the instant t; None: coverage not recorded
    dispersion: float = 0.0  # of the counts (p-any), as in `Count`

    @property
    def cell_m(self) -> tuple[float, float]:
        return float(self.x_edges[1] - self.x_edges[0]), float(self.y_edges[1] - self.y_edges[0])

    @property
    def per_cell_hour(self) -> np.ndarray:
        """Expected detections per cell per hour, (nx, ny)."""
        dx, dy = self.cell_m
        return self.rate * dx * dy

    def quantity(self, name: str) -> np.ndarray:
        """``rate`` (per m² per hour), ``count`` (expected per cell in one hour at this
        rate) or ``p-any`` (probability of at least one detection per cell in that hour)."""
        if name == "rate":
            return self.rate
        if name == "count":
            return self.per_cell_hour
        if name == "p-any":
            return p_any(self.per_cell_hour, self.dispersion)
        raise ValueError(f"quantity must be one of {', '.join(QUANTITIES)}, got {name!r}")

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        return 0.5 * (self.x_edges[:-1] + self.x_edges[1:]), 0.5 * (
            self.y_edges[:-1] + self.y_edges[1:]
        )


def grid_edges(lo: float, hi: float, cell_m: float) -> np.ndarray:
    """Edges from lo covering [lo, hi] with cells of `cell_m` (the last may overhang)."""
    n = max(1, int(np.ceil((hi - lo) / cell_m - 1e-9)))
    return lo + cell_m * np.arange(n + 1)


def presence_map(
    model: Any,
    t: float,
    cell_m: float = 0.5,
    bounds: tuple[float, float, float, float] | None = None,
    fallback_bounds: tuple[float, float, float, float] = (-8.0, 10.0, -2.0, 15.0),
    max_cells: int = 4_000_000,
) -> PresenceMap:
    """The model's predicted rate on a grid of `cell_m` cells over `bounds` at time t."""
    xe, ye = _grid_edges(model, cell_m, bounds, fallback_bounds, max_cells)
    rate = np.asarray(model.map(xe, ye, float(t)))
    exposure = exposure_of(model, float(t), float(t))
    cell_hour = (xe[1] - xe[0]) * (ye[1] - ye[0]) * 3600.0  # the box of `per_cell_hour`
    return PresenceMap(float(t), xe, ye, rate, exposure, dispersion_of(model, cell_hour))


def _grid_edges(
    model: Any,
    cell_m: float,
    bounds: tuple[float, float, float, float] | None,
    fallback_bounds: tuple[float, float, float, float],
    max_cells: int,
) -> tuple[np.ndarray, np.ndarray]:
    cell = float(cell_m)
    if not (np.isfinite(cell) and cell > 0):
        raise ValueError(f"cell size must be a positive number of metres, got {cell_m!r}")
    x0, x1, y0, y1 = bounds if bounds is not None else model_bounds(model, fallback_bounds)
    xe, ye = grid_edges(x0, x1, cell), grid_edges(y0, y1, cell)
    if (xe.size - 1) * (ye.size - 1) > max_cells:
        raise ValueError(
            f"a {cell:g} m cell gives {(xe.size - 1) * (ye.size - 1)} cells over "
            f"{x1 - x0:g} m x {y1 - y0:g} m; use a larger cell"
        )
    return xe, ye


def presence_counts(
    model: Any,
    t0: float,
    t1: float,
    cell_m: float = 0.5,
    bounds: tuple[float, float, float, float] | None = None,
    fallback_bounds: tuple[float, float, float, float] = (-8.0, 10.0, -2.0, 15.0),
    max_cells: int = 4_000_000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x_edges, y_edges, counts[i, j]): expected detections per cell during [t0, t1)."""
    _check_interval(t0, t1)
    xe, ye = _grid_edges(model, cell_m, bounds, fallback_bounds, max_cells)
    counts = model.grid_counts(xe, ye, np.array([t0, t1], dtype=float))[0]
    return xe, ye, np.asarray(counts)


@dataclass(frozen=True)
class BestTimes:
    """Candidate start times and the expected detections a service starting then meets.

    ``shares[i]`` are the shares of candidate i's service in observed, closed
    and never-observed hours (None when the snapshot records no coverage).
    Ranking leaves out every candidate that overlaps never-observed hours.
    """

    starts: np.ndarray  # (n,) Unix seconds
    expected: np.ndarray  # (n,)
    duration_s: float
    least: bool
    shares: np.ndarray | None = None  # (n, 3) observed, closed, unobserved; None: unknown
    level: float = DEFAULT_LEVEL
    dispersion: float = 0.0  # of the counts, as in `Count`

    @property
    def coverage_known(self) -> bool:
        return self.shares is not None

    @property
    def unobserved(self) -> np.ndarray | None:
        return None if self.shares is None else self.shares[:, 2]

    @property
    def eligible(self) -> np.ndarray:
        """Candidates inside observed (or closed) hours only."""
        if self.shares is None:
            return np.ones(self.starts.size, dtype=bool)
        return self.shares[:, 2] <= 1e-9

    def ranked(self, top: int | None = None) -> list[tuple[float, float]]:
        """(start, expected) of eligible starts from best to worst; ties keep the earlier first."""
        key = self.expected if self.least else -self.expected
        order = np.argsort(key, kind="stable")
        order = order[self.eligible[order]]
        if top is not None:
            order = order[:top]
        return [(float(self.starts[i]), float(self.expected[i])) for i in order]

    def count(self, start: float) -> Count:
        """The full answer (interval, P(any), coverage) for the candidate starting at `start`."""
        i = int(np.argmin(np.abs(self.starts - start)))
        exposure = None if self.shares is None else Exposure(*(float(v) for v in self.shares[i]))
        return Count.of(float(self.expected[i]), exposure, self.level, self.dispersion)

    @property
    def best(self) -> tuple[float, float]:
        ranked = self.ranked(1)
        if not ranked:
            raise ValueError("no candidate start lies in hours the model observed")
        return ranked[0]


def best_times(
    model: Any,
    x: float,
    y: float,
    start: float,
    end: float,
    duration_s: float,
    step_s: float = 900.0,
    radius_m: float = 1.0,
    least: bool = False,
    max_candidates: int = 200_000,
) -> BestTimes:
    """Rank start times s in [start, end - duration] (every `step_s`) by the count near (x, y)."""
    r = _check_radius(radius_m)
    _check_interval(start, end, "the window")
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration must be positive, got {duration_s!r} s")
    if not (np.isfinite(step_s) and step_s > 0):
        raise ValueError(f"step must be positive, got {step_s!r} s")
    latest = end - duration_s
    if latest < start:
        raise ValueError(f"a {duration_s:g} s service does not fit in a {end - start:g} s window")
    count = int(np.floor((latest - start) / step_s + 1e-9)) + 1
    if count > max_candidates:
        raise ValueError(f"{count} candidate start times: use a larger step")
    starts = start + step_s * np.arange(count)
    expected = model.box_counts(x - r, x + r, y - r, y + r, starts, starts + duration_s)
    coverage = coverage_of(model)
    shares = None
    if coverage is not None:
        shares = np.column_stack(coverage.fractions(starts, starts + duration_s))
    expected = np.asarray(expected, dtype=float)
    dispersion = dispersion_of(model, (2 * r) ** 2 * duration_s)
    return BestTimes(
        starts, expected, float(duration_s), bool(least), shares, dispersion=dispersion
    )
