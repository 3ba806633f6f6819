"""A per-cell spatial layer under the mixture: the model's map as sharp as the data.

A handful of Gaussian kernels cannot draw a corridor junction's flow lines:
where two to five cells carry most of the traffic, the mixture spreads it
over metres. The layer is a grid of multiplicative factors s(cell), and the
model predicts mixture(x, y, t) · s(cell of x, y); outside the grid the
factor is 1. The trainer fits it (trainer/spatial.py) as the shrunk ratio
of observed to predicted counts per cell over the training watch, so the
mixture still carries time and the layer only redraws space.

Factors are stored as int8 codes of log2 s in steps of 1/16 (4.4 % per step,
s from 2⁻⁸ to 2⁷·⁹⁴), zlib-compressed: a 40 × 40 grid is about 1 KiB.
Everything read back is checked: a snapshot is hostile until proven not.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

CODE_STEP = 1.0 / 16.0  # log2 of the factor per int8 code
MAX_CELLS = 1 << 14  # a layer of more cells than this is refused (16 KiB of codes)


@dataclass(frozen=True, eq=False)
class SpatialLayer:
    """Multiplicative factors on a regular grid of `cell_m` cells from (x0, y0).

    codes : (nx, ny) int8, factor = 2 ** (code · CODE_STEP).
    """

    x0: float
    y0: float
    cell_m: float
    codes: np.ndarray
    factors: np.ndarray = field(init=False, repr=False)  # 2 ** (codes · CODE_STEP)

    def __post_init__(self) -> None:
        codes = np.array(self.codes, dtype=np.int8, copy=True)
        if codes.ndim != 2 or codes.size == 0 or codes.size > MAX_CELLS:
            raise ValueError(
                f"a spatial layer needs a 2-D grid of 1..{MAX_CELLS} cells, got {codes.shape}"
            )
        origin = (float(self.x0), float(self.y0), float(self.cell_m))
        if not (np.all(np.isfinite(origin)) and origin[2] > 0):
            raise ValueError(f"spatial layer origin and cell must be finite, cell > 0: {origin}")
        codes.flags.writeable = False
        factors = np.exp2(codes.astype(float) * CODE_STEP)
        factors.flags.writeable = False
        object.__setattr__(self, "x0", origin[0])
        object.__setattr__(self, "y0", origin[1])
        object.__setattr__(self, "cell_m", origin[2])
        object.__setattr__(self, "codes", codes)
        object.__setattr__(self, "factors", factors)

    @classmethod
    def from_factors(cls, x0: float, y0: float, cell_m: float, factors) -> SpatialLayer:
        """The layer nearest to `factors` (nx, ny) > 0 that int8 log2 codes can hold."""
        factors = np.asarray(factors, dtype=float)
        if not np.all(factors > 0):
            raise ValueError("spatial factors must be > 0")
        codes = np.clip(np.round(np.log2(factors) / CODE_STEP), -128, 127)
        return cls(x0, y0, cell_m, codes.astype(np.int8))

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.codes.shape[0]), int(self.codes.shape[1])

    def at(self, x, y) -> np.ndarray:
        """The factor at points (x, y) (broadcast); 1 outside the grid."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        i, inside_x = self._index(x, self.x0, self.shape[0])
        j, inside_y = self._index(y, self.y0, self.shape[1])
        return np.where(inside_x & inside_y, self.factors[i, j], 1.0)

    def on_grid(self, xc, yc) -> np.ndarray:
        """The factor at the grid of points xc × yc: shape (nx, ny)."""
        i, inside_x = self._index(np.asarray(xc, dtype=float).ravel(), self.x0, self.shape[0])
        j, inside_y = self._index(np.asarray(yc, dtype=float).ravel(), self.y0, self.shape[1])
        inside = inside_x[:, None] & inside_y[None, :]
        return np.where(inside, self.factors[np.ix_(i, j)], 1.0)

    def _index(self, v: np.ndarray, origin: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        k = np.floor((v - origin) / self.cell_m)
        inside = (k >= 0) & (k < n)
        return np.where(inside, k, 0).astype(np.int64), inside

    def to_plain(self) -> dict[str, Any]:
        """Plain msgpack values: origin, cell, shape and the zlib-compressed codes."""
        return {
            "x0": self.x0,
            "y0": self.y0,
            "cell": self.cell_m,
            "nx": self.shape[0],
            "ny": self.shape[1],
            "q": zlib.compress(self.codes.tobytes(), 9),
        }

    @classmethod
    def from_plain(cls, value: Any) -> SpatialLayer:
        """The layer `to_plain` wrote; ValueError for anything else."""
        if not isinstance(value, dict):
            raise ValueError(f"spatial layer must be a map, got {type(value).__name__}")
        nx, ny = value.get("nx"), value.get("ny")
        for name, n in (("nx", nx), ("ny", ny)):
            if isinstance(n, bool) or not isinstance(n, int) or not 0 < n <= MAX_CELLS:
                raise ValueError(f"spatial layer {name} must be an integer in 1..{MAX_CELLS}")
        if nx * ny > MAX_CELLS:
            raise ValueError(f"spatial layer of {nx} × {ny} cells exceeds {MAX_CELLS}")
        raw = value.get("q")
        if not isinstance(raw, bytes):
            raise ValueError("spatial layer codes must be bytes")
        inflate = zlib.decompressobj()
        try:
            codes = inflate.decompress(raw, nx * ny + 1)  # bounded: no zip bomb
        except zlib.error as exc:
            raise ValueError(f"spatial layer codes do not inflate: {exc}") from None
        if len(codes) != nx * ny or inflate.unconsumed_tail or not inflate.eof:
            raise ValueError(f"spatial layer codes must be {nx * ny} bytes")
        numbers = [value.get(k) for k in ("x0", "y0", "cell")]
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in numbers):
            raise ValueError("spatial layer x0, y0 and cell must be numbers")
        grid = np.frombuffer(codes, dtype=np.int8).reshape(nx, ny)
        return cls(*(float(v) for v in numbers), grid)
