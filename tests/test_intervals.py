"""The answers' intervals: negative binomial at the dispersion measured on held-out days."""

from __future__ import annotations

import math
import zlib

import msgpack
import numpy as np
import pytest
from model_helpers import MONDAY, sim_sample
from query_helpers import handmade_model

from whyte.query import questions, snapshot
from whyte.query.dispersion import DispersionTable
from whyte.trainer.dispersion import calibrated_dispersion, coverage, dispersion_table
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
    with pytest.raises(snapshot.SnapshotError, match="dispersion"):
        snapshot.loads(snapshot_with("dispersion", bad, 2))


def snapshot_with(name: str, value, fmt: int) -> bytes:
    """A handmade model's snapshot (format `fmt`) whose body field `name` is `value`,
    its checksum recomputed: only the field's own check can refuse it."""
    outer = msgpack.unpackb(snapshot.dumps(handmade_model(), 1))
    body = msgpack.unpackb(outer["body"])
    body[name] = value
    packed = msgpack.packb(body, use_bin_type=True)
    return msgpack.packb({"whyte": fmt, "body": packed, "crc32": zlib.crc32(packed)})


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


# One training day has no later day to show how the next departs from it: the stand-in
# (the day also an hour early and late) is on the wide side where, as in the simulator,
# every day keeps the timetable to the minute (0.966-0.975 at 1 m x 60 min, seeds 4-6).
TIMETABLE_KEPT = 0.98


@pytest.mark.parametrize("train_days", [3, 1])
def test_the_fit_measures_the_dispersion_of_clumped_detections(train_days):
    """Each simulated person is reported a random number of times (a tracker's repeats):
    counts spread beyond Poisson, the fit records a dispersion by box scale (on its
    held-out days; with one day, on that day moved an hour early and late) and a later
    day's counts fall inside the answers' intervals (at the dispersion of their box)
    about as often as promised."""
    _, det = sim_sample(days=4, per_day=1500.0, seed=4)
    rng = np.random.default_rng(2)
    repeats = rng.geometric(0.25, det.t.size)
    t, x, y = (np.repeat(a, repeats) for a in (det.t, det.x, det.y))
    train = t < MONDAY + train_days * DAY_S
    domain = Domain.from_coverage(det.coverage, (-8.0, 10.0, -2.0, 15.0))
    options = FitOptions(select_stages=("clusters",), periods_s=(DAY_S,), max_iter=60)
    model = fit(t[train], x[train], y[train], domain=domain.within(det.coverage[:train_days]),
                options=options)  # fmt: skip
    assert model.metadata["dispersion"] > 0.05
    assert len(model.metadata["dispersion_table"]) >= 2  # measured at several box scales
    later = t >= MONDAY + 3 * DAY_S
    xe, ye = np.arange(-8.0, 10.01, 1.0), np.arange(-2.0, 15.01, 1.0)
    for bin_s in (1800.0, 3600.0):  # 1 m x 30 min and 1 m x 60 min boxes
        edges_t = MONDAY + 3 * DAY_S + np.arange(9.0 * 3600, 18.0 * 3600 + 1, bin_s)
        predicted = model.grid_counts(xe, ye, edges_t)
        observed, _ = np.histogramdd(np.column_stack([t[later], x[later], y[later]]),
                                     bins=(edges_t, xe, ye))  # fmt: skip
        busy = predicted >= 1.0
        alpha = questions.dispersion_of(model, 1.0 * 1.0 * bin_s)
        inside = coverage(predicted[busy], observed[busy], alpha, 0.9)
        assert 0.8 <= inside <= (0.97 if train_days > 1 else TIMETABLE_KEPT), (bin_s, inside)
        assert coverage(predicted[busy], observed[busy], 0.0, 0.9) < 0.75


