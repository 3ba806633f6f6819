"""Hypertime in the site's wall-clock time: the model, its snapshot, the fit and the answers."""

from __future__ import annotations

import zlib
from datetime import date, datetime
from functools import lru_cache
from pathlib import Path
from zoneinfo import ZoneInfo

import msgpack
import numpy as np
import pytest
from model_helpers import BOUNDS, DAY_S, random_model

from whyte.core.local_days import LocalDays, WallClock
from whyte.ingest.sim import Simulator
from whyte.query import questions, snapshot
from whyte.query.model import WhyteModel, project_time
from whyte.ros import nav2
from whyte.trainer.domain import Domain, closed_spans
from whyte.trainer.fit import FitOptions, fit
from whyte.trainer.select import fold_days

TZ = "Europe/London"
LONDON = ZoneInfo(TZ)
V1_SNAPSHOT = Path(__file__).parent / "data" / "snapshot_v1.snap"
WEEK_S = 7 * DAY_S


def local(text: str) -> float:
    return datetime.fromisoformat(text).replace(tzinfo=LONDON).timestamp()


SUMMER = local("2017-05-26T10:00")  # a Friday, BST
WINTER = local("2017-12-01T10:00")  # 27 weeks on, GMT: the same wall-clock time, UTC + 1 h


def with_clock(model: WhyteModel, clock: str | None) -> WhyteModel:
    return WhyteModel(
        model.periods_,
        model.means_,
        model.covariances_,
        model.alphas_,
        model.cell_m,
        model.bin_s,
        model.metadata,
        clock_tz=clock,
    )


def daily_model(clock: str | None = TZ) -> WhyteModel:
    rng = np.random.default_rng(4)
    return with_clock(random_model(rng, 3, 2), clock)


# -- the model -----------------------------------------------------------------------
def test_a_clock_model_projects_wall_clock_seconds_and_a_model_without_one_utc():
    model = daily_model()
    t = np.array([SUMMER, WINTER, SUMMER + 0.25])
    offsets = np.array([3600.0, 0.0, 3600.0])
    np.testing.assert_array_equal(model.project_time(t), project_time(t + offsets, model.periods_))
    utc = daily_model(None)
    np.testing.assert_array_equal(utc.project_time(t), project_time(t, utc.periods_))
    assert "clock=Europe/London" in repr(model) and "clock=UTC" in repr(utc)


def test_every_answer_is_the_same_at_the_same_wall_clock_time_in_summer_and_winter():
    model = daily_model()
    assert set(model.periods_) <= {DAY_S, WEEK_S, 12 * 3600.0, 8 * 3600.0}
    xe, ye = np.linspace(-5, 5, 11), np.linspace(-4, 4, 9)
    hours = 3600.0 * np.arange(24)
    for answer in (
        lambda t: model.map(xe, ye, t + hours),
        lambda t: model.grid_counts(xe, ye, t + np.array([0.0, 1800.0, 3600.0])),
        lambda t: model.box_counts(-1.0, 1.0, -1.0, 1.0, t, t + 7200.0),
        lambda t: questions.presence_counts(model, t, t + 3600.0, 0.5, (-5, 5, -4, 4))[2],
        lambda t: questions.expected_near(model, 0.0, 0.0, t, t + 3600.0).expected,
    ):
        np.testing.assert_allclose(answer(WINTER), answer(SUMMER), rtol=1e-9, atol=1e-12)
    utc = daily_model(None)  # the old model: an hour off in winter
    assert not np.allclose(utc.map(xe, ye, WINTER + hours), utc.map(xe, ye, SUMMER + hours))


def test_the_nav2_mask_and_the_best_time_keep_the_wall_clock():
    model = daily_model()
    masks = []
    for t in (SUMMER, WINTER):
        xe, ye, counts = questions.presence_counts(model, t, t + 3600.0, 0.5, (-5, 5, -4, 4))
        masks.append(nav2.mask_from_counts(counts, xe, ye).cost)
    np.testing.assert_array_equal(masks[0], masks[1])
    day = [t - 10 * 3600.0 for t in (SUMMER, WINTER)]  # local midnights
    best = [questions.best_times(model, 0.0, 0.0, d, d + DAY_S, 3600.0).best[0] - d for d in day]
    assert best[0] == best[1]  # the same hours after local midnight


