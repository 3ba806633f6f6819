"""The counts' over-dispersion by box size: one alpha, or a short table of them (numpy only).

A count is negative binomial, variance mu + alpha mu². Large boxes need a
larger alpha than small ones: the model's rhythm errs over whole hours and
whole stretches of the floor at once, so its errors do not average out in a
larger box as a count's own noise does (on Lincoln, a later day's
0.5 m x 10 min bins needed alpha 0-0.4, its 1 m x 60 min ones 0.8-1.3).
The trainer measures alpha on held-out days at several box scales
(trainer/dispersion.py) and records them as (box volume in m² s, alpha);
an answer takes the alpha of its own box, interpolated in log volume and
clamped at the table's ends. A snapshot holding only the single alpha
answers with it for every box, as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

MAX_DISPERSION = 100.0  # beyond, an interval says nothing: a snapshot claiming more is refused
MAX_ROWS = 16  # a table is a handful of box scales; a longer one is refused
MAX_VOLUME_M2S = 1e12  # a box of a square kilometre for eleven days: beyond, not a box

__all__ = ["MAX_DISPERSION", "DispersionTable", "check_dispersion"]


def check_dispersion(dispersion: Any) -> float:
    """A dispersion as a float, refused unless finite and >= 0."""
    alpha = _number(dispersion, "dispersion")
    if not 0 <= alpha <= MAX_DISPERSION:
        raise ValueError(f"dispersion must be in [0, {MAX_DISPERSION:g}], got {dispersion!r}")
    return alpha


@dataclass(frozen=True, eq=False)
class DispersionTable:
    """Dispersions measured at box volumes: ``volumes_m2s`` (n,) strictly increasing,
    ``alphas`` (n,), 1 <= n <= `MAX_ROWS`."""

    volumes_m2s: np.ndarray
    alphas: np.ndarray

    def __post_init__(self) -> None:
        volumes = np.array(self.volumes_m2s, dtype=float).ravel()
        alphas = np.array([check_dispersion(a) for a in np.ravel(self.alphas)], dtype=float)
        if not 1 <= volumes.size <= MAX_ROWS or volumes.size != alphas.size:
            raise ValueError(
                f"a dispersion table needs 1 to {MAX_ROWS} (volume, dispersion) rows, "
                f"got {volumes.size} volumes and {alphas.size} dispersions"
            )
        if not (np.all(volumes > 0) and np.all(volumes <= MAX_VOLUME_M2S)):
            raise ValueError(f"dispersion table volumes must be in (0, {MAX_VOLUME_M2S:g}] m² s")
        if np.any(np.diff(volumes) <= 0):
            raise ValueError("dispersion table volumes must be strictly increasing")
        for array in (volumes, alphas):
            array.flags.writeable = False
        object.__setattr__(self, "volumes_m2s", volumes)
        object.__setattr__(self, "alphas", alphas)

    @classmethod
    def from_plain(cls, rows: Any) -> DispersionTable:
        """From ``[[volume_m2s, alpha], ...]`` (a snapshot field: hostile input)."""
        if not isinstance(rows, list | tuple) or not 1 <= len(rows) <= MAX_ROWS:
            raise ValueError(f"a dispersion table must be a list of 1 to {MAX_ROWS} rows")
        for row in rows:
            if not isinstance(row, list | tuple) or len(row) != 2:
                raise ValueError(f"a dispersion table row must be [volume, alpha], got {row!r}")
        volumes = [_number(volume, "dispersion table volume") for volume, _ in rows]
        return cls(np.array(volumes), np.array([check_dispersion(a) for _, a in rows]))

    def to_plain(self) -> list[list[float]]:
        return [[float(v), float(a)] for v, a in zip(self.volumes_m2s, self.alphas, strict=True)]

    def at(self, volume_m2s: float) -> float:
        """The dispersion of a box of this volume (m² s): interpolated in log volume,
        clamped at the table's ends."""
        volume = _number(volume_m2s, "box volume")
        if volume <= 0:
            raise ValueError(f"a box volume must be positive, got {volume_m2s!r}")
        log_volumes = np.log(self.volumes_m2s)
        return float(np.interp(math.log(volume), log_volumes, self.alphas))


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
        raise ValueError(f"{what} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return number
