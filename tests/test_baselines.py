"""Per-cell baselines (Mean, Hist, FreMEn) on hand-made data and on the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from whyte.ingest.sim import Simulator
from whyte.trainer.baselines import (
    FreMEn,
    Hist,
    Mean,
    cell_series,
    fremen_from_spectrum,
    fremen_periods,
    fremen_spectrum,
)
from whyte.trainer.domain import Domain

DAY = 86_400.0
MONDAY = 1_700_438_400.0  # 2023-11-20 00:00 UTC, a Monday
BOUNDS = (-8.0, 10.0, -2.0, 15.0)
X_EDGES = np.arange(-8.0, 10.5, 1.0)
Y_EDGES = np.arange(-2.0, 15.5, 1.0)


@pytest.fixture(scope="module")
def two_weeks():
    """Two weeks, watched 07:00-20:00 on weekdays (nights and weekends unobserved)."""
    sim = Simulator(seed=11, detections_per_day=6000)
    d = sim.sample(MONDAY, 14, watch=(7.0, 20.0), weekdays_only=True)
    return sim, d, Domain.from_coverage(d.coverage, BOUNDS)


def _spans_total(model, domain: Domain, bin_s: float) -> float:
    total = 0.0
    for t0, t1 in domain.counted:
        total += model.grid_counts(X_EDGES, Y_EDGES, np.arange(t0, t1 + 1.0, bin_s)).sum()
    return float(total)


def test_mean_equals_the_per_cell_average():
    # 3 detections in cell (0, 0), 1 in cell (2, 1) of a 1 m lattice, 2 h observed.
    t = np.array([10.0, 20.0, 7000.0, 100.0])
    x = np.array([0.2, 0.5, 0.9, 2.5])
    y = np.array([0.1, 0.4, 0.6, 1.5])
    domain = Domain.from_coverage([(0.0, 7200.0)], (0.0, 3.0, 0.0, 2.0))
    model = Mean(cell_m=1.0, bin_s=600.0).fit(t, x, y, domain=domain)
    grid = model.grid_counts([0.0, 1.0, 2.0, 3.0], [0.0, 1.0, 2.0], [0.0, 1800.0])
    expected = np.zeros((1, 3, 2))
    expected[0, 0, 0] = 3 / 7200 * 1800
    expected[0, 2, 1] = 1 / 7200 * 1800
    np.testing.assert_allclose(grid, expected, rtol=1e-12, atol=1e-15)


def test_weights_count_as_detections():
    domain = Domain.from_coverage([(0.0, 3600.0)], (0.0, 1.0, 0.0, 1.0))
    one = Mean(cell_m=1.0).fit([5.0], [0.5], [0.5], weights=[4.0], domain=domain)
    four = Mean(cell_m=1.0).fit([5.0] * 4, [0.5] * 4, [0.5] * 4, domain=domain)
    np.testing.assert_allclose(one.rate_, four.rate_)


@pytest.mark.parametrize(
    "make",
    [
        lambda: Mean(cell_m=1.0, bin_s=1800.0),
        lambda: Hist(24, cell_m=1.0, bin_s=1800.0),
        lambda: Hist(5, cell_m=1.0, bin_s=1800.0),
        lambda: FreMEn(3, cell_m=1.0, bin_s=1800.0),
    ],
)
def test_predictions_over_the_observed_training_time_sum_to_the_count(two_weeks, make):
    _, d, domain = two_weeks
    model = make().fit(d.t, d.x, d.y, domain=domain)
    assert _spans_total(model, domain, 1800.0) == pytest.approx(len(d), rel=1e-9)


def test_unobserved_nights_are_not_learned_as_empty(two_weeks):
    """Mean's rate is per observed second: 13 h a day observed, not 24 h."""
    _, d, domain = two_weeks
    watched = Mean(cell_m=1.0).fit(d.t, d.x, d.y, domain=domain)
    days = [(MONDAY + k * DAY, MONDAY + (k + 1) * DAY) for k in range(14)]
    everything = Mean(cell_m=1.0).fit(d.t, d.x, d.y, domain=Domain.from_coverage(days, BOUNDS))
    ratio = watched.rate_.sum() / everything.rate_.sum()
    assert ratio == pytest.approx(14 * 24 / (10 * 13), rel=1e-9)


