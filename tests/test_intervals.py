"""The answers' intervals: negative binomial at the dispersion measured on held-out days."""

from __future__ import annotations

import zlib

import msgpack
import numpy as np
import pytest
from model_helpers import MONDAY, sim_sample
from query_helpers import handmade_model

from whyte.query import questions, snapshot
from whyte.trainer.dispersion import calibrated_dispersion, coverage
from whyte.trainer.domain import DAY_S, Domain
from whyte.trainer.fit import FitOptions, fit


def negative_binomial(rng, mean, dispersion, size=None):
    """Draws with variance mean + dispersion * mean² (numpy's n, p parametrisation)."""
    r = 1.0 / dispersion
    return rng.negative_binomial(r, r / (r + np.asarray(mean)), size)


@pytest.mark.parametrize("dispersion", [0.05, 0.4, 2.0])
@pytest.mark.parametrize("mean", [0.3, 1.0, 6.0, 40.0, 900.0])
def test_the_interval_holds_the_level_of_negative_binomial_counts(mean, dispersion):
    low, high = questions.count_interval(mean, 0.9, dispersion)
    draws = negative_binomial(np.random.default_rng(3), mean, dispersion, 100_000)
    assert np.mean((draws >= low) & (draws <= high)) >= 0.895
    assert np.mean(draws < low) <= 0.053 and np.mean(draws > high) <= 0.053
    poisson = questions.poisson_interval(mean, 0.9)
    assert low <= poisson[0] and high >= poisson[1]  # never narrower than Poisson


def test_the_vectorised_intervals_are_the_scalar_ones_at_any_dispersion():
    means = np.concatenate([[0.0, 0.02, 1.0, 3.5, 80.0, 2500.0],
                            np.random.default_rng(1).exponential(9.0, 144)])  # fmt: skip
    low, high = questions.count_intervals(means.reshape(10, 15), 0.8, 0.7)
    expected = np.array([questions.count_interval(m, 0.8, 0.7) for m in means])
    assert low.shape == (10, 15)
    assert np.array_equal(low.ravel(), expected[:, 0])
    assert np.array_equal(high.ravel(), expected[:, 1])


def test_p_any_is_the_negative_binomials_chance_of_a_detection():
    draws = negative_binomial(np.random.default_rng(5), 2.0, 1.5, 200_000)
    assert questions.p_any(2.0, 1.5) == pytest.approx(np.mean(draws > 0), abs=0.005)
    assert questions.p_any(2.0, 1.5) < questions.p_any(2.0)  # clumps leave more bins empty


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), 1e9, True, "0.3", None])
def test_a_nonsense_dispersion_is_refused(bad):
    with pytest.raises(ValueError):
        questions.check_dispersion(bad)


def test_answers_use_the_snapshots_dispersion_and_without_one_stay_poisson():
    model = handmade_model()
    t0 = MONDAY + 12.5 * 3600
    poisson = questions.expected_near(snapshot.loads(snapshot.dumps(model, 1)), 0, 0, t0, t0 + 3600)
    wide = snapshot.loads(snapshot.dumps(model, 1, dispersion=0.5))
    assert wide.metadata["dispersion"] == 0.5
    count = questions.expected_near(wide, 0, 0, t0, t0 + 3600)
    assert poisson.dispersion == 0.0
    assert (poisson.low, poisson.high) == questions.poisson_interval(poisson.expected)
    assert count.expected == poisson.expected and count.dispersion == 0.5
    assert (count.low, count.high) == questions.count_interval(count.expected, 0.9, 0.5)
    assert count.high - count.low > poisson.high - poisson.low
    assert count.as_dict()["dispersion"] == 0.5
    assert questions.best_times(wide, 0, 0, t0, t0 + 7200, 1800).count(t0).dispersion == 0.5


