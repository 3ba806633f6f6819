"""Settings of the trainer: the model fit (`[model]`) and the trainer process (`[trainer]`).

`fit_options(config)` turns a resolved `query.settings.Config` into
`FitOptions`; `model.clusters = 0` means "choose on held-out days".
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from whyte.query.core.settings import register
from whyte.trainer.fit import FitOptions

_D = FitOptions()

register("model.clusters", 3, "Clusters of the mixture; 0 = choose on held-out days.")
register("model.min_period_s", _D.min_period_s, "Shortest candidate period, seconds.")
register("model.max_period_s", _D.max_period_s, "Longest candidate period T_max, seconds.")
register("model.max_periods", _D.max_periods, "Most periods the search may add.")
register(
    "model.disc_diameter_m",
    _D.disc_diameter_m,
    "Each detection stands for a disc of this diameter (metres); 0 = a point.",
)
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


# The trainer process (`whyte-trainer serve` and `run-once`).
register("trainer.area", "main", "Area name of the published model (`whyte/<site>/models/<area>`).")
register(
    "trainer.days",
    14,
    "Train on the last N closed days (the most recent one is held out "
    "to score the new model against the current one).",
)
register(
    "trainer.on_day_closed",
    True,
    "Retrain when the store closes a day (event time: replays at any speed exercise it).",
)
register(
    "trainer.retrain_hour",
    -1,
    "Also retrain every night at this local hour (0-23) by the wall clock; -1 = off.",
)
register(
    "trainer.publish_if",
    "not-worse",
    "`not-worse`: publish only if the holdout RMSD is not worse than the current model's; "
    "`always`.",
)
register(
    "trainer.tolerance",
    0.0,
    "Relative slack for `not-worse` (0.05 = publish if at most 5 % worse).",
)
register(
    "trainer.snapshot_dir",
    "var/whyte/snapshots",
    "Directory that keeps every published snapshot (`<area>/v000001.whyte`, ...).",
)
register(
    "trainer.source",
    "bus",
    "Where the daily shards come from: `bus` (the store's queryable, any machine) or `local` "
    "(read the shard files under `store.data_dir`).",
)