def test_the_autumn_repeat_answers_alike_and_the_spring_gap_is_skipped():
    model = daily_model()
    autumn = 1_509_238_800.0  # 2017-10-29 01:00 UTC, 02:00 BST -> 01:00 GMT
    spring = 1_490_490_000.0  # 2017-03-26 01:00 UTC, 01:00 GMT -> 02:00 BST
    first, second = model.density(0.0, 0.0, np.array([autumn - 1800.0, autumn + 1800.0]))
    assert first == second  # both instants show 01:30
    utc = daily_model(None)  # on UTC seconds: its t is the clock model's wall clock
    wall = model.density(0.0, 0.0, np.array([spring - 1.0, spring]))  # 00:59:59, then 02:00
    want = utc.density(0.0, 0.0, np.array([spring - 1.0, spring + 3600.0]))
    np.testing.assert_array_equal(wall, want)


# -- the snapshot ------------------------------------------------------------------
def test_format_3_keeps_the_clock_and_predicts_exactly_the_same():
    model = daily_model()
    back = snapshot.loads(snapshot.dumps(model, 3, tz=TZ))
    assert back.clock_tz == TZ and back.metadata["tz"] == TZ
    t = np.linspace(SUMMER, WINTER, 97)
    np.testing.assert_array_equal(back.density(0.5, -0.5, t), model.density(0.5, -0.5, t))
    assert snapshot.loads(snapshot.dumps(daily_model(None), 3)).clock_tz is None


def _as_format(data: bytes, fmt: int) -> bytes:
    outer = msgpack.unpackb(data, raw=False)
    return msgpack.packb({**outer, "whyte": fmt}, use_bin_type=True)


def test_older_formats_keep_utc_whatever_their_zone_says():
    model = daily_model(None)
    old = snapshot.loads(_as_format(snapshot.dumps(model, 2, tz=TZ), 2))
    assert old.clock_tz is None and old.metadata["tz"] == TZ
    t = np.array([SUMMER, WINTER])
    np.testing.assert_array_equal(old.density(0.0, 0.0, t), model.density(0.0, 0.0, t))


def test_the_checked_in_format_1_snapshot_answers_on_utc_seconds():
    model = snapshot.loads(V1_SNAPSHOT.read_bytes())
    assert model.clock_tz is None
    x, y, t = np.array([-4.5, 0.0]), np.array([0.0, 1.0]), np.array([1.4957e9, 1.4957e9 + 3600])
    z = np.column_stack([x, y, project_time(t, model.periods_)])  # the format-1 meaning
    want = np.zeros(2)
    for j in range(model.n_clusters):
        diff = z - model.means_[j]
        maha = np.einsum("nd,de,ne->n", diff, np.linalg.inv(model.covariances_[j]), diff)
        want += model.alphas_[j] * np.exp(-0.5 * maha)
    np.testing.assert_allclose(model.density(x, y, t), want, rtol=1e-9)


def test_a_bad_clock_is_refused():
    data = snapshot.dumps(daily_model(), 1)
    outer = msgpack.unpackb(data, raw=False)
    body = msgpack.unpackb(outer["body"], raw=False)
    for clock in ("Mars/Olympus", 7, ""):
        raw = msgpack.packb({**body, "clock": clock}, use_bin_type=True)
        tampered = msgpack.packb({**outer, "body": raw, "crc32": zlib.crc32(raw)})
        with pytest.raises(snapshot.SnapshotError, match=r"clock|time zone"):
            snapshot.loads(tampered)


