"""Weekdays of their own shape, and a timetable change: the simulator's options and the fit."""

import re
from dataclasses import replace

import numpy as np
import pytest
from model_helpers import BOUNDS, DAY_S, MONDAY

from whyte.core.local_days import weekday_of
from whyte.ingest.sim import FLOWS, FRIDAY, FRIDAY_FLOWS, Simulator
from whyte.trainer.clustering import prepare
from whyte.trainer.domain import Domain
from whyte.trainer.fit import FitOptions, fit
from whyte.trainer.options import STAGES

WEEK_S = 7 * DAY_S
HOUR_S = 3600.0
EVERY_DAY = (7.0, 20.0)  # watched every day, weekends too: the week can be seen whole
FRIDAYS = Simulator(seed=1, detections_per_day=3000.0, day_flows=((FRIDAY, FRIDAY_FLOWS),))


def _site_count(model_or_sim, t0: float, t1: float) -> float:
    """Expected detections over the whole site in [t0, t1)."""
    if isinstance(model_or_sim, Simulator):
        return model_or_sim.expected_count(t0, t1)
    x0, x1, y0, y1 = BOUNDS
    return float(model_or_sim.box_counts(x0, x1, y0, y1, t0, t1))


def _around(day: float, hour: float) -> tuple[float, float]:
    """The hour centred on `hour` of the day starting at `day` (UTC: the simulator's zone)."""
    return day + (hour - 0.5) * HOUR_S, day + (hour + 0.5) * HOUR_S


def test_a_friday_of_its_own_shape_leaves_at_15_and_the_other_days_keep_theirs():
    thursday, friday = MONDAY + 3 * DAY_S, MONDAY + 4 * DAY_S
    usual = Simulator(seed=1, detections_per_day=3000.0)
    assert FRIDAYS.expected_count(*_around(friday, 15)) > FRIDAYS.expected_count(
        *_around(friday, 17)
    )
    assert usual.expected_count(*_around(friday, 17)) > usual.expected_count(*_around(friday, 15))
    for hour in (9, 12, 15, 17):  # only Friday differs
        assert FRIDAYS.expected_count(*_around(thursday, hour)) == usual.expected_count(
            *_around(thursday, hour)
        )
    day = (friday, friday + DAY_S)
    assert FRIDAYS.expected_count(*day) < usual.expected_count(*day)  # a smaller lunch crowd


def test_flows_of_a_day_must_walk_where_the_usual_flows_walk():
    moved = replace(FLOWS[0], centre=(0.0, 5.0))
    with pytest.raises(ValueError, match="walk where"):
        Simulator(day_flows=((FRIDAY, (moved, *FLOWS[1:])),))
    with pytest.raises(ValueError, match="weekday"):
        Simulator(day_flows=((7, FLOWS),))


def test_a_timetable_change_moves_every_flow_from_its_instant_on():
    change = MONDAY + 7 * DAY_S
    sim = Simulator(seed=1, timetable_from=change, timetable_shift_h=1.0)
    usual = Simulator(seed=1)
    before, after = MONDAY + 1 * DAY_S, change + 1 * DAY_S  # two Tuesdays
    for hour in (8.75, 12.5, 17.0):
        assert sim.expected_count(*_around(before, hour)) == usual.expected_count(
            *_around(before, hour)
        )
        assert sim.expected_count(*_around(after, hour + 1)) == pytest.approx(
            usual.expected_count(*_around(before, hour)), rel=1e-9
        )


def _fridays(days: int, **options):
    """The Friday site from a Monday for `days` days, watched 07:00-20:00 every day."""
    det = FRIDAYS.sample(MONDAY, days, watch=EVERY_DAY, weekdays_only=False)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    return fit(det.t, det.x, det.y, domain=domain, options=FitOptions(**options))


def _has(periods, period):
    return any(abs(p / period - 1) < 1e-3 for p in periods)


def test_a_site_whose_fridays_differ_keeps_24_h_and_7_d():
    # Two weeks and five days: the held-out days are the third Thursday and Friday. Adding
    # the week to 3 clusters lost (no cluster left for a Friday of its own) and, before the
    # week was offered with more clusters, 24 h alone was chosen.
    model = _fridays(19)
    record = model.metadata["selection"]
    assert _has(model.periods_, DAY_S), record
    assert _has(model.periods_, WEEK_S), record


