"""Settings of the model fit (`[model]` section), registered in the shared registry.

`fit_options(config)` turns a resolved `query.settings.Config` into
`FitOptions`; `model.clusters = 0` means "choose on held-out days".
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from query.settings import register
from trainer.fit import FitOptions

_D = FitOptions()

register("model.clusters", 3, "Clusters of the mixture; 0 = choose on held-out days.")
register("model.min_period_s", _D.min_period_s, "Shortest candidate period, seconds.")
register("model.max_period_s", _D.max_period_s, "Longest candidate period T_max, seconds.")
register("model.max_periods", _D.max_periods, "Most periods the search may add.")
register("model.disc_diameter_m", _D.disc_diameter_m,
         "Each detection stands for a disc of this diameter (metres); 0 = a point.")
register("model.init", _D.init, "Mixture seeding: `poisson` (paper's Algorithm 1) or `kmeans++`.")
register("model.cell_m", _D.cell_m, "Basic volume: cell side in metres (volumes, RMSD).")
register("model.bin_s", _D.bin_s, "Basic volume: time bin in seconds (volumes, RMSD, spectrum).")
register("model.seed", _D.seed, "Random seed of the fit (subsampling, seeding).")


def fit_options(config: Mapping[str, Any]) -> FitOptions:
    """FitOptions from resolved settings (missing names keep their defaults)."""
    def get(name, default):
        return config.get(f"model.{name}", default)

    clusters = int(get("clusters", 3))
    return FitOptions(
        clusters=None if clusters == 0 else clusters,
        min_period_s=float(get("min_period_s", _D.min_period_s)),
        max_period_s=float(get("max_period_s", _D.max_period_s)),
        max_periods=int(get("max_periods", _D.max_periods)),
        disc_diameter_m=float(get("disc_diameter_m", _D.disc_diameter_m)),
        init=str(get("init", _D.init)),
        cell_m=float(get("cell_m", _D.cell_m)),
        bin_s=float(get("bin_s", _D.bin_s)),
        seed=int(get("seed", _D.seed)),
    )
