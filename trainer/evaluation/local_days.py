"""Local days of the evaluation (the options' time zone), on the shared `LocalDays`.

Midnights come from `whyte.core.local_days.LocalDays` (DST-correct,
the same days as the store's shards); `local_day_starts` and `daily_watch`
are the domain's.
"""

from __future__ import annotations

import numpy as np

from whyte.core.local_days import LocalDays
from whyte.trainer.domain import daily_watch, local_day_starts, merge_spans

__all__ = ["daily_watch", "day_starts", "next_midnight", "whole_days"]

day_starts = local_day_starts


def next_midnight(start: float, tz: str) -> float:
    """The local midnight after the day holding `start`."""
    days = LocalDays(tz)
    return days.end(days.day_of(float(start)))


def whole_days(t: np.ndarray, tz: str) -> np.ndarray:
    """The whole local days the times touch, as merged [midnight, next midnight) spans."""
    days = LocalDays(tz)
    dates = sorted({days.day_of(float(v)) for v in np.unique(day_starts(t, tz))})
    return merge_spans(np.array([(days.start(d), days.end(d)) for d in dates]))
