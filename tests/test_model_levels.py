"""Weekday levels over the mixture: how many people come on each day of the week."""

import zlib

import msgpack
import numpy as np
import pytest
from model_helpers import BOUNDS, DAY_S, MONDAY, random_model

from whyte.core.errors import SnapshotError
from whyte.ingest.sim import Simulator
from whyte.query import snapshot
from whyte.query.levels import MAX_LEVEL, WeekdayLevels
from whyte.trainer.clustering import LEVEL_PRIOR, prepare, with_levels
from whyte.trainer.domain import Domain
from whyte.trainer.fit import FitOptions, fit
from whyte.trainer.options import STAGES

HOUR_S = 3600.0
ROUND_THE_DAY = (6.0, 21.0)
LEVELS = WeekdayLevels([1.0, 1.1, 1.2, 1.3, 1.4, 0.5, 0.25])


SIX = [1.0] * 6
BAD_LEVELS = [SIX, [*SIX, 1.0, 1.0], [*SIX, float("nan")], [*SIX, 0.0], [*SIX, -1.0]]
BAD_LEVELS += [[*SIX, 1e9], [*SIX, True], "1111111", None, [[1.0] * 7]]


@pytest.mark.parametrize("bad", BAD_LEVELS)
def test_levels_that_are_not_seven_sane_numbers_are_refused(bad):
    with pytest.raises(ValueError, match="weekday levels"):
        WeekdayLevels.from_plain(bad)


def test_a_level_multiplies_its_weekday_on_the_models_clock():
    model = random_model(np.random.default_rng(3), 3, 1)
    levelled = model.with_levels(LEVELS)
    t = MONDAY + np.arange(7) * DAY_S + 9 * HOUR_S  # 09:00 UTC, Monday to Sunday
    ratio = levelled.density(0.0, 0.0, t) / model.density(0.0, 0.0, t)
    assert ratio == pytest.approx(LEVELS.factors)
    grid = levelled.grid_density([0.0, 1.0], [0.0], t) / model.grid_density([0.0, 1.0], [0.0], t)
    assert grid[:, 0, 0] == pytest.approx(LEVELS.factors)
    # Sunday 23:30 UTC is Monday 00:30 in Prague: the level follows the site's clock
    clocked = random_model(np.random.default_rng(3), 3, 1)
    clocked = type(model)(
        clocked.periods_,
        clocked.means_,
        clocked.covariances_,
        clocked.alphas_,
        0.5,
        1800.0,
        clock_tz="Europe/Prague",
    )
    sunday_late = MONDAY - 0.5 * HOUR_S
    ratio = clocked.with_levels(LEVELS).density(0, 0, sunday_late) / clocked.density(
        0, 0, sunday_late
    )
    assert ratio == pytest.approx(LEVELS.factors[0])


def test_a_snapshot_with_levels_is_format_4_and_reads_back_exactly():
    model = random_model(np.random.default_rng(4), 2, 1).with_levels(LEVELS)
    data = snapshot.dumps(model, 1)
    assert msgpack.unpackb(data)["whyte"] == snapshot.LEVELS_FORMAT == 4
    back = snapshot.loads(data)
    assert back.levels.factors.tolist() == model.levels.factors.tolist()
    t = MONDAY + np.linspace(0, 7 * DAY_S, 50)
    assert np.array_equal(back.density(1.0, 2.0, t), model.density(1.0, 2.0, t))
    plain = snapshot.dumps(model.with_levels(None), 1)
    assert msgpack.unpackb(plain)["whyte"] == snapshot.FORMAT_VERSION == 3  # old robots read it


def _rewrapped(data: bytes, fmt: int, drop: str | None = None, **fields) -> bytes:
    outer = msgpack.unpackb(data)
    body = msgpack.unpackb(outer["body"])
    body.pop(drop, None)
    body.update(fields)
    raw = msgpack.packb(body, use_bin_type=True)
    return msgpack.packb({"whyte": fmt, "body": raw, "crc32": zlib.crc32(raw)}, use_bin_type=True)