def test_hist_recovers_the_daily_profile(two_weeks):
    sim, d, domain = two_weeks
    hist = Hist(24, cell_m=1.0, bin_s=3600.0).fit(d.t, d.x, d.y, domain=domain)
    wednesday = MONDAY + 16 * DAY  # a test day after training
    edges = wednesday + 3600.0 * np.arange(25)
    predicted = hist.grid_counts(X_EDGES, Y_EDGES, edges).sum(axis=(1, 2))
    # Truth: the hourly count averaged over the training weekdays.
    truth = np.array(
        [
            np.mean(
                [
                    sim.expected_count(
                        MONDAY + k * DAY + h * 3600.0, MONDAY + k * DAY + (h + 1) * 3600.0
                    )
                    for k in range(14)
                    if k % 7 < 5
                ]
            )
            for h in range(24)
        ]
    )
    busy = np.arange(7, 20)
    np.testing.assert_allclose(predicted[busy], truth[busy], rtol=0.12, atol=15.0)
    assert predicted[[8, 12, 16]].min() > 5 * predicted[[10, 14]].min()  # the bumps are kept


def test_hist_falls_back_to_the_mean_in_never_observed_hours(two_weeks):
    _, d, domain = two_weeks
    hist = Hist(24, cell_m=1.0, bin_s=3600.0).fit(d.t, d.x, d.y, domain=domain)
    mean = Mean(cell_m=1.0, bin_s=3600.0).fit(d.t, d.x, d.y, domain=domain)
    night = MONDAY + 16 * DAY + 3600.0 * np.array([2.0, 3.0])
    np.testing.assert_allclose(
        hist.grid_counts(X_EDGES, Y_EDGES, night), mean.grid_counts(X_EDGES, Y_EDGES, night)
    )


def test_fremen_finds_the_24_hour_component():
    sim = Simulator(seed=5, detections_per_day=6000)
    d = sim.sample(MONDAY, 14, watch=None, weekdays_only=False)
    domain = Domain.from_coverage(d.coverage, BOUNDS)
    model = FreMEn(1, cell_m=1.0, bin_s=1800.0).fit(d.t, d.x, d.y, domain=domain)
    shares = model.periods_found()
    assert max(shares, key=shares.get) == pytest.approx(24.0)
    assert shares[24.0] > 0.5


def test_fremen_candidate_periods_are_a_week_over_n_down_to_two_hours():
    periods = fremen_periods()
    assert periods.size == 84
    assert periods[0] == 7 * DAY and periods[-1] == pytest.approx(7200.0)
    assert 86_400.0 in periods  # n = 7


def test_fremen_predictions_are_never_negative(two_weeks):
    _, d, domain = two_weeks
    model = FreMEn(5, cell_m=0.5, bin_s=600.0).fit(d.t, d.x, d.y, domain=domain)
    grid = model.grid_counts(
        np.arange(-8, 10.01, 0.5),
        np.arange(-2, 15.01, 0.5),
        MONDAY + 21 * DAY + 600.0 * np.arange(145),
    )
    assert grid.min() >= 0.0


def test_fremen_from_a_shared_spectrum_equals_a_direct_fit(two_weeks):
    _, d, domain = two_weeks
    series = cell_series(d.t, d.x, d.y, None, domain.counted, 1.0, 1800.0)
    spectrum = fremen_spectrum(series, fremen_periods())
    a = fremen_from_spectrum(series, spectrum, 2)
    b = FreMEn(2, cell_m=1.0, bin_s=1800.0).fit_series(series)
    edges = MONDAY + 15 * DAY + 1800.0 * np.arange(49)
    np.testing.assert_allclose(
        a.grid_counts(X_EDGES, Y_EDGES, edges), b.grid_counts(X_EDGES, Y_EDGES, edges)
    )


