"""The paper's per-cell baselines: Mean, Hist and FreMEn.

Each baseline is a grid of independent temporal models, one per spatial cell,
as in the paper (sec. III) and the authors' benchmark: the cells of a model
with cell size ``cell_m`` are the squares ``[i c, (i+1) c) x [j c, (j+1) c)``
of a lattice anchored at the origin, so a model fitted at that size predicts
any grid whose edges lie on the same lattice. Only cells that saw detections
are stored; every other cell predicts zero (what each baseline would learn
from an all-zero history).

Time is handled through *exposure*: the training histogram has one column
per time bin of length ``bin_s`` that overlaps the observed domain, and each
column knows how many of its seconds were observed. Rates are counts divided
by observed seconds, so unobserved time (a robot away at night) is never
learned as "no people"; closed hours, declared as observed, are.

- ``Mean``: one rate per cell, its count over its observed time.
- ``Hist``: the (local) day split into ``h`` equal intervals; one rate per
  interval; an interval never observed falls back to the cell's mean rate.
- ``FreMEn``: rate(t) = g0 + Σ 2|g_k| cos(2π t / T_k + arg g_k) (t in the
  site's wall-clock seconds, as whyte's circles keep time) over the
  ``f`` strongest components of the non-uniform spectrum of the cell's
  history (candidate periods 1 week / n down to ``min_period_s``), clipped at
  zero and rescaled so that it integrates to the cell's count over the
  observed training time (the authors' benchmark does the same).

``cell_series`` builds the training histogram once; ``fit_series`` lets the
parameter search refit from it cheaply.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from whyte.core.local_days import WallClock
from whyte.trainer.domain import Domain

__all__ = ["CellSeries", "FreMEn", "Hist", "Mean", "cell_series", "fremen_periods"]

DAY_S = 86_400.0
WEEK_S = 7 * DAY_S
FLOAT_BYTES = 8  # parameters are stored as float64
SUBSTEP_S = 600.0  # prediction integrates rates over sub-steps of at most 10 min

Span = tuple[float, float]


@dataclass(frozen=True)
class CellSeries:
    """Training counts of the occupied cells per observed time bin.

    ``counts[c, k]`` is the (weighted) count in cell ``(ix[c], iy[c])`` during
    bin ``[starts[k], starts[k] + bin_s)``, of which ``exposure_s[k]`` seconds
    were observed (> 0 for every kept bin).
    """

    cell_m: float
    bin_s: float
    ix: np.ndarray  # (cells,) int64 lattice column
    iy: np.ndarray  # (cells,) int64 lattice row
    starts: np.ndarray  # (bins,) bin start times, s
    exposure_s: np.ndarray  # (bins,) observed seconds in each bin
    counts: np.ndarray  # (cells, bins)

    @property
    def keys(self) -> np.ndarray:
        return _cell_keys(self.ix, self.iy)


def cell_series(
    t,
    x,
    y,
    w,
    observed: Sequence[Span],
    cell_m: float,
    bin_s: float,
    origin_s: float | None = None,
    cells: np.ndarray | None = None,
) -> CellSeries:
    """Histogram detections into lattice cells x time bins over the observed spans.

    Bins are aligned to ``origin_s`` (default: the epoch, as the whyte model's);
    detections outside the observed spans are ignored. ``cells`` (keys from
    ``CellSeries.keys``) fixes the set of cells, e.g. to share it across the
    folds of a cross-validation; by default it is the set of occupied cells.
    """
    _check_positive(cell_m=cell_m, bin_s=bin_s)
    t, x, y = (np.asarray(a, float).ravel() for a in (t, x, y))
    w = np.ones(t.size) if w is None else np.asarray(w, float).ravel()
    spans = _clean_spans(observed)
    if origin_s is None:
        origin_s = 0.0
    starts, exposure = _observed_bins(spans, origin_s, bin_s)
    slot = _slot_of(t, starts, bin_s)
    inside = (slot >= 0) & _in_spans(t, spans)
    ix = np.floor(x[inside] / cell_m).astype(np.int64)
    iy = np.floor(y[inside] / cell_m).astype(np.int64)
    keys = _cell_keys(ix, iy)
    cells = np.unique(keys) if cells is None else np.asarray(cells, np.int64)
    row = np.searchsorted(cells, keys)
    row = np.minimum(row, max(cells.size - 1, 0))
    known = cells.size > 0
    keep = (cells[row] == keys) if known else np.zeros(keys.size, bool)
    counts = np.bincount(
        row[keep] * starts.size + slot[inside][keep],
        weights=w[inside][keep],
        minlength=cells.size * starts.size,
    ).reshape(cells.size, starts.size)
    cx, cy = _split_keys(cells)
    return CellSeries(float(cell_m), float(bin_s), cx, cy, starts, exposure, counts)


class _CellModel:
    """Shared machinery: fitting from points, prediction on lattice grids, size."""

    name = "cell"

    def __init__(self, cell_m: float = 0.5, bin_s: float = 600.0, tz: str = "UTC") -> None:
        self.cell_m = cell_m
        self.bin_s = bin_s
        self.tz = tz

    # -- fitting ----------------------------------------------------------------
    def fit(self, t, x, y, weights=None, domain: Domain | None = None):
        """Fit on detections (t, x, y) with optional weights over a training domain.

        The domain's counted time (observed and closed spans) is the training
        time; its bounds are the modelled area (for the model size). Without a
        domain it is estimated from the detections (``Domain.from_data``).
        """
        t = np.asarray(t, float).ravel()
        if t.size == 0:
            raise ValueError(f"{self.name}: no training detections")
        if domain is None:
            domain = Domain.from_data(t, x, y)
        spans = [tuple(s) for s in domain.counted]
        series = cell_series(t, x, y, weights, spans, self.cell_m, self.bin_s)
        return self.fit_series(series, domain.bounds)

    def fit_series(
        self, series: CellSeries, bounds: tuple[float, float, float, float] | None = None
    ):
        """Fit from a prebuilt training histogram (the parameter search reuses one)."""
        if series.exposure_s.size == 0:
            raise ValueError(f"{self.name}: the observed training time is empty")
        self.cell_m, self.bin_s = series.cell_m, series.bin_s
        self.ix_, self.iy_ = series.ix, series.iy
        self.total_ = series.counts.sum(axis=1)
        self.bounds_ = _bounds_of(series) if bounds is None else tuple(float(b) for b in bounds)
        self._fit_rates(series)
        return self

    def _fit_rates(self, series: CellSeries) -> None:
        raise NotImplementedError

    # -- prediction -------------------------------------------------------------
    def bin_counts(self, starts: np.ndarray, length_s: float) -> np.ndarray:
        """Expected counts of the stored cells in bins [s, s + length_s): (cells, bins)."""
        self._check_fitted()
        starts = np.asarray(starts, float).ravel()
        n_sub = max(1, int(np.ceil(length_s / SUBSTEP_S)))
        step = length_s / n_sub
        mids = (starts[:, None] + (np.arange(n_sub) + 0.5) * step).ravel()
        rate = self._rate_at(mids)  # (cells, bins * n_sub), per second
        return rate.reshape(rate.shape[0], starts.size, n_sub).sum(axis=2) * step

    def series_counts(self, series: CellSeries) -> np.ndarray:
        """Expected counts for the observed part of each bin of another series' cells."""
        full = self.bin_counts(series.starts, series.bin_s) * (series.exposure_s / series.bin_s)
        out = np.zeros((series.ix.size, series.starts.size))
        row, found = _lookup(self.keys_, series.keys)
        out[found] = full[row[found]]
        return out

    def grid_counts(self, x_edges, y_edges, t_edges) -> np.ndarray:
        """Expected counts per grid box, shape (nt, nx, ny).

        Spatial edges must lie on the model's lattice (multiples of cell_m,
        spacing a multiple of cell_m); time edges are free.
        """
        self._check_fitted()
        ex, ey = (self._lattice_edges(e, axis) for e, axis in ((x_edges, "x"), (y_edges, "y")))
        t_edges = np.asarray(t_edges, float).ravel()
        if t_edges.size < 2 or np.any(np.diff(t_edges) <= 0):
            raise ValueError("t_edges must be increasing with at least 2 entries")
        nx, ny, nt = ex.size - 1, ey.size - 1, t_edges.size - 1
        ox = np.searchsorted(ex, self.ix_, side="right") - 1
        oy = np.searchsorted(ey, self.iy_, side="right") - 1
        keep = (ox >= 0) & (ox < nx) & (oy >= 0) & (oy < ny)
        out = np.zeros((nx * ny, nt))
        if keep.any():
            per_cell = self._counts_between(t_edges, keep)
            np.add.at(out, ox[keep] * ny + oy[keep], per_cell)
        return out.reshape(nx, ny, nt).transpose(2, 0, 1)

    def model_bytes(self, cell_m: float) -> int:
        """Bytes of a dense grid of this model over the modelled area at ``cell_m``.

        Counted as the paper's Table I does: every cell of the area's grid holds
        the model's parameters (float64), occupied or not.
        """
        self._check_fitted()
        _check_positive(cell_m=cell_m)
        x0, x1, y0, y1 = self.bounds_
        cols = int(np.floor(x1 / cell_m) - np.floor(x0 / cell_m)) + 1
        rows = int(np.floor(y1 / cell_m) - np.floor(y0 / cell_m)) + 1
        return cols * rows * self.params_per_cell() * FLOAT_BYTES

    def params_per_cell(self) -> int:
        raise NotImplementedError

    @property
    def keys_(self) -> np.ndarray:
        return _cell_keys(self.ix_, self.iy_)

    # -- internals --------------------------------------------------------------
    def _rate_at(self, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _counts_between(self, t_edges: np.ndarray, keep: np.ndarray) -> np.ndarray:
        lengths = np.diff(t_edges)
        if np.allclose(lengths, lengths[0]):
            return self.bin_counts(t_edges[:-1], float(lengths[0]))[keep]
        cols = [
            self.bin_counts(t_edges[k : k + 1], float(lengths[k]))[keep]
            for k in range(lengths.size)
        ]
        return np.concatenate(cols, axis=1)

    def _lattice_edges(self, edges, axis: str) -> np.ndarray:
        edges = np.asarray(edges, float).ravel()
        idx = np.rint(edges / self.cell_m)
        if (
            edges.size < 2
            or np.any(np.abs(edges / self.cell_m - idx) > 1e-6)
            or np.any(np.diff(idx) <= 0)
        ):
            raise ValueError(f"{axis}_edges must be increasing multiples of cell_m={self.cell_m}")
        return idx.astype(np.int64)

    def _check_fitted(self) -> None:
        if not hasattr(self, "ix_"):
            raise RuntimeError(f"this {type(self).__name__} is not fitted yet; call fit first")


class Mean(_CellModel):
    """One constant rate per cell."""

    name = "mean"

    def _fit_rates(self, series: CellSeries) -> None:
        self.rate_ = series.counts.sum(axis=1) / series.exposure_s.sum()

    def _rate_at(self, t: np.ndarray) -> np.ndarray:
        return np.repeat(self.rate_[:, None], t.size, axis=1)

    def params_per_cell(self) -> int:
        return 1

    def params(self) -> dict:
        return {}


class Hist(_CellModel):
    """The day split into ``intervals`` equal parts (local time), one rate per part."""

    name = "hist"

    def __init__(
        self, intervals: int = 24, cell_m: float = 0.5, bin_s: float = 600.0, tz: str = "UTC"
    ) -> None:
        super().__init__(cell_m, bin_s, tz)
        self.intervals = intervals

    def _fit_rates(self, series: CellSeries) -> None:
        h = int(self.intervals)
        if h < 1:
            raise ValueError(f"hist: intervals must be >= 1, got {self.intervals}")
        part = self._part_of(series.starts + 0.5 * series.bin_s)
        seen = np.bincount(part, weights=series.exposure_s, minlength=h)
        counts = series.counts @ (part[:, None] == np.arange(h)[None, :])  # (cells, h)
        mean = series.counts.sum(axis=1) / series.exposure_s.sum()
        with np.errstate(divide="ignore", invalid="ignore"):
            rate = counts / seen
        self.rate_ = np.where(seen > 0, rate, mean[:, None])
        self.seen_s_ = seen

    def _part_of(self, t: np.ndarray) -> np.ndarray:
        day = np.mod(WallClock(self.tz).local(t), DAY_S)
        return np.minimum((day / DAY_S * self.intervals).astype(np.int64), self.intervals - 1)

    def _rate_at(self, t: np.ndarray) -> np.ndarray:
        # A time belongs to the part of its training bin's centre, as the counts did:
        # this keeps the mass exact when parts do not line up with bins.
        centre = (np.floor(t / self.bin_s) + 0.5) * self.bin_s
        return self.rate_[:, self._part_of(centre)]

    def params_per_cell(self) -> int:
        return int(self.intervals)

    def params(self) -> dict:
        return {"h": int(self.intervals)}


def fremen_periods(min_period_s: float = 7200.0, longest_s: float = WEEK_S) -> np.ndarray:
    """Candidate periods longest / n for n = 1, 2, … down to ``min_period_s`` (84 by default)."""
    n = int(np.floor(longest_s / min_period_s + 1e-9))
    return longest_s / np.arange(1, n + 1)


class FreMEn(_CellModel):
    """Per-cell spectral model with the ``components`` strongest periods."""

    name = "fremen"

    def __init__(
        self,
        components: int = 2,
        cell_m: float = 0.5,
        bin_s: float = 600.0,
        tz: str = "UTC",
        min_period_s: float = 7200.0,
    ) -> None:
        super().__init__(cell_m, bin_s, tz)
        self.components = components
        self.min_period_s = min_period_s

    def _fit_rates(self, series: CellSeries) -> None:
        spectrum = fremen_spectrum(series, fremen_periods(self.min_period_s), self.tz)
        self._fit_from_spectrum(series, spectrum)

    def _fit_from_spectrum(self, series: CellSeries, spectrum: FremenSpectrum) -> FreMEn:
        f = int(self.components)
        if not 0 <= f <= spectrum.gamma.shape[1]:
            raise ValueError(
                f"fremen: components must be in 0..{spectrum.gamma.shape[1]}, got {self.components}"
            )
        amp = np.abs(spectrum.gamma)
        top = np.argsort(-amp, axis=1, kind="stable")[:, :f]
        rows = np.arange(amp.shape[0])[:, None]
        self.mean_rate_ = spectrum.mean_rate
        self.omega_ = 2 * np.pi / spectrum.periods_s[top]  # (cells, f) rad/s
        self.amp_ = 2 * amp[rows, top]
        self.phase_ = np.angle(spectrum.gamma[rows, top])
        self._prepare_basis(spectrum.periods_s, top)
        self.scale_ = np.ones(amp.shape[0])
        expected = self.bin_counts(series.starts, series.bin_s) @ (series.exposure_s / series.bin_s)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.scale_ = np.where(expected > 0, self.total_ / expected, 0.0)
        return self

    def _prepare_basis(self, periods_s: np.ndarray, top: np.ndarray) -> None:
        """Coefficients on the periods any cell uses, so rates are one matrix product.

        cos(w t + phi) = cos(w t) cos(phi) - sin(w t) sin(phi): with the cos and
        sin of each used period over the times as rows, every cell's rate is
        its coefficient row times that basis (cells share the 84 candidates).
        """
        used, column = np.unique(top, return_inverse=True)
        column = column.reshape(top.shape)
        coef = np.zeros((top.shape[0], 2 * used.size))
        rows = np.repeat(np.arange(top.shape[0]), top.shape[1])
        coef[rows, 2 * column.ravel()] = (self.amp_ * np.cos(self.phase_)).ravel()
        coef[rows, 2 * column.ravel() + 1] = (-self.amp_ * np.sin(self.phase_)).ravel()
        self.basis_periods_s_ = np.asarray(periods_s, float)[used]
        self._coef = coef

    def _rate_at(self, t: np.ndarray) -> np.ndarray:
        basis = np.empty((2 * self.basis_periods_s_.size, t.size))
        t = WallClock(self.tz).local(t)
        for k, period in enumerate(self.basis_periods_s_):
            phase = 2 * np.pi * (np.mod(t, period) / period)  # reduced first: t is ~1e9 s
            basis[2 * k], basis[2 * k + 1] = np.cos(phase), np.sin(phase)
        rate = self._coef @ basis
        rate += self.mean_rate_[:, None]
        np.maximum(rate, 0.0, out=rate)
        rate *= self.scale_[:, None]
        return rate

    def params_per_cell(self) -> int:
        return 2 + 3 * int(self.components)  # mean, scale; period, amplitude, phase each

    def params(self) -> dict:
        return {"f": int(self.components)}

    def periods_found(self) -> dict[float, float]:
        """Share of the count held by cells whose strongest component has each period (h)."""
        if self.omega_.shape[1] == 0 or self.total_.sum() <= 0:
            return {}
        hours = np.round(2 * np.pi / self.omega_[:, 0] / 3600.0, 2)
        share: dict[float, float] = {}
        for value in np.unique(hours):
            share[float(value)] = float(self.total_[hours == value].sum() / self.total_.sum())
        return dict(sorted(share.items(), key=lambda kv: -kv[1]))


@dataclass(frozen=True)
class FremenSpectrum:
    """g per cell and candidate period, for the rate per second (non-uniform transform)."""

    periods_s: np.ndarray  # (periods,)
    mean_rate: np.ndarray  # (cells,) g0, per second
    gamma: np.ndarray  # (cells, periods) complex, per second


def fremen_spectrum(series: CellSeries, periods_s: np.ndarray, tz: str = "UTC") -> FremenSpectrum:
    """g_τ = Σ_k (c_k - g0 e_k) exp(-2πi t_k / T_τ) / Σ_k e_k over the observed bins.

    This is FreMEn's transform of the rate series c_k / e_k, each bin weighted
    by its observed time e_k, so partly observed bins count for what they saw;
    t_k is the wall-clock time (zone `tz`) of bin k's centre.
    """
    exposure = series.exposure_s
    centres = WallClock(tz).local(series.starts + 0.5 * series.bin_s)
    mean_rate = series.counts.sum(axis=1) / exposure.sum()
    residual = series.counts - mean_rate[:, None] * exposure[None, :]
    basis = np.exp(-2j * np.pi * centres[:, None] / periods_s[None, :])  # (bins, periods)
    gamma = (residual @ basis) / exposure.sum()
    return FremenSpectrum(np.asarray(periods_s, float), mean_rate, gamma)


def fremen_from_spectrum(
    series: CellSeries, spectrum: FremenSpectrum, components: int, tz: str = "UTC"
) -> FreMEn:
    """A fitted FreMEn reusing a spectrum (the parameter search varies only f)."""
    model = FreMEn(components, series.cell_m, series.bin_s, tz)
    model.ix_, model.iy_ = series.ix, series.iy
    model.total_ = series.counts.sum(axis=1)
    model.bounds_ = _bounds_of(series)
    return model._fit_from_spectrum(series, spectrum)


# -- helpers ----------------------------------------------------------------------
_KEY_SHIFT = np.int64(1 << 30)


def _cell_keys(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    """One sortable int64 per lattice cell (ix, iy each within +-2^30)."""
    return (np.asarray(ix, np.int64) + _KEY_SHIFT) * (2 * _KEY_SHIFT) + (
        np.asarray(iy, np.int64) + _KEY_SHIFT
    )


def _split_keys(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keys = np.asarray(keys, np.int64)
    return keys // (2 * _KEY_SHIFT) - _KEY_SHIFT, keys % (2 * _KEY_SHIFT) - _KEY_SHIFT


def _lookup(known: np.ndarray, wanted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``wanted`` keys in the sorted ``known`` keys, and which were found."""
    if known.size == 0:
        return np.zeros(wanted.size, np.int64), np.zeros(wanted.size, bool)
    row = np.minimum(np.searchsorted(known, wanted), known.size - 1)
    return row, known[row] == wanted


def _bounds_of(series: CellSeries) -> tuple[float, float, float, float]:
    """The occupied cells' extent, when no modelled area was given."""
    if series.ix.size == 0:
        return (0.0, series.cell_m, 0.0, series.cell_m)
    c = series.cell_m
    return (
        float(series.ix.min() * c),
        float((series.ix.max() + 1) * c - 1e-9),
        float(series.iy.min() * c),
        float((series.iy.max() + 1) * c - 1e-9),
    )


def _clean_spans(spans: Sequence[Span]) -> list[Span]:
    """Sorted, merged, non-empty spans."""
    out: list[list[float]] = []
    for t0, t1 in sorted((float(a), float(b)) for a, b in spans):
        if t1 <= t0:
            continue
        if out and t0 <= out[-1][1]:
            out[-1][1] = max(out[-1][1], t1)
        else:
            out.append([t0, t1])
    return [(a, b) for a, b in out]


def _observed_bins(spans: list[Span], origin_s: float, bin_s: float):
    """Starts and observed seconds of the bins (aligned to origin) that overlap the spans."""
    if not spans:
        return np.empty(0), np.empty(0)
    first = np.floor((spans[0][0] - origin_s) / bin_s)
    last = np.ceil((spans[-1][1] - origin_s) / bin_s)
    starts = origin_s + bin_s * np.arange(first, last)
    exposure = np.zeros(starts.size)
    for t0, t1 in spans:
        exposure += np.clip(np.minimum(starts + bin_s, t1) - np.maximum(starts, t0), 0.0, None)
    keep = exposure > 1e-9
    return starts[keep], exposure[keep]


def _slot_of(t: np.ndarray, starts: np.ndarray, bin_s: float) -> np.ndarray:
    """Index of the kept bin holding each time, or -1."""
    if starts.size == 0:
        return np.full(t.size, -1, np.int64)
    k = np.searchsorted(starts, t, side="right") - 1
    ok = (k >= 0) & (t < starts[np.maximum(k, 0)] + bin_s)
    return np.where(ok, k, -1)


def _in_spans(t: np.ndarray, spans: list[Span]) -> np.ndarray:
    inside = np.zeros(t.size, bool)
    for t0, t1 in spans:
        inside |= (t >= t0) & (t < t1)
    return inside


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
