"""The warped-hypertime model of human presence, evaluated with numpy alone.

A model is a sum of c Gaussian kernels in space-hypertime (Vintr et al.,
ICRA 2019, eq. 5): a time t becomes the point (cos 2πt/T_k, sin 2πt/T_k) for
each period T_k, so a detection (x, y, t) is the vector

    z = (x, y, cos 2πt/T_1, sin 2πt/T_1, …, cos 2πt/T_n, sin 2πt/T_n).

The predicted number of detections in a basic volume b (cell_m² × bin_s)
around (x, y, t) is

    density(x, y, t) = Σ_j α_j u_j(z),  u_j(z) = exp(-½ (z − μ_j)ᵀ Σ_j⁻¹ (z − μ_j)),

the unnormalised kernel (peak 1), with α_j = m_j / v_j fitted in real
space-time by the trainer (eq. 7–8). This module never imports scikit-learn:
it is what robots run.

Fast grids factorise: at a fixed time the hypertime coordinates are fixed, so
each kernel is a 2-D Gaussian in space with the conditional mean
μ_s + Σ_sh Σ_hh⁻¹ (h − μ_h), the conditional precision Λ_ss and the time
factor exp(-½ (h − μ_h)ᵀ Σ_hh⁻¹ (h − μ_h)).

Time is the site's wall-clock time: people keep the clock, so the daily
pattern moves by an hour in UTC at every daylight-saving change. A model with
a `clock_tz` projects t + the zone's offset at t (`whyte.core.local_days.
WallClock`); every method still takes and returns Unix seconds. A model
without one (snapshot formats 1 and 2) projects UTC seconds, as it was fitted.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np

from whyte.core.local_days import WallClock
from whyte.query.levels import WeekdayLevels
from whyte.query.spatial import SpatialLayer
from whyte.query.watch import DailyWatch

_CHUNK = 1 << 22  # evaluation points per chunk: bounds memory to ~100 MB
MAX_UNIX_S = 1e10  # 2286-11-20: a later "time" is milliseconds (or finer), not seconds


class WhyteModel:
    """Immutable parameters of a fitted model and its numpy evaluation.

    Parameters
    ----------
    periods_s : (p,) periods in seconds, in the order of the hypertime axes.
    means : (c, 2 + 2p) cluster centres in space-hypertime.
    covariances : (c, 2 + 2p, 2 + 2p) symmetric positive definite.
    alpha : (c,) cluster weights α_j = m_j / v_j (detections per basic volume at peak).
    cell_m, bin_s : the basic volume b = cell_m² × bin_s the densities refer to.
    metadata : plain msgpack-able values (periods tried, RMSDs, coverage …).
    spatial : optional per-cell factors under the mixture (query/spatial.py); None: none.
    watch : optional hours of day the training watched, and the fallback just outside
        them (query/watch.py); None: the mixture alone everywhere.
    clock_tz : IANA zone whose wall-clock time the circles keep; None: UTC seconds.
    levels : optional factor per weekday over the mixture (query/levels.py); None: none.

    Attributes
    ----------
    periods_, means_, covariances_, alphas_ : the parameters above, read-only
        arrays, under the names `WhyteEstimator` gives them after ``fit``.
    """

    def __init__(
        self,
        periods_s,
        means,
        covariances,
        alpha,
        cell_m: float,
        bin_s: float,
        metadata: Mapping[str, Any] | None = None,
        spatial: SpatialLayer | None = None,
        watch: DailyWatch | None = None,
        clock_tz: str | None = None,
        levels: WeekdayLevels | None = None,
    ) -> None:
        periods = _frozen(periods_s, 1, "periods_s")
        # Means, covariances and weights are held at float32 precision (as
        # float64 values): far below the model's statistical error, it halves
        # the snapshot and keeps loaded models bit-identical to fitted ones.
        means = _frozen(means, 2, "means", single=True)
        covs = _frozen(covariances, 3, "covariances", single=True)
        alpha = _frozen(alpha, 1, "alpha", single=True)
        c, d = means.shape
        if d != 2 + 2 * periods.size:
            raise ValueError(
                f"means must have 2 + 2 × {periods.size} = {2 + 2 * periods.size} "
                f"columns for {periods.size} periods, got {d}"
            )
        if covs.shape != (c, d, d):
            raise ValueError(f"covariances must have shape {(c, d, d)}, got {covs.shape}")
        if alpha.shape != (c,):
            raise ValueError(f"alpha must have shape ({c},), got {alpha.shape}")
        if c == 0:
            raise ValueError("a model needs at least one cluster")
        if np.any(periods <= 0) or not np.all(np.isfinite(periods)):
            raise ValueError(f"periods_s must be finite and > 0, got {periods.tolist()}")
        if np.any(alpha < 0) or not np.all(np.isfinite(alpha)):
            raise ValueError("alpha must be finite and >= 0")
        if not (np.all(np.isfinite(means)) and np.all(np.isfinite(covs))):
            raise ValueError("means and covariances must be finite")
        if not np.allclose(covs, np.swapaxes(covs, 1, 2), rtol=1e-9, atol=1e-12):
            raise ValueError("covariances must be symmetric")
        if not (float(cell_m) > 0 and float(bin_s) > 0):
            raise ValueError(f"cell_m and bin_s must be > 0, got {cell_m}, {bin_s}")
        self.periods_, self.means_, self.covariances_, self.alphas_ = periods, means, covs, alpha
        self.cell_m, self.bin_s = float(cell_m), float(bin_s)
        self.metadata = dict(metadata or {})
        self.spatial = _checked(spatial, SpatialLayer, "spatial")
        self.watch = _checked(watch, DailyWatch, "watch")
        self.levels = _checked(levels, WeekdayLevels, "levels")
        self.clock_tz = None if clock_tz is None else str(clock_tz)
        self._clock = None if clock_tz is None else WallClock(clock_tz)
        self._prepare()

    def with_metadata(self, metadata: Mapping[str, Any]) -> WhyteModel:
        """The same model with other metadata: the read-only arrays and the derived
        precisions are shared, not validated and inverted again."""
        other = copy.copy(self)
        other.metadata = dict(metadata)
        return other

    def with_spatial(self, spatial: SpatialLayer | None) -> WhyteModel:
        """The same mixture with another spatial layer (None: the mixture alone)."""
        other = copy.copy(self)
        other.spatial = _checked(spatial, SpatialLayer, "spatial")
        return other

    def with_watch(self, watch: DailyWatch | None) -> WhyteModel:
        """The same model with another daily watch (None: no fallback outside it)."""
        other = copy.copy(self)
        other.watch = _checked(watch, DailyWatch, "watch")
        return other

    def with_levels(self, levels: WeekdayLevels | None) -> WhyteModel:
        """The same mixture with other weekday levels (None: every day at the mixture's)."""
        other = copy.copy(self)
        other.levels = _checked(levels, WeekdayLevels, "levels")
        return other

    # -- shape ----------------------------------------------------------------
    @property
    def n_clusters(self) -> int:
        return int(self.means_.shape[0])

    @property
    def n_periods(self) -> int:
        return int(self.periods_.size)

    @property
    def basic_volume_m2_s(self) -> float:
        """b = cell_m² × bin_s: the volume `density` counts detections in."""
        return self.cell_m**2 * self.bin_s

    def __repr__(self) -> str:
        hours = ", ".join(f"{p / 3600:g} h" for p in self.periods_)
        return (
            f"WhyteModel(clusters={self.n_clusters}, periods=[{hours}], "
            f"cell_m={self.cell_m:g}, bin_s={self.bin_s:g}, clock={self.clock_tz or 'UTC'})"
        )

    # -- projection -----------------------------------------------------------
    def model_time(self, t) -> np.ndarray:
        """The seconds the circles keep for Unix times t: wall-clock with a `clock_tz`."""
        t = np.asarray(t, dtype=float)
        return t if self._clock is None else self._clock.local(t)

    def project_time(self, t) -> np.ndarray:
        """Hypertime coordinates of Unix times t: shape t.shape + (2p,)."""
        return project_time(self.model_time(t), self.periods_)

    def project(self, x, y, t) -> np.ndarray:
        """Space-hypertime vectors of (x, y, t) (broadcast): shape + (2 + 2p,)."""
        x, y, t = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, t)))
        return np.concatenate([x[..., None], y[..., None], self.project_time(t)], axis=-1)

    # -- point evaluation -----------------------------------------------------
    def density(self, x, y, t) -> np.ndarray:
        """Expected detections per basic volume b around (x, y, t); broadcasts."""
        x, y, t = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, t)))
        _check_finite(x, y, t)
        check_unix_seconds(t)
        flat = [a.ravel() for a in (x, y, t)]
        out = self._density_chunked(*flat)
        if self.watch is not None:
            edge, weight = self._watch_edge(flat[2])
            held = weight > 0
            if held.any():
                fallback = weight[held] * self._density_chunked(
                    flat[0][held], flat[1][held], edge[held]
                )
                out[held] = np.maximum(out[held], fallback)
        return out.reshape(x.shape)

    def _watch_edge(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`DailyWatch.nearest` on the model's clock: the watch holds hours of its day."""
        wall = self.model_time(t)
        edge, weight = self.watch.nearest(wall)
        return t + (edge - wall), weight

    def _density_chunked(self, x, y, t) -> np.ndarray:
        out = np.empty(x.size)
        step = max(1, _CHUNK // (4 * self.means_.shape[1]))
        for lo in range(0, x.size, step):
            out[lo : lo + step] = self._density_flat(
                x[lo : lo + step], y[lo : lo + step], t[lo : lo + step]
            )
        return out

    def rate(self, x, y, t) -> np.ndarray:
        """Expected detections per m² per hour at (x, y, t); broadcasts."""
        return self.density(x, y, t) / self._volume_m2_h

    def _density_flat(self, x, y, t) -> np.ndarray:
        wall = self.model_time(t)  # once: the circles and the weekday levels both read it
        z = np.column_stack([x, y, project_time(wall, self.periods_)])
        total = np.zeros(x.size)
        for j in range(self.n_clusters):
            diff = z - self.means_[j]
            maha = np.einsum("nd,de,ne->n", diff, self._precisions[j], diff)
            total += self.alphas_[j] * np.exp(-0.5 * maha)
        if self.spatial is not None:
            total *= self.spatial.at(x, y)
        if self.levels is not None:
            total *= self.levels.at(wall)
        return total

    # -- grids (factorised) ---------------------------------------------------
    def grid_density(self, xc, yc, tc) -> np.ndarray:
        """Density at the grid of points xc × yc at times tc: shape (nt, nx, ny)."""
        xc, yc, tc = (np.asarray(a, dtype=float).ravel() for a in (xc, yc, tc))
        _check_finite(xc, yc, tc)
        check_unix_seconds(tc)
        out = self._grid_density_all(xc, yc, tc)
        if self.watch is not None:
            edge, weight = self._watch_edge(tc)
            held = weight > 0
            if held.any():
                fallback = weight[held, None, None] * self._grid_density_all(xc, yc, edge[held])
                out[held] = np.maximum(out[held], fallback)
        return out

    def _grid_density_all(self, xc, yc, tc) -> np.ndarray:
        out = np.empty((tc.size, xc.size, yc.size))
        wall = self.model_time(tc)  # once: the circles and the weekday levels both read it
        step = max(1, _CHUNK // max(1, xc.size * yc.size))
        for lo in range(0, tc.size, step):
            out[lo : lo + step] = self._grid_density_chunk(xc, yc, wall[lo : lo + step])
        if self.spatial is not None:
            out *= self.spatial.on_grid(xc, yc)
        if self.levels is not None:
            out *= self.levels.at(wall)[:, None, None]
        return out

    def component_grid(self, xc, yc, tc) -> np.ndarray:
        """Memberships u_j (without α_j) on the grid xc × yc at times tc: (c, nt, nx, ny)."""
        xc, yc, tc = (np.asarray(a, dtype=float).ravel() for a in (xc, yc, tc))
        _check_finite(xc, yc, tc)
        check_unix_seconds(tc)
        h = self.project_time(tc)
        return np.stack([self._membership_grid(j, xc, yc, h) for j in range(self.n_clusters)])

    def _grid_density_chunk(self, xc, yc, wall) -> np.ndarray:
        """The mixture at xc × yc at model times `wall` (`model_time`, not Unix s)."""
        out = np.zeros((wall.size, xc.size, yc.size))
        h = project_time(wall, self.periods_)
        for j in range(self.n_clusters):
            out += self.alphas_[j] * self._membership_grid(j, xc, yc, h)
        return out

    def _membership_grid(self, j: int, xc, yc, h) -> np.ndarray:
        log_g, centre = self._time_factor(j, h)
        dx = xc[None, :] - centre[:, 0:1]
        dy = yc[None, :] - centre[:, 1:2]
        a, b, c = self._spatial_precision[j]
        q = (a * dx * dx)[:, :, None] + (c * dy * dy)[:, None, :]
        q += (2.0 * b) * dx[:, :, None] * dy[:, None, :]
        q *= -0.5
        q += log_g[:, None, None]
        return np.exp(q, out=q)

    def _time_factor(self, j: int, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """log time factor (nt,) and conditional spatial centre (nt, 2) of cluster j."""
        mu = self.means_[j]
        if self.n_periods == 0:
            return np.zeros(h.shape[0]), np.broadcast_to(mu[:2], (h.shape[0], 2))
        dh = h - mu[2:]
        log_g = -0.5 * np.einsum("nd,de,ne->n", dh, self._hyper_precision[j], dh)
        centre = mu[:2] + dh @ self._gain[j].T
        return log_g, centre

    def map(self, x_edges, y_edges, t) -> np.ndarray:
        """Rate (detections per m² per hour) at cell centres of a map at time(s) t.

        Returns (nx, ny) for a scalar t, (nt, nx, ny) for an array of times.
        """
        xc, yc = _centres(x_edges, "x_edges"), _centres(y_edges, "y_edges")
        t_arr = np.asarray(t, dtype=float)
        maps = self.grid_density(xc, yc, t_arr.ravel()) / self._volume_m2_h
        return maps[0] if t_arr.ndim == 0 else maps.reshape(t_arr.shape + maps.shape[1:])

    def grid_counts(self, x_edges, y_edges, t_edges) -> np.ndarray:
        """Expected detections in each cell × interval: shape (nt, nx, ny).

        Integrates the density / b with Gauss–Legendre nodes in each cell and
        interval (more nodes where cells are large against the kernels' widths).
        """
        xe, ye, te = (
            _edges(e, n)
            for e, n in ((x_edges, "x_edges"), (y_edges, "y_edges"), (t_edges, "t_edges"))
        )
        qx, qy = (self._space_nodes(np.max(np.diff(e))) for e in (xe, ye))
        qt = self._time_nodes(np.max(np.diff(te)))
        xn, wx = _gauss_nodes(xe, qx)
        yn, wy = _gauss_nodes(ye, qy)
        nx, ny = xe.size - 1, ye.size - 1
        out = np.empty((te.size - 1, nx, ny))
        per_bin = qt * xn.size * yn.size
        step = max(1, _CHUNK // per_bin)
        for lo in range(0, te.size - 1, step):
            sub = te[lo : min(te.size, lo + step + 1)]
            tn, wt = _gauss_nodes(sub, qt)
            dens = self.grid_density(xn, yn, tn)  # (nt*qt, nx*qx, ny*qy)
            dens = dens.reshape(sub.size - 1, qt, nx, qx, ny, qy)
            out[lo : lo + sub.size - 1] = np.einsum(
                "aibjck,ai,bj,ck->abc",
                dens,
                wt.reshape(-1, qt),
                wx.reshape(nx, qx),
                wy.reshape(ny, qy),
                optimize=True,
            )
        return out / self.basic_volume_m2_s

    def box_counts(self, x0, x1, y0, y1, t0, t1) -> np.ndarray:
        """Expected detections in boxes [x0, x1] × [y0, y1] × [t0, t1); broadcasts."""
        arrays = np.broadcast_arrays(
            *(np.asarray(a, dtype=float) for a in (x0, x1, y0, y1, t0, t1))
        )
        _check_finite(*arrays)
        check_unix_seconds(arrays[4])
        check_unix_seconds(arrays[5])
        shape = arrays[0].shape
        bx0, bx1, by0, by1, bt0, bt1 = (a.ravel() for a in arrays)
        if np.any(bx1 < bx0) or np.any(by1 < by0) or np.any(bt1 < bt0):
            raise ValueError("box_counts needs x0 <= x1, y0 <= y1 and t0 <= t1")
        if bx0.size == 0:
            return np.zeros(shape)
        qx = self._space_nodes(np.max(bx1 - bx0))
        qy = self._space_nodes(np.max(by1 - by0))
        qt = self._time_nodes(np.max(bt1 - bt0))
        ux, wx = np.polynomial.legendre.leggauss(qx)
        uy, wy = np.polynomial.legendre.leggauss(qy)
        ut, wt = np.polynomial.legendre.leggauss(qt)
        w = (wx[:, None, None] * wy[None, :, None] * wt[None, None, :]).ravel() / 8.0
        per_box = w.size
        out = np.empty(bx0.size)
        step = max(1, _CHUNK // (per_box * 4))
        for lo in range(0, bx0.size, step):
            sl = slice(lo, lo + step)
            xs = _affine(bx0[sl], bx1[sl], ux)[:, :, None, None]
            ys = _affine(by0[sl], by1[sl], uy)[:, None, :, None]
            ts = _affine(bt0[sl], bt1[sl], ut)[:, None, None, :]
            dens = self.density(xs, ys, ts).reshape(xs.shape[0], -1)
            vol = (bx1[sl] - bx0[sl]) * (by1[sl] - by0[sl]) * (bt1[sl] - bt0[sl])
            out[sl] = dens @ w * vol
        return (out / self.basic_volume_m2_s).reshape(shape)

    # -- internals ------------------------------------------------------------
    @property
    def _volume_m2_h(self) -> float:
        return self.cell_m**2 * self.bin_s / 3600.0

    def _prepare(self) -> None:
        _c, d = self.means_.shape
        try:
            np.linalg.cholesky(self.covariances_)
        except np.linalg.LinAlgError:
            raise ValueError("covariances must be positive definite") from None
        self._precisions = np.linalg.inv(self.covariances_)
        self._precisions = 0.5 * (self._precisions + np.swapaxes(self._precisions, 1, 2))
        lss = self._precisions[:, :2, :2]
        self._spatial_precision = np.stack([lss[:, 0, 0], lss[:, 0, 1], lss[:, 1, 1]], axis=1)
        cond_var = np.linalg.inv(lss)
        self._sigma_space_min = float(np.sqrt(np.min(np.linalg.eigvalsh(cond_var))))
        if d > 2:
            s_hh = self.covariances_[:, 2:, 2:]
            self._hyper_precision = np.linalg.inv(s_hh)
            self._gain = self.covariances_[:, :2, 2:] @ self._hyper_precision  # Σ_sh Σ_hh⁻¹
            # The time scale on which a kernel changes at a fixed place: its
            # hypertime width, or the time its spatial centre takes to move by
            # its spatial width (the centre moves with gain Σ_sh Σ_hh⁻¹).
            sigma_h = np.sqrt(np.min(np.linalg.eigvalsh(s_hh), axis=1))
            sigma_s = np.sqrt(np.min(np.linalg.eigvalsh(cond_var), axis=1))
            gain = np.linalg.norm(self._gain, ord=2, axis=(1, 2))
            self._sigma_hyper_min = float(
                np.min(np.minimum(sigma_h, sigma_s / np.maximum(gain, 1e-12)))
            )
        for name in ("periods_", "means_", "covariances_", "alphas_"):
            getattr(self, name).flags.writeable = False

    def _space_nodes(self, extent_m: float) -> int:
        scale_m = self._sigma_space_min
        if self.spatial is not None:  # enough nodes to see each layer cell a box covers
            scale_m = min(scale_m, self.spatial.cell_m)
        return int(np.clip(np.ceil(2.0 * extent_m / scale_m) + 1, 1, 16))

    def _time_nodes(self, extent_s: float) -> int:
        if self.n_periods == 0:
            return 1
        scale_s = self._sigma_hyper_min * float(np.min(self.periods_)) / (2 * np.pi)
        return int(np.clip(np.ceil(2.0 * extent_s / max(scale_s, 1e-9)) + 1, 1, 32))


def project_time(t, periods_s) -> np.ndarray:
    """(cos 2πt/T_k, sin 2πt/T_k) for each period: shape t.shape + (2p,).

    `t` is in the model's time (`WhyteModel.model_time`), not necessarily UTC.

    The phase is reduced modulo each period first, in float64, so t and t + T
    project to the same point to rounding.
    """
    t = np.asarray(t, dtype=float)
    periods = np.asarray(periods_s, dtype=float).ravel()
    out = np.empty((*t.shape, 2 * periods.size))
    for k, period in enumerate(periods):
        phase = 2 * np.pi * (np.mod(t, period) / period)
        out[..., 2 * k] = np.cos(phase)
        out[..., 2 * k + 1] = np.sin(phase)
    return out


def _checked(value: Any, kind: type, name: str) -> Any:
    if value is not None and not isinstance(value, kind):
        raise ValueError(f"{name} must be a {kind.__name__} or None, got {type(value).__name__}")
    return value


def _frozen(a, ndim: int, name: str, single: bool = False) -> np.ndarray:
    arr = np.array(a, dtype="<f8", copy=True)
    if single:
        with np.errstate(over="ignore"):
            arr = arr.astype("<f4").astype("<f8")
    if arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-dimensional, got shape {arr.shape}")
    return arr


def check_unix_seconds(t: np.ndarray) -> None:
    """Refuse times that cannot be Unix seconds, on the fit's side and the query's alike.

    Past `MAX_UNIX_S` (the year 2286) a time is milliseconds (1.5e12 in 2017)
    or finer, which read as seconds would be tens of thousands of years away.
    Earlier times, even negative ones, are accepted: simulations may start at 0.
    """
    t = np.asarray(t, dtype=float)
    if t.size == 0:
        return
    worst = float(np.max(np.abs(t)))
    if worst > MAX_UNIX_S:  # NaN compares False: the finite checks report it
        raise ValueError(
            f"times must be Unix seconds, got {worst:.6g}: after the year 2286 "
            "(milliseconds? divide by 1000)"
        )


def _check_finite(*arrays: np.ndarray) -> None:
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise ValueError("coordinates and times must be finite (no NaN or inf)")


def _edges(edges, name: str) -> np.ndarray:
    e = np.asarray(edges, dtype=float).ravel()
    if e.size < 2 or not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0):
        raise ValueError(f"{name} must be at least 2 finite, strictly increasing values")
    return e


def _centres(edges, name: str) -> np.ndarray:
    e = _edges(edges, name)
    return 0.5 * (e[:-1] + e[1:])


def _gauss_nodes(edges: np.ndarray, q: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes in each interval (flattened) and weights summing to its length."""
    u, w = np.polynomial.legendre.leggauss(q)
    lo, hi = edges[:-1, None], edges[1:, None]
    nodes = lo + (hi - lo) * (0.5 * (u[None, :] + 1.0))
    return nodes.ravel(), (0.5 * w[None, :] * (hi - lo)).ravel()


def _affine(lo: np.ndarray, hi: np.ndarray, u: np.ndarray) -> np.ndarray:
    return lo[:, None] + (hi - lo)[:, None] * (0.5 * (u[None, :] + 1.0))
