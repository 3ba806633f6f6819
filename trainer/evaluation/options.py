"""Options of `whyte-trainer evaluate`: grids, time zone, what each method may use; checks."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from whyte.core.errors import WhyteError
from whyte.core.timeparse import site_zone
from whyte.trainer.domain import parse_closed_hours

DAY_S = 86_400.0


DEFAULT_CELLS_M = (0.1, 0.2, 0.5, 1.0)


DEFAULT_BINS_MIN = (10.0, 20.0, 30.0, 60.0)


TABLE_CELLS_M = (1.0, 0.5, 0.2, 0.1)  # the paper's Table I


METHODS = ("whyte", "mean", "hist", "fremen")


SCORINGS = ("domain", "watched", "trained")


HEADLINE_ORDER = ("trained", "watched", "domain")  # reports: trained first, the paper's last


Progress = Callable[[str], None]


class EvaluationError(WhyteError, ValueError):
    """The evaluation cannot run on these inputs (a user error: one clear line)."""


@dataclass(frozen=True)
class EvalOptions:
    cells_m: tuple[float, ...] = DEFAULT_CELLS_M
    bins_min: tuple[float, ...] = DEFAULT_BINS_MIN
    tz: str = "UTC"
    closed: str | None = None  # "HH:MM-HH:MM" local, counted as observed and empty
    disc_m: float = 0.5  # expansion diameter for every method's training data; 0 = off
    clusters: int | str | None = None  # whyte's clusters; None: FitOptions' default; "auto"
    seed: int = 0  # whyte's fit and structure selection (their random samples)
    periods_s: tuple[float, ...] | None = None  # whyte's fixed periods (no search); None = search
    select: bool = True  # whyte chooses its structure on held-out training days (select.py)
    shift_s: float = 0.0  # lodo: the test days' times moved by this (a timetable change)


def parse_cells(text: str) -> tuple[float, ...]:
    """'0.1,0.2,0.5,1.0' -> cell sizes in metres (positive, distinct)."""
    return _positive_list(text, "--cells", "cell sizes in metres, e.g. 0.1,0.2,0.5,1.0")


def parse_bins(text: str) -> tuple[float, ...]:
    """'10,20,30,60' -> time bins in minutes (positive, distinct)."""
    return _positive_list(text, "--bins", "time bins in minutes, e.g. 10,20,30,60")


def _positive_list(text: str, flag: str, what: str) -> tuple[float, ...]:
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise EvaluationError(f"{flag}: expected {what}, got {text!r}") from None
    if not values or not all(np.isfinite(v) and v > 0 for v in values):
        raise EvaluationError(f"{flag}: expected positive {what}, got {text!r}")
    if len(set(values)) != len(values):
        raise EvaluationError(f"{flag}: values repeat in {text!r}")
    return values


def check_options(options: EvalOptions) -> None:
    """Raise EvaluationError for options that cannot work."""
    try:
        site_zone(options.tz)
    except ValueError as exc:
        raise EvaluationError(f"--tz: {exc}") from None
    if options.closed:
        try:
            parse_closed_hours(options.closed)
        except ValueError as exc:
            raise EvaluationError(f"--closed: {exc}") from None
    if not (np.isfinite(options.disc_m) and options.disc_m >= 0):
        raise EvaluationError(f"--disc: expected a diameter in metres >= 0, got {options.disc_m}")
    if options.clusters not in (None, "auto") and not (
        isinstance(options.clusters, int) and options.clusters >= 1
    ):
        raise EvaluationError(
            f"--clusters: expected a positive integer or 'auto', got {options.clusters!r}"
        )
    for minutes in options.bins_min:
        if minutes * 60.0 > DAY_S:
            raise EvaluationError(f"--bins: a bin of {minutes:g} min is longer than a day")
