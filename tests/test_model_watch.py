"""The daily watch and the fallback just outside it (query/watch.py)."""

import numpy as np
import pytest
from model_helpers import BOUNDS, DAY_S, MONDAY, sim_sample

from whyte.query.snapshot import SnapshotError, dumps, loads
from whyte.query.watch import HOLD_S, DailyWatch
from whyte.trainer.domain import Domain
from whyte.trainer.fit import FitOptions, fit


@pytest.fixture(scope="module")
def nine_to_six():
    _, det = sim_sample(5, per_day=3000.0, watch=(9.0, 18.0))
    options = FitOptions(select=False, periods_s=(DAY_S,), clusters=3)
    model = fit(
        det.t, det.x, det.y, domain=Domain.from_coverage(det.coverage, BOUNDS), options=options
    )
    return model


def _total(model, hour: float) -> float:
    t = MONDAY + 7 * DAY_S + hour * 3600.0
    return float(model.box_counts(*BOUNDS, t, t + 900.0))


def test_the_fit_records_the_hours_of_day_it_watched(nine_to_six):
    watch = nine_to_six.watch
    assert watch is not None and watch.bin_s == 900.0
    hours = np.flatnonzero(watch.bits) * 900.0 / 3600.0
    assert hours.min() == 9.0 and hours.max() == 17.75


def test_just_outside_the_watch_the_answer_fades_from_its_edge_instead_of_collapsing(nine_to_six):
    plain = nine_to_six.with_watch(None)
    edge = _total(nine_to_six, 9.0)
    assert _total(plain, 8.0) < 0.1 * _total(nine_to_six, 8.0)  # the mixture alone collapses
    assert _total(nine_to_six, 8.0) >= 0.3 * edge  # an hour out: a third of the edge's
    assert _total(nine_to_six, 3.0) <= np.exp(-5.0 * 3600.0 / HOLD_S) * edge + _total(plain, 3.0)
    for hour in (9.0, 12.5, 17.5):  # inside the watch nothing changes
        assert _total(nine_to_six, hour) == _total(plain, hour)


def test_a_map_and_a_point_agree_on_the_fallback(nine_to_six):
    t = MONDAY + 7 * DAY_S + 8.4 * 3600.0
    xc, yc = np.linspace(-4.0, 4.0, 5), np.linspace(-3.0, 3.0, 4)
    grid = nine_to_six.grid_density(xc, yc, [t])[0]
    points = nine_to_six.density(xc[:, None], yc[None, :], t)
    assert np.allclose(grid, points, rtol=1e-9, atol=1e-15) and grid.max() > 0


def test_the_watch_round_trips_in_a_snapshot(nine_to_six):
    back = loads(dumps(nine_to_six, 2))
    assert np.array_equal(back.watch.bits, nine_to_six.watch.bits)
    assert _total(back, 8.5) == _total(nine_to_six, 8.5)
    assert loads(dumps(nine_to_six.with_watch(None), 2)).watch is None


def test_a_watch_round_the_clock_or_of_nothing_is_no_watch():
    assert DailyWatch.from_spans([(MONDAY, MONDAY + DAY_S)], 900.0) is None
    assert DailyWatch.from_spans(np.empty((0, 2)), 900.0) is None
    watch = DailyWatch.from_spans([(MONDAY + 3600.0, MONDAY + 7200.0)], 1800.0)
    edge, weight = watch.nearest(MONDAY + np.array([0.0, 3600.0, 9000.0]))
    assert weight[1] == 0.0 and edge[1] == MONDAY + 3600.0
    assert edge[0] == MONDAY + 3600.0 and edge[2] == MONDAY + 5400.0
    assert np.allclose(weight[[0, 2]], np.exp(-1.0))


@pytest.mark.parametrize(
    "plain",
    [
        {"bin": 0.5, "bits": b"\x01"},
        {"bin": 7.0 * 3600.0, "bits": b"\x01"},
        {"bin": 900.0, "bits": b"\x01" * 12 + b"\x01"},
        {"bin": 900.0, "bits": bytes(12)},
        {"bin": "900", "bits": b"\x01" * 12},
        {"bin": 900.0, "bits": b"\x01" * 10**5},
        [900.0],
    ],
)
def test_a_hostile_watch_is_refused(plain):
    with pytest.raises(ValueError, match="daily watch"):
        DailyWatch.from_plain(plain)


def test_a_hostile_watch_field_fails_the_snapshot(nine_to_six, monkeypatch):
    monkeypatch.setattr(DailyWatch, "to_plain", lambda self: {"bin": 900.0, "bits": bytes(12)})
    with pytest.raises(SnapshotError, match="daily watch"):
        loads(dumps(nine_to_six, 2))