@pytest.mark.parametrize("bad", [-1.0, float("nan"), "wide", True, [0.3]])
def test_a_snapshot_with_a_hostile_dispersion_is_refused(bad):
    outer = msgpack.unpackb(snapshot.dumps(handmade_model(), 1))
    body = msgpack.unpackb(outer["body"])
    body["dispersion"] = bad
    packed = msgpack.packb(body, use_bin_type=True)
    data = msgpack.packb({"whyte": 2, "body": packed, "crc32": zlib.crc32(packed)})
    with pytest.raises(snapshot.SnapshotError, match="dispersion"):
        snapshot.loads(data)


def block_over_dispersed(rng, mean: np.ndarray, dispersion: float) -> np.ndarray:
    """Poisson counts of `mean` times a gamma factor shared by each 2 x 2 x 2 block of bins
    (a crowd early or late moves whole blocks): the dispersion is the same at both scales."""
    shape = tuple(-(-n // 2) for n in mean.shape)
    factor = rng.gamma(1.0 / dispersion, dispersion, shape)
    shared = factor.repeat(2, 0).repeat(2, 1).repeat(2, 2)[: mean.shape[0], : mean.shape[1]]
    return rng.poisson(mean * shared[:, :, : mean.shape[2]])


def test_calibration_on_simulated_over_dispersed_counts():
    rng = np.random.default_rng(11)
    mean = rng.gamma(0.6, 4.0, (16, 30, 30))  # a held-out day's predictions: few busy bins
    held_out = [(mean, block_over_dispersed(rng, mean, 0.6))]
    dispersion = calibrated_dispersion(held_out)
    assert 0.3 < dispersion < 1.2
    later = block_over_dispersed(rng, mean, 0.6)  # another day of the same site
    busy = mean >= 1.0
    inside = coverage(mean[busy], later[busy], dispersion, 0.9)
    assert 0.85 <= inside <= 0.95
    assert coverage(mean[busy], later[busy], 0.0, 0.9) < 0.8  # what Poisson promised
    poisson_day = [(mean, rng.poisson(mean))]
    assert calibrated_dispersion(poisson_day) < 0.05  # no spread beyond Poisson: none added
    assert calibrated_dispersion([(np.full((4, 3, 3), 0.1), np.zeros((4, 3, 3)))]) is None


def test_the_fit_measures_the_dispersion_of_clumped_detections_on_held_out_days():
    """Each simulated person is reported a random number of times (a tracker's repeats):
    counts spread beyond Poisson, the fit records a dispersion and a later day's counts
    fall inside the answers' intervals about as often as promised."""
    _, det = sim_sample(days=4, per_day=1500.0, seed=4)
    rng = np.random.default_rng(2)
    repeats = rng.geometric(0.25, det.t.size)
    t, x, y = (np.repeat(a, repeats) for a in (det.t, det.x, det.y))
    train = t < MONDAY + 3 * DAY_S
    domain = Domain.from_coverage(det.coverage, (-8.0, 10.0, -2.0, 15.0))
    options = FitOptions(select_stages=("clusters",), periods_s=(DAY_S,), max_iter=60)
    model = fit(t[train], x[train], y[train], domain=domain.within(det.coverage[:3]),
                options=options)  # fmt: skip
    assert model.metadata["dispersion"] > 0.05
    later = ~train
    edges_t = MONDAY + 3 * DAY_S + np.arange(9.0 * 3600, 18.0 * 3600 + 1, 1800.0)
    xe, ye = np.arange(-8.0, 10.01, 1.0), np.arange(-2.0, 15.01, 1.0)
    predicted = model.grid_counts(xe, ye, edges_t)
    observed, _ = np.histogramdd(np.column_stack([t[later], x[later], y[later]]),
                                 bins=(edges_t, xe, ye))  # fmt: skip
    busy = predicted >= 1.0
    inside = coverage(predicted[busy], observed[busy], model.metadata["dispersion"], 0.9)
    assert 0.8 <= inside <= 0.97
    assert coverage(predicted[busy], observed[busy], 0.0, 0.9) < 0.75