def test_a_format_4_snapshot_without_its_levels_or_with_bad_ones_is_refused():
    data = snapshot.dumps(random_model(np.random.default_rng(5), 2, 1).with_levels(LEVELS), 1)
    with pytest.raises(SnapshotError, match="weekday levels"):
        snapshot.loads(_rewrapped(data, 4, drop="wk"))
    with pytest.raises(SnapshotError, match="weekday levels"):
        snapshot.loads(_rewrapped(data, 4, wk=[1.0] * 6 + [-2.0]))
    with pytest.raises(SnapshotError, match="format 4"):  # levels a format-3 reader would drop
        snapshot.loads(_rewrapped(data, 3))


def _fortnight(stages=STAGES, **sim_options):
    """Fourteen days watched 06:00-21:00 every day, to a Wednesday, fitted with `stages`."""
    sim = Simulator(seed=1, detections_per_day=3000.0, **sim_options)
    start = MONDAY + 3 * DAY_S  # a Thursday
    det = sim.sample(start, 14, watch=ROUND_THE_DAY, weekdays_only=False)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    model = fit(det.t, det.x, det.y, domain=domain, options=FitOptions(select_stages=stages))
    return sim, model, start + 14 * DAY_S  # ... and the Thursday after


def _day_error(sim, model, day: float) -> float:
    """Relative error of the model's whole-site count over the day's watch."""
    x0, x1, y0, y1 = BOUNDS
    t0, t1 = day + ROUND_THE_DAY[0] * HOUR_S, day + ROUND_THE_DAY[1] * HOUR_S
    truth = sim.expected_count(t0, t1)
    return abs(float(model.box_counts(x0, x1, y0, y1, t0, t1)) - truth) / truth


def test_after_a_timetable_change_a_daily_model_keeps_thursdays_volume_with_levels():
    change = MONDAY + 14 * DAY_S  # the Monday before the Thursday asked about
    sim, model, thursday = _fortnight(timetable_from=change, timetable_shift_h=1)
    chosen = model.metadata["selection"]["chosen"]
    assert model.levels is not None and "w" in chosen.split(), chosen
    assert _day_error(sim, model, thursday) < 0.1, chosen
    # the check can fail: without levels the daily model puts the weekend into Thursday
    _, plain, _ = _fortnight(
        tuple(s for s in STAGES if s != "levels"), timetable_from=change, timetable_shift_h=1
    )
    assert plain.levels is None
    assert _day_error(sim, plain, thursday) > 0.2, plain.metadata["selection"]["chosen"]


def test_levels_are_the_shrunk_ratio_per_weekday_and_clipped_where_the_mixture_is_blind():
    sim = Simulator(seed=2, detections_per_day=500.0)
    det = sim.sample(MONDAY, 7, watch=ROUND_THE_DAY, weekdays_only=False)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    options = FitOptions(select=False, clusters=3, periods_s=(DAY_S,))
    model = fit(det.t, det.x, det.y, domain=domain, options=options)
    data = prepare(det.t, det.x, det.y, np.ones(det.t.size), domain, options)
    levelled = with_levels(model, data).levels.factors
    x0, x1, y0, y1 = BOUNDS
    for day in range(7):  # (observed + a) / (predicted + a) on each day's watch
        t0, t1 = MONDAY + day * DAY_S + ROUND_THE_DAY[0] * HOUR_S, MONDAY + (day + 1) * DAY_S
        observed = np.sum(data.hist[(data.tc >= t0) & (data.tc < t1)] * data.inside)
        predicted = float(model.box_counts(x0, x1, y0, y1, t0, t1))
        expected = (observed + LEVEL_PRIOR) / (predicted + LEVEL_PRIOR)
        assert levelled[day] == pytest.approx(expected, rel=0.02)
    assert levelled[5] < 0.5 < 1.0 < levelled[2]  # the weekend is quieter than a Wednesday
    blind = type(model)(
        model.periods_, model.means_, model.covariances_, model.alphas_ * 1e-12, 0.5, 1800.0
    )
    heavy = prepare(det.t, det.x, det.y, np.full(det.t.size, 100.0), domain, options)
    assert with_levels(blind, heavy).levels.factors[2] == MAX_LEVEL  # clipped, not refused