# -- closed hours and the simulator ---------------------------------------------------
def test_closed_hours_are_wall_clock_hours_on_the_days_the_clocks_change():
    days = LocalDays(TZ)
    t0, t1 = days.start(date(2017, 10, 28)), days.end(date(2017, 10, 30))
    spans = closed_spans("19:00-07:00", t0, t1, TZ)
    shown = [
        [datetime.fromtimestamp(v, LONDON).strftime("%d %H:%M") for v in span] for span in spans
    ]
    assert shown == [
        ["28 00:00", "28 07:00"],
        ["28 19:00", "29 07:00"],
        ["29 19:00", "30 07:00"],
        ["30 19:00", "31 00:00"],
    ]
    assert spans[1, 1] - spans[1, 0] == 13 * 3600  # the night the clocks go back


def test_the_simulator_keeps_its_rhythm_on_the_wall_clock():
    sim = Simulator(seed=1, tz=TZ)
    days = LocalDays(TZ)
    spans = sim.watched_spans(days.start(date(2017, 10, 27)), 4, (9.0, 18.0), False)
    hours = {datetime.fromtimestamp(v, LONDON).strftime("%H:%M") for span in spans for v in span}
    assert hours == {"09:00", "18:00"}
    before = local("2017-10-26T12:00") + 900.0 * np.arange(12)  # Thursdays, BST then GMT
    after = local("2017-11-02T12:00") + 900.0 * np.arange(12)
    rate = sim.temporal_rate(np.concatenate([before, after])).sum(axis=0)
    np.testing.assert_allclose(rate[12:], rate[:12], rtol=1e-12)
    assert not np.allclose(sim.temporal_rate(after + 3600.0).sum(axis=0), rate[:12])


# -- the fit ------------------------------------------------------------------------
CROSS_SHIFT_DAYS = 21  # 2 Oct .. 15 Oct (BST) moved on to 23 Oct .. 5 Nov (the change: 29 Oct)


def _moved(t: np.ndarray, days: float) -> np.ndarray:
    """The same wall-clock times `days` later."""
    return WallClock(TZ).days_later(t, days)


@lru_cache(maxsize=2)
def _windows():
    sim = Simulator(seed=8, detections_per_day=1500.0, tz=TZ)
    det = sim.sample(local("2017-10-02T00:00"), 14)
    spans = np.asarray(det.coverage)
    plain = (det.t, det.x, det.y, spans)
    crossing = (_moved(det.t, CROSS_SHIFT_DAYS), det.x, det.y, _moved(spans, CROSS_SHIFT_DAYS))
    return plain, crossing


def _fit_window(window, tz: str) -> WhyteModel:
    t, x, y, spans = window
    domain = Domain.from_coverage(spans, BOUNDS, tz=tz)
    return fit(t, x, y, domain=domain, options=FitOptions(select=False, max_periods=2))


def test_a_fortnight_across_the_change_fits_the_same_model_as_one_that_does_not_cross():
    plain, crossing = _windows()
    assert np.ptp(WallClock(TZ).local(crossing[0]) - crossing[0]) == 3600  # it does cross
    a, b = _fit_window(plain, TZ), _fit_window(crossing, TZ)
    assert b.clock_tz == TZ
    np.testing.assert_allclose(b.periods_, a.periods_)
    assert DAY_S in a.periods_
    np.testing.assert_allclose(b.means_, a.means_, atol=1e-5)
    np.testing.assert_allclose(b.alphas_, a.alphas_, rtol=1e-4)
    xe, ye = np.linspace(BOUNDS[0], BOUNDS[1], 21), np.linspace(BOUNDS[2], BOUNDS[3], 21)
    asked = local("2017-10-20T08:00") + 3600.0 * np.arange(12)  # the Friday after each
    np.testing.assert_allclose(
        b.map(xe, ye, _moved(asked, CROSS_SHIFT_DAYS)), a.map(xe, ye, asked), rtol=1e-3, atol=1e-9
    )


