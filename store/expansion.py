"""Neighbourhood expansion: each detection materialised as the points of its disc.

The disc itself (covariance, stencil) is the model's kernel, `whyte.query.disc`;
this module spreads detections over its stencil for histograms and for shards
read back expanded. numpy only.
"""

from __future__ import annotations

import numpy as np

from whyte.query.disc import DEFAULT_POINTS, disc_stencil


def expand(t, x, y, weights=None, diameter_m: float = 0.5, points: int = DEFAULT_POINTS):
    """Materialise the discs: each detection's weight spread over its stencil.

    Returns (t, x, y, w), each of length n × points; the weights sum to the
    input weights' sum (weight-preserving). Point i's copies are contiguous.
    """
    t, x, y = (np.asarray(a, dtype=float).ravel() for a in (t, x, y))
    if not (t.size == x.size == y.size):
        raise ValueError(f"t, x, y must have the same length, got {t.size}, {x.size}, {y.size}")
    w = np.ones(t.size) if weights is None else np.asarray(weights, dtype=float).ravel()
    if w.size != t.size:
        raise ValueError(f"weights must have the length of t ({t.size}), got {w.size}")
    dx, dy = disc_stencil(diameter_m, points)
    p = dx.size
    return (
        np.repeat(t, p),
        (x[:, None] + dx).ravel(),
        (y[:, None] + dy).ravel(),
        np.repeat(w / p, p),
    )