def _leaves_at_15_on_fridays(model, friday: float) -> bool:
    return _site_count(model, *_around(friday, 15)) > _site_count(model, *_around(friday, 17))


def test_the_fit_answers_the_next_fridays_15_00_departure():
    model = _fridays(26)  # three weeks and five days, to a Friday
    assert _has(model.periods_, WEEK_S), model.metadata["selection"]
    thursday = MONDAY + 31 * DAY_S  # the week after the training days
    friday = thursday + DAY_S
    truth = _site_count(FRIDAYS, *_around(friday, 15))
    assert _site_count(model, *_around(friday, 15)) == pytest.approx(truth, rel=0.25)
    assert _leaves_at_15_on_fridays(model, friday)
    # ... while Thursday still leaves at 17:00
    assert _site_count(model, *_around(thursday, 17)) > _site_count(model, *_around(thursday, 15))
    # the check can fail: a model without the week leaves at 17:00 on Fridays too
    daily = _fridays(26, periods_s=(DAY_S,), select=False)
    assert not _leaves_at_15_on_fridays(daily, friday)


# -- a timetable change, through the nightly retrain's window --------------------------
CHANGE = MONDAY + 14 * DAY_S  # a Monday
WINDOW_START = MONDAY + 3 * DAY_S  # a Thursday: 14 days to the Wednesday after the change
ROUND_THE_DAY = (6.0, 21.0)  # the evening, an hour later, stays watched
NO_RECENCY = tuple(stage for stage in STAGES if stage != "recency")


def _fortnight(sim: Simulator, stages=STAGES):
    """The nightly retrain's 14 days, the last three (Monday to Wednesday) on the new
    timetable if `sim` changes it, fitted with the selection's `stages`."""
    det = sim.sample(WINDOW_START, 14, watch=ROUND_THE_DAY, weekdays_only=False)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    return fit(det.t, det.x, det.y, domain=domain, options=FitOptions(select_stages=stages))


def _weighs_recent_days(model) -> bool:
    """True if the chosen structure's label has a half-life (``h2d``)."""
    label = model.metadata["selection"]["chosen"]
    return any(re.fullmatch(r"h[\d.]+d", part) for part in label.split())


def _evening_at_18(model, day: float) -> bool:
    return _site_count(model, *_around(day, 18)) > _site_count(model, *_around(day, 17))


def test_three_days_after_a_timetable_change_the_evening_peak_is_at_the_new_hour():
    sim = Simulator(seed=1, detections_per_day=3000.0, timetable_from=CHANGE, timetable_shift_h=1)
    model = _fortnight(sim)
    thursday = CHANGE + 3 * DAY_S
    assert _evening_at_18(sim, thursday)
    assert _evening_at_18(model, thursday), model.metadata["selection"]
    assert _weighs_recent_days(model)
    # the check can fail: every day weighing the same, the evening stays at 17:00
    assert not _evening_at_18(_fortnight(sim, NO_RECENCY), thursday)


def test_a_steady_site_keeps_its_long_memory():
    model = _fortnight(Simulator(seed=1, detections_per_day=3000.0))
    assert not _weighs_recent_days(model), model.metadata["selection"]


def test_recency_halves_a_days_weight_and_keeps_each_weekdays_share_with_the_week():
    det = Simulator(seed=2, detections_per_day=500.0).sample(MONDAY, 14, watch=ROUND_THE_DAY)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    data = prepare(det.t, det.x, det.y, np.ones(det.t.size), domain, FitOptions())
    assert np.all(data.recency(data.t) == 1.0)  # no half-life: every day alike
    weighted = replace(data, half_life_s=DAY_S)
    end = domain.span[1]
    assert weighted.recency(np.array([end - DAY_S, end - 2 * DAY_S])) == pytest.approx([0.5, 0.25])
    weekly = weighted.recency(data.tc, weekly=True)
    weekday = weekday_of(data.tc_wall)
    for day in np.unique(weekday):
        on = weekday == day
        assert np.sum(data.frac[on] * weekly[on]) == pytest.approx(np.sum(data.frac[on]))
    # ... and within a weekday the newer of its two days weighs more
    mondays = weekday == 0
    newer = data.tc > MONDAY + 7 * DAY_S
    assert weekly[mondays & newer].min() > weekly[mondays & ~newer].max()