def test_coarser_lattice_grids_aggregate_cells():
    t = np.array([1.0, 2.0, 3.0])
    x = np.array([0.1, 0.6, 1.2])
    y = np.array([0.1, 0.1, 0.1])
    domain = Domain.from_coverage([(0.0, 100.0)], (0.0, 2.0, 0.0, 1.0))
    model = Mean(cell_m=0.5).fit(t, x, y, domain=domain)
    coarse = model.grid_counts([0.0, 1.0, 2.0], [0.0, 1.0], [0.0, 100.0])
    np.testing.assert_allclose(coarse[0, :, 0], [2.0, 1.0])


def test_model_bytes_count_every_cell_of_the_area():
    domain = Domain.from_coverage([(0.0, 100.0)], (0.0, 9.99, 0.0, 4.99))
    args = ([1.0], [0.5], [0.5])
    assert Mean(cell_m=1.0).fit(*args, domain=domain).model_bytes(1.0) == 50 * 8
    assert Hist(24, cell_m=1.0).fit(*args, domain=domain).model_bytes(0.5) == 200 * 24 * 8
    fremen = FreMEn(5, cell_m=1.0).fit(*args, domain=domain)
    assert fremen.model_bytes(1.0) == 50 * (2 + 3 * 5) * 8


def test_bad_use_raises_clear_errors():
    with pytest.raises(RuntimeError, match="not fitted"):
        Mean().grid_counts([0, 1], [0, 1], [0, 1])
    domain = Domain.from_coverage([(0.0, 100.0)], (0.0, 2.0, 0.0, 2.0))
    model = Mean(cell_m=0.5).fit([1.0], [0.2], [0.2], domain=domain)
    with pytest.raises(ValueError, match="multiples of cell_m"):
        model.grid_counts([0.0, 0.3, 1.0], [0.0, 0.5], [0.0, 10.0])
    with pytest.raises(ValueError, match="no training detections"):
        Mean().fit([], [], [], domain=domain)
    with pytest.raises(ValueError, match="cell_m must be a positive"):
        Mean(cell_m=0.0).fit([1.0], [0.2], [0.2], domain=domain)


@pytest.mark.parametrize(
    "make",
    [
        lambda: Mean(cell_m=0.5, bin_s=1800.0),
        lambda: Hist(8, cell_m=0.5, bin_s=1800.0),
        lambda: FreMEn(4, cell_m=0.5, bin_s=1800.0),
    ],
)
def test_every_baseline_keeps_the_shared_contract(two_weeks, make):
    _, d, domain = two_weeks
    t, x, y = d.t.copy(), d.x.copy(), d.y.copy()
    model = make()
    assert model.fit(t, x, y, domain=domain) is model  # fit returns self
    np.testing.assert_array_equal(t, d.t)  # inputs untouched
    np.testing.assert_array_equal(x, d.x)
    xe, ye = np.arange(-8.0, 10.01, 0.5), np.arange(-2.0, 15.01, 0.5)
    edges = MONDAY + 16 * DAY + 1800.0 * np.arange(49)
    grid = model.grid_counts(xe, ye, edges)
    assert grid.shape == (48, xe.size - 1, ye.size - 1)
    assert grid.min() >= 0.0
    again = make().fit(t, x, y, domain=domain).grid_counts(xe, ye, edges)
    np.testing.assert_array_equal(grid, again)  # deterministic
    # Cells no detection ever reached (outside the T's corridors) predict nothing.
    xc, yc = 0.5 * (xe[:-1] + xe[1:]), 0.5 * (ye[:-1] + ye[1:])
    far = (np.abs(xc)[:, None] > 3.0) & (yc[None, :] > 4.0)
    assert grid[:, far].max() == 0.0