def merged(a: np.ndarray, space: int, time: int) -> np.ndarray:
    """Sums over blocks of `time` bins x `space` x `space` cells (sides divisible)."""
    k, nx, ny = a.shape
    return a.reshape(k // time, time, nx // space, space, ny // space, space).sum(axis=(1, 3, 5))


def core_and_halo_day(rng, mean: np.ndarray) -> np.ndarray:
    """Counts whose error grows with the box: a gamma factor shared by each 4 x 4 x 4 block,
    of dispersion 0.05 in the busy core (x cells < 24) and 0.8 in its faint halo. Small
    boxes are busy only in the core, large ones in the halo too (a model surest where it
    is busiest: a crowd's centre, not the stray walkers around it)."""
    k, nx, ny = mean.shape
    spread = np.where(np.arange(nx // 4) < 6, 0.05, 0.8)[None, :, None]
    factor = rng.gamma(1.0 / spread, spread, (k // 4, nx // 4, ny // 4))
    return rng.poisson(mean * factor.repeat(4, 0).repeat(4, 1).repeat(4, 2))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_dispersion_per_box_scale_calibrates_every_scale_where_one_value_cannot(seed):
    rng = np.random.default_rng(seed)
    mean = np.zeros((32, 48, 48))
    mean[:, :24], mean[:, 24:] = 6.0, 0.3  # per 0.5 m x 30 min bin
    held_out = [(mean, core_and_halo_day(rng, mean))]
    table = dispersion_table(held_out, 0.5, 1800.0)
    one = calibrated_dispersion(held_out)
    later = core_and_halo_day(rng, mean)  # another day of the same site
    shares = {}
    for space, time in ((1, 1), (2, 2), (4, 4)):
        mu, n = merged(mean, space, time), merged(later, space, time)
        busy = mu >= 1.0
        volume = (0.5 * space) ** 2 * 1800.0 * time
        alpha = table.at(volume)
        shares[space] = (
            coverage(mu[busy], n[busy], alpha, 0.9),
            coverage(mu[busy], n[busy], one, 0.9),
        )
    assert all(0.85 <= by_scale <= 0.95 for by_scale, _ in shares.values()), shares
    assert not all(0.8 <= single <= 0.97 for _, single in shares.values()), shares
    assert table.at(450.0) < table.at(28_800.0)  # large boxes need more


def test_the_table_is_interpolated_in_log_volume_and_clamped_at_its_ends():
    table = DispersionTable(np.array([450.0, 3600.0]), np.array([0.2, 0.8]))
    assert table.at(450.0) == 0.2 and table.at(3600.0) == 0.8
    assert table.at(math.sqrt(450.0 * 3600.0)) == pytest.approx(0.5)
    assert table.at(10.0) == 0.2 and table.at(1e9) == 0.8
    with pytest.raises(ValueError):
        table.at(0.0)


def test_answers_take_the_dispersion_of_their_box_and_old_snapshots_answer_as_before():
    model = handmade_model()
    rows = [[450.0, 0.2], [3600.0, 0.8], [28_800.0, 1.5]]
    tabled = snapshot.loads(snapshot.dumps(model, 1, dispersion=0.5, dispersion_table=rows))
    assert tabled.metadata["dispersion_table"] == rows
    t0 = MONDAY + 12.5 * 3600
    small = questions.expected_near(tabled, 0, 0, t0, t0 + 1800, radius_m=0.25)  # 450 m² s
    large = questions.expected_near(tabled, 0, 0, t0, t0 + 3600, radius_m=0.5)  # 3,600 m² s
    assert (small.dispersion, large.dispersion) == (0.2, 0.8)
    assert (large.low, large.high) == questions.count_interval(large.expected, 0.9, 0.8)
    assert questions.best_times(tabled, 0, 0, t0, t0 + 7200, 1800, radius_m=0.25).dispersion == 0.2
    hourly_cells = questions.presence_map(tabled, t0, cell_m=1.0, bounds=(-2, 2, -2, 2))
    assert hourly_cells.dispersion == 0.8  # p-any per 1 m cell per hour
    single = snapshot.loads(snapshot.dumps(model, 1, dispersion=0.5))  # written before tables
    for radius, hours in ((0.25, 0.5), (0.5, 1.0), (3.0, 8.0)):
        count = questions.expected_near(single, 0, 0, t0, t0 + hours * 3600, radius_m=radius)
        assert count.dispersion == 0.5
        assert (count.low, count.high) == questions.count_interval(count.expected, 0.9, 0.5)


@pytest.mark.parametrize(
    "bad",
    [
        "wide",
        [],
        [[450.0, 0.2]] * 17,
        [[450.0]],
        [[450.0, 0.2, 1.0]],
        [[3600.0, 0.8], [450.0, 0.2]],
        [[450.0, 0.2], [450.0, 0.3]],
        [[-1.0, 0.2]],
        [[float("nan"), 0.2]],
        [[450.0, float("inf")]],
        [[450.0, -0.1]],
        [[450.0, 1e9]],
        [[True, 0.2]],
        [["450", 0.2]],
        {"450": 0.2},
    ],
)
def test_a_snapshot_with_a_hostile_dispersion_table_is_refused(bad):
    with pytest.raises(snapshot.SnapshotError, match="dispersion"):
        snapshot.loads(snapshot_with("dtab", bad, 3))
