"""The person-sized disc each detection stands for (the model's known spatial kernel).

The paper replaces every detection by a set of points filling a 0.5 m disc (a
person is an obstacle with a body). The disc is a known kernel, so fitting
never needs the materialised points: a uniform disc of radius r has zero mean
and covariance r²/4 on each axis (`disc_covariance`), which the fit adds to
the spatial covariance. Histograms use the stencil (`disc_stencil`), which
spreads each detection's weight over equally weighted points whose second
moment equals the disc's exactly (the store's `expansion.expand`).

numpy only: query peers, the store and the trainer all use it.
"""

from __future__ import annotations

import numpy as np

DEFAULT_POINTS = 19  # centre + rings of 6 and 12: fine enough for 0.1 m histogram cells


def disc_covariance(diameter_m: float) -> float:
    """Per-axis variance (m²) of a uniform disc of this diameter: r²/4."""
    _check_diameter(diameter_m)
    r = 0.5 * float(diameter_m)
    return r * r / 4.0


def disc_stencil(diameter_m: float, points: int = DEFAULT_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (dx, dy) in metres of `points` equally weighted points filling the disc.

    Points lie on concentric rings (a centre point, then rings of 6, 12, 18 …,
    the remainder on the outermost ring), each ring equally spaced, so the
    stencil has zero mean and an isotropic second moment; radii are scaled so
    that the per-axis variance equals `disc_covariance(diameter_m)` exactly.
    `points=1` means no expansion (the centre only).
    """
    _check_diameter(diameter_m)
    if isinstance(points, bool) or not isinstance(points, int | np.integer) or points < 1:
        raise ValueError(f"points must be a positive integer, got {points!r}")
    if points == 2:
        raise ValueError("points must be 1 or at least 3 (two points cannot fill a disc evenly)")
    if points == 1 or diameter_m == 0:
        return np.zeros(points), np.zeros(points)
    rings = _ring_sizes(int(points))
    # Equal-area annuli: ring k sits at the radius that halves its annulus' area.
    bounds = np.sqrt(np.cumsum([0, *rings]) / points)
    radii = np.sqrt(0.5 * (bounds[:-1] ** 2 + bounds[1:] ** 2))
    if rings[0] == 1:
        radii[0] = 0.0
    dx, dy = [], []
    for k, (n, rho) in enumerate(zip(rings, radii, strict=True)):
        phase = 0.5 * k * 2 * np.pi / n  # stagger rings
        angles = phase + 2 * np.pi * np.arange(n) / n
        dx.append(rho * np.cos(angles))
        dy.append(rho * np.sin(angles))
    dx, dy = np.concatenate(dx), np.concatenate(dy)
    second = float(np.mean(dx**2 + dy**2)) / 2.0  # per-axis variance of the unit stencil
    scale = np.sqrt(disc_covariance(diameter_m) / second)
    dx, dy = dx * scale, dy * scale
    dx[np.abs(dx) < 1e-15] = 0.0
    dy[np.abs(dy) < 1e-15] = 0.0
    return dx, dy


def _ring_sizes(points: int) -> list[int]:
    if points < 7:
        return [points]
    rings, left, k = [1], points - 1, 1
    while left > 0:
        n = 6 * k
        if left - n < 3 and left - n != 0:  # a tiny remainder joins this ring
            n = left
        n = min(n, left)
        rings.append(n)
        left -= n
        k += 1
    return rings


def _check_diameter(diameter_m: float) -> None:
    d = float(diameter_m)
    if not np.isfinite(d) or d < 0:
        raise ValueError(f"diameter_m must be a finite number >= 0, got {diameter_m!r}")
