"""The questions a query peer answers, as pure functions of a model (numpy only).

- ``expected_near``: expected people detections in a square around a point
  during an interval;
- ``presence_map``: the predicted presence rate over an area at one time;
- ``best_times``: start times of a service of given duration at a point,
  ranked by the people it would meet (the scheduling question of the paper).

"Near (x, y)" is always the axis-aligned square of half-side ``radius_m``
centred on (x, y) — side 2 x radius_m — because the model integrates boxes
exactly (``WhyteModel.box_counts``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "BestTimes",
    "PresenceMap",
    "best_times",
    "expected_near",
    "model_bounds",
    "presence_map",
]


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
    model: Any, x: float, y: float, t0: float, t1: float, radius_m: float = 1.0
) -> float:
    """Expected detections in [x ± r] x [y ± r] during [t0, t1) (Unix seconds)."""
    r = _check_radius(radius_m)
    _check_interval(t0, t1)
    return float(model.box_counts(x - r, x + r, y - r, y + r, t0, t1))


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

    @property
    def cell_m(self) -> tuple[float, float]:
        return float(self.x_edges[1] - self.x_edges[0]), float(self.y_edges[1] - self.y_edges[0])

    @property
    def per_cell_hour(self) -> np.ndarray:
        """Expected detections per cell per hour, (nx, ny)."""
        dx, dy = self.cell_m
        return self.rate * dx * dy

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
    return PresenceMap(float(t), xe, ye, np.asarray(model.map(xe, ye, float(t))))


@dataclass(frozen=True)
class BestTimes:
    """Candidate start times and the expected detections a service starting then meets."""

    starts: np.ndarray  # (n,) Unix seconds
    expected: np.ndarray  # (n,)
    duration_s: float
    least: bool

    def ranked(self, top: int | None = None) -> list[tuple[float, float]]:
        """(start, expected) from best to worst; ties keep the earlier start first."""
        key = self.expected if self.least else -self.expected
        order = np.argsort(key, kind="stable")
        if top is not None:
            order = order[:top]
        return [(float(self.starts[i]), float(self.expected[i])) for i in order]

    @property
    def best(self) -> tuple[float, float]:
        return self.ranked(1)[0]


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
    return BestTimes(starts, np.asarray(expected, dtype=float), float(duration_s), bool(least))
