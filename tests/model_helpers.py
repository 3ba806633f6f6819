"""Shared seeded data for the model tests (small: the suite must stay fast)."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from whyte.ingest.sim import BOUNDS, DAY_S, Simulator
from whyte.query.model import WhyteModel

MONDAY = 1_700_438_400.0  # 2023-11-20 00:00 UTC, a Monday
LINCOLN = Path(__file__).resolve().parents[2] / "shared/data/lincoln"
COMMON_EXTENT = (-8.0, 12.0, -3.0, 17.0)  # the Lincoln runs' common field (the data's README)


@lru_cache(maxsize=8)
def sim_sample(
    days: int = 14, per_day: float = 3000.0, seed: int = 1, weekdays_only=True, watch=(9.0, 18.0)
):
    sim = Simulator(seed=seed, detections_per_day=per_day)
    return sim, sim.sample(MONDAY, days, watch=watch, weekdays_only=weekdays_only)


def random_model(rng: np.random.Generator, clusters: int, periods: int) -> WhyteModel:
    """A valid model with random parameters (for property tests)."""
    d = 2 + 2 * periods
    means = np.column_stack(
        [rng.uniform(-5, 5, (clusters, 2)), rng.uniform(-1, 1, (clusters, 2 * periods))]
    )
    a = rng.normal(size=(clusters, d, d))
    covs = a @ np.swapaxes(a, 1, 2) / d + np.eye(d) * 0.05
    covs[:, :2, :2] += np.eye(2) * 0.5
    period_s = rng.choice([DAY_S, 7 * DAY_S, 12 * 3600.0, 8 * 3600.0], size=periods, replace=False)
    return WhyteModel(
        period_s, means, covs, rng.uniform(0.1, 5.0, clusters), 0.5, 1800.0, {"clusters": clusters}
    )


def lincoln_day(name: str):
    """A Lincoln day's t, x, y inside the common extent (days are compared on it)."""
    data = np.loadtxt(LINCOLN / name, usecols=(0, 1, 2))
    x0, x1, y0, y1 = COMMON_EXTENT
    keep = (data[:, 1] >= x0) & (data[:, 1] <= x1) & (data[:, 2] >= y0) & (data[:, 2] <= y1)
    return data[keep, 0], data[keep, 1], data[keep, 2]


__all__ = [
    "BOUNDS",
    "COMMON_EXTENT",
    "DAY_S",
    "LINCOLN",
    "MONDAY",
    "lincoln_day",
    "random_model",
    "sim_sample",
]
