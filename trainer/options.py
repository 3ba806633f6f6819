"""`FitOptions`: the fit's hyper-parameters and their checks.

Its own module so that every part of the fit (the clustering step, the
structure selection, the loop in `fit.py`) can name the options without
importing one another.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from whyte.core.settings import ModelSettings
from whyte.query.disc import DEFAULT_POINTS
from whyte.trainer.em import INITS

_MODEL = ModelSettings()  # the `[model]` defaults: one source for the settings and the fit
# what the selection may vary, in this order
STAGES = ("periods", "recency", "clusters", "levels", "floor", "poisson", "spatial")


@dataclass(frozen=True)
class FitOptions:
    """Hyper-parameters of `fit` (defaults suit people in buildings); those that are settings
    take their defaults from the `[model]` section's."""

    clusters: int | None = _MODEL.clusters or None  # None: choose on held-out days (cluster_range)
    cluster_range: tuple[int, int] = (1, 6)
    min_period_s: float = _MODEL.min_period_s
    max_period_s: float = _MODEL.max_period_s
    max_periods: int = _MODEL.max_periods
    screen: int = 0  # >0: shortlist this many per ranking and pick by RMSD (slower)
    periods_s: tuple[float, ...] | None = None  # fixed periods: no search
    offer_periods_s: tuple[float, ...] = ()  # further periods the selection tries (e.g. shifts)
    disc_diameter_m: float = _MODEL.disc_diameter_m
    stencil_points: int = DEFAULT_POINTS
    init: str = _MODEL.init
    n_init: int = 3  # starts per step; the lowest training RMSD wins
    cell_m: float = _MODEL.cell_m
    bin_s: float = _MODEL.bin_s
    seed: int = _MODEL.seed
    max_iter: int = 300
    tol: float = 1e-5
    reg_covar: float = 1e-6
    subsample: int | None = 20_000
    refine_iter: int = (
        50  # EM iterations on all detections after the subsample (not before poisson_iter)
    )
    poisson_iter: int = 0  # Poisson-likelihood iterations over the observed domain (em.py)
    space: str = "data"  # "data": cells near detections; "bounds": the whole rectangle
    time_floor_s: float = 0.0  # temporal smoothing floor: least spread of a kernel in time, s
    spatial_prior: float = 0.0  # >0: a per-cell spatial layer of this Gamma prior (spatial.py)
    half_life_s: float = 0.0  # >0: the kernels' fit weighs older days 2^(-age / this)
    weekday_levels: bool = False  # a level per weekday over the mixture (query/levels.py)
    shift_folds_s: tuple[float, ...] = (3600.0, -3600.0)  # the selection's shifted test days
    select: bool = _MODEL.select  # choose the structure by forward validation (select.py)
    select_budget_s: float = _MODEL.select_budget_s  # wall-time bound of that search
    select_stages: tuple[str, ...] = STAGES  # what it varies

    def __post_init__(self) -> None:
        if self.clusters is not None and (
            isinstance(self.clusters, bool)
            or int(self.clusters) != self.clusters
            or self.clusters < 1
        ):
            raise ValueError(f"clusters must be a positive integer or None, got {self.clusters!r}")
        lo, hi = self.cluster_range
        if not 1 <= lo <= hi:
            raise ValueError(
                f"cluster_range must be (lo, hi) with 1 <= lo <= hi, got {self.cluster_range!r}"
            )
        if not 0 < self.min_period_s <= self.max_period_s:
            raise ValueError("need 0 < min_period_s <= max_period_s")
        if self.screen < 0:
            raise ValueError("screen must be >= 0")
        if self.max_periods < 0:
            raise ValueError("max_periods must be >= 0")
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
        if self.space not in ("data", "bounds"):
            raise ValueError(f"space must be 'data' or 'bounds', got {self.space!r}")
        for name in ("cell_m", "bin_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not (np.isfinite(self.disc_diameter_m) and self.disc_diameter_m >= 0):
            raise ValueError("disc_diameter_m must be >= 0")
        if not (np.isfinite(self.time_floor_s) and self.time_floor_s >= 0):
            raise ValueError("time_floor_s must be >= 0")
        if not self.select_budget_s > 0:
            raise ValueError("select_budget_s must be > 0")
        if not (np.isfinite(self.half_life_s) and self.half_life_s >= 0):
            raise ValueError("half_life_s must be >= 0")
        if not (np.isfinite(self.spatial_prior) and self.spatial_prior >= 0):
            raise ValueError("spatial_prior must be >= 0")
        if not all(np.isfinite(s) and s != 0 for s in self.shift_folds_s):
            raise ValueError("shift_folds_s must be finite and non-zero")
        unknown = set(self.select_stages) - set(STAGES)
        if unknown:
            raise ValueError(f"select_stages: unknown stage(s) {sorted(unknown)}")
        if self.periods_s is not None and any(not p > 0 for p in self.periods_s):
            raise ValueError("periods_s must all be > 0")
