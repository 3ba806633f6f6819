"""A level per weekday over the mixture: how many people come on each day of the week.

A daily model (24 h, no 7 d) trained over a week or more puts every day at
the window's mean level, the nearly empty weekend included: a Thursday is
predicted at five sevenths of its volume. Adding the week to the mixture
answers that, but the week also ties *when* people come to the weekday, so
a model that must follow the newest days after a timetable change (recency,
trainer/clustering.py) either keeps the old hours for a Thursday (the week:
the newest Thursday is a week old) or loses the weekdays' levels (a daily
model). The levels separate the two: the mixture carries where and when,
the level of the weekday carries how many,

    density(x, y, t) = mixture(x, y, t) · level[weekday of t],

the weekday on the model's clock (0 = Monday). The trainer fits them
(trainer/clustering.py `with_levels`) as the shrunk ratio of observed to
predicted counts per weekday over the training watch; a weekday never
watched keeps 1. Stored as seven float32 numbers; checked on load, as
every snapshot field is hostile until proven not.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from whyte.core.local_days import weekday_of

DAYS = 7
WEEKDAYS = ("Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun")  # the levels' order
MIN_LEVEL, MAX_LEVEL = 2.0**-10, 2.0**10  # beyond these a stored level is not a level


@dataclass(frozen=True, eq=False)
class WeekdayLevels:
    """Multiplicative factors (7,) > 0 of the weekdays, Monday first."""

    factors: np.ndarray

    def __post_init__(self) -> None:
        factors = np.array(self.factors, dtype="<f4").astype(float)
        if factors.shape != (DAYS,):
            raise ValueError(f"weekday levels must be {DAYS} numbers, got shape {factors.shape}")
        if not (np.all(np.isfinite(factors)) and np.all(factors >= MIN_LEVEL)):
            raise ValueError(f"weekday levels must be finite and >= {MIN_LEVEL:g}")
        if np.any(factors > MAX_LEVEL):
            raise ValueError(f"weekday levels must be <= {MAX_LEVEL:g}")
        factors.flags.writeable = False
        object.__setattr__(self, "factors", factors)

    def at(self, wall) -> np.ndarray:
        """The level at wall-clock seconds `wall` (the model's clock), same shape."""
        return self.factors[weekday_of(wall)]

    def to_plain(self) -> list[float]:
        return [float(v) for v in self.factors]

    @classmethod
    def from_plain(cls, value: Any) -> WeekdayLevels:
        """The levels `to_plain` wrote; ValueError for anything else."""
        if not isinstance(value, list) or len(value) != DAYS:
            raise ValueError(f"weekday levels must be a list of {DAYS} numbers")
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            raise ValueError("weekday levels must be numbers")
        return cls(np.asarray(value, dtype=float))
