"""The `[model]` settings as the fit's options.

The section itself (`ModelSettings`) is in the shared table of
`whyte.core.settings`, which cannot import the fit; `FitOptions` takes its
defaults from the section's. `model.clusters = 0` means "choose on held-out days".
"""

from __future__ import annotations

from whyte.core.settings import ModelSettings
from whyte.trainer.fit import FitOptions


def fit_options(model: ModelSettings) -> FitOptions:
    """FitOptions from the resolved `[model]` section."""
    return FitOptions(
        clusters=None if model.clusters == 0 else model.clusters,
        min_period_s=model.min_period_s,
        max_period_s=model.max_period_s,
        max_periods=model.max_periods,
        disc_diameter_m=model.disc_diameter_m,
        init=model.init,
        cell_m=model.cell_m,
        bin_s=model.bin_s,
        seed=model.seed,
        select=model.select,
        select_budget_s=model.select_budget_s,
    )