def test_on_utc_seconds_the_crossing_fortnight_fits_another_model():
    plain, crossing = _windows()
    a, b = _fit_window(plain, "UTC"), _fit_window(crossing, "UTC")
    xe, ye = np.linspace(BOUNDS[0], BOUNDS[1], 21), np.linspace(BOUNDS[2], BOUNDS[3], 21)
    asked = local("2017-10-20T08:00") + 3600.0 * np.arange(12)
    moved = b.map(xe, ye, _moved(asked, CROSS_SHIFT_DAYS))
    assert np.max(np.abs(moved - a.map(xe, ye, asked))) > 0.05 * np.max(a.map(xe, ye, asked))


def test_fold_days_start_at_the_same_wall_clock_hour_across_the_change():
    plain, crossing = _windows()
    starts = []
    for t, _, _, spans in (plain, crossing):
        domain = Domain.from_coverage(spans, BOUNDS, tz=TZ)
        starts.append(np.array(fold_days(t, np.ones(t.size), domain)))
    np.testing.assert_array_equal(starts[1], _moved(starts[0], CROSS_SHIFT_DAYS))
    shown = {datetime.fromtimestamp(v, LONDON).strftime("%H:%M") for v in starts[1]}
    assert len(shown) == 1 and starts[1][0] > local("2017-10-29T02:00")  # GMT days


def test_whyte_fit_keeps_the_sites_clock_into_the_snapshot():
    import whyte

    sim = Simulator(seed=3, detections_per_day=800.0, tz=TZ)
    det = sim.sample(local("2017-10-27T00:00"), 4)  # Fri 27 Oct .. Mon 30 Oct, across the change
    quick = {"select": False, "periods_s": (DAY_S,), "n_init": 1}
    est = whyte.fit(det.t, det.x, det.y, observed=det.coverage, bounds=BOUNDS, tz=TZ, **quick)
    back = snapshot.loads(est.to_bytes(1))
    assert est.model_.clock_tz == back.clock_tz == back.metadata["tz"] == TZ
    own = Domain.from_coverage(det.coverage, BOUNDS, tz="America/New_York")
    est = whyte.fit(det.t, det.x, det.y, observed=own, **quick)
    assert est.model_.clock_tz == est.tz_ == "America/New_York"


def _weekday_error(sim: Simulator, det, train_from: str, asked_from: str, tz: str) -> float:
    """Relative RMSD of site-wide hourly counts over the asked week's watched hours."""
    t0 = local(train_from)
    t1 = float(WallClock(TZ).days_later(t0, 14))
    spans = np.asarray(det.coverage)
    keep = (det.t >= t0) & (det.t < t1)
    domain = Domain.from_coverage(spans[(spans[:, 0] >= t0) & (spans[:, 1] <= t1)], BOUNDS, tz=tz)
    quick = FitOptions(select=False, periods_s=(DAY_S,), n_init=1)
    model = fit(det.t[keep], det.x[keep], det.y[keep], domain=domain, options=quick)
    hours = [
        (a, a + 3600.0)
        for lo, hi in sim.watched_spans(local(asked_from), 5, (9.0, 18.0), True)
        for a in np.arange(lo, hi, 3600.0)
    ]
    pred = np.array([model.box_counts(*BOUNDS, a, b) for a, b in hours])
    truth = np.array([sim.expected_count(a, b) for a, b in hours])
    return float(np.sqrt(np.mean((pred - truth) ** 2)) / truth.mean())


def test_the_week_after_the_change_is_answered_as_well_as_the_week_before():
    sim = Simulator(seed=2, detections_per_day=3000.0, tz=TZ)
    det = sim.sample(local("2017-10-09T00:00"), 26)
    before = _weekday_error(sim, det, "2017-10-09T00:00", "2017-10-23T00:00", TZ)
    after = _weekday_error(sim, det, "2017-10-16T00:00", "2017-10-30T00:00", TZ)
    assert after == pytest.approx(before, rel=0.1)
    utc_after = _weekday_error(sim, det, "2017-10-16T00:00", "2017-10-30T00:00", "UTC")
    assert utc_after > 2 * before  # on UTC seconds the week after is an hour off
