"""Fitting the spatial layer (query/spatial.py): per-cell factors under the mixture.

With the mixture's predicted counts μ_c and the observed counts y_c of cell c
summed over the training watch, and a Gamma(a, a) prior on the factor
(mean 1: the mixture is right unless the data say otherwise), the posterior
mean of the factor is

    s_c = (y_c + a) / (μ_c + a).

A busy cell the mixture blurs (y ≫ μ) is raised, an empty cell it spills
into is lowered, and a cell with few counts either way stays near 1. The
prior strength `a` (in detections) is chosen by the structure selection on
held-out days (trainer/select.py), as is whether to have a layer at all.
Cells outside the domain's space keep 1. A grid of more than `LAYER_CELLS`
cells is coarsened by 2 × 2 blocks until it fits the snapshot budget.
"""

from __future__ import annotations

import numpy as np

from whyte.query.spatial import SpatialLayer

LAYER_CELLS = 4096  # at most this many cells (int8 each, before compression)


def fit_layer(
    observed: np.ndarray,
    predicted: np.ndarray,
    inside: np.ndarray,
    origin: tuple[float, float],
    cell_m: float,
    prior: float,
) -> SpatialLayer:
    """The layer from observed and predicted counts per cell (nx, ny) over the training watch.

    `inside` (nx, ny) marks the cells of the domain; `origin` is the grid's
    lower-left corner (m); `prior` is the Gamma prior's strength a > 0.
    """
    if not prior > 0:
        raise ValueError(f"the spatial prior must be > 0, got {prior}")
    observed, predicted = np.asarray(observed, float), np.asarray(predicted, float)
    inside = np.asarray(inside, bool)
    block = 1
    while observed.size > LAYER_CELLS * block * block:
        block *= 2
    y, mu, seen = (_blocks(a, block) for a in (observed * inside, predicted * inside, inside))
    factors = np.where(seen > 0, (y + prior) / (np.maximum(mu, 0.0) + prior), 1.0)
    return SpatialLayer.from_factors(origin[0], origin[1], cell_m * block, factors)


def _blocks(a: np.ndarray, block: int) -> np.ndarray:
    """Sums over block × block cells (the grid padded with zeros to whole blocks)."""
    if block == 1:
        return a.astype(float)
    nx, ny = -(-a.shape[0] // block), -(-a.shape[1] // block)
    padded = np.zeros((nx * block, ny * block))
    padded[: a.shape[0], : a.shape[1]] = a
    return padded.reshape(nx, block, ny, block).sum(axis=(1, 3))
