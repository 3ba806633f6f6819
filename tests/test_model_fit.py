"""Fitting: known periods, mass conservation, coverage, the disc fast path, seeds, errors."""

import numpy as np
import pytest
from model_helpers import BOUNDS, DAY_S, LINCOLN, MONDAY, lincoln_day, sim_sample

from whyte.trainer.domain import Domain
from whyte.trainer.em import extend, fit_mixture, posteriors, resized
from whyte.trainer.fit import (
    FitOptions,
    fit,
    fit_from,
    fit_periods,
    predicted_histogram,
    prepare,
)
from whyte.trainer.periods import amplitude_spectrum, candidate_periods, fremen_spectrum

H = 3600.0
WEEK_S = 7 * DAY_S


def _hour_count(model, t0):
    return float(model.box_counts(*BOUNDS, t0, t0 + H))


# -- periods -----------------------------------------------------------------
@pytest.fixture(scope="module")
def weekday_fit():
    sim, det = sim_sample(21)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    return (
        sim,
        det,
        domain,
        fit(det.t, det.x, det.y, domain=domain, options=FitOptions(select=False)),
    )


def test_search_finds_24_h_then_7_d_from_weekday_office_hours(weekday_fit):
    _, _, _, model = weekday_fit
    tried = model.metadata["tried_s"]
    assert abs(tried[0] / DAY_S - 1) < 0.01
    assert abs(tried[1] / WEEK_S - 1) < 0.01
    assert abs(model.periods_[0] / DAY_S - 1) < 0.01
    rmsd = model.metadata["rmsd"]
    assert rmsd[1] < 0.7 * rmsd[0]  # the daily period cuts the error by a third or more


def test_the_plain_transform_aliases_where_the_least_squares_one_does_not(weekday_fit):
    _, det, domain, _ = weekday_fit
    opt = FitOptions(select=False)
    data = prepare(det.t, det.x, det.y, np.ones(len(det)), domain, opt)
    _, _, residual = fit_periods(data, (), 3, opt)
    periods = candidate_periods(2 * H, 14 * DAY_S)
    plain = periods[np.argmax(fremen_spectrum(data.tc, residual, periods))]
    ours = periods[np.argmax(amplitude_spectrum(data.tc, residual, data.frac, periods))]
    assert ours == pytest.approx(DAY_S)
    assert abs(plain / DAY_S - 1) > 0.1  # the 9-hour window's comb wins the plain spectrum


def test_both_periods_are_kept_when_whole_weeks_are_watched():
    _, det = sim_sample(21, per_day=2000.0, weekdays_only=False)
    model = fit(
        det.t,
        det.x,
        det.y,
        domain=Domain.from_coverage(det.coverage, BOUNDS),
        options=FitOptions(select=False, max_periods=2),
    )
    found = sorted(model.periods_)
    assert len(found) == 2
    assert abs(found[0] / DAY_S - 1) < 0.01 and abs(found[1] / WEEK_S - 1) < 0.01


# -- mass conservation ----------------------------------------------------------
@pytest.mark.parametrize("closed", [None, "19:00-07:00"])
def test_predictions_summed_over_the_observed_training_bins_equal_the_training_weight(closed):
    _, det = sim_sample(7)
    rng = np.random.default_rng(5)
    w = rng.integers(1, 4, len(det)).astype(float)
    domain = Domain.from_coverage(det.coverage, BOUNDS, closed_hours=closed)
    opt = FitOptions(select=False, periods_s=(DAY_S,))
    model = fit(det.t, det.x, det.y, weights=w, domain=domain, options=opt)
    # the same bins as fit(): it adds the cell mask estimated from the data
    data = prepare(det.t, det.x, det.y, w, _masked(domain, det), opt)
    # exact up to the float32 precision the model holds its parameters at
    assert predicted_histogram(model, data).sum() == pytest.approx(w.sum(), rel=1e-5)


def _masked(domain, det):
    from whyte.trainer.fit import with_space

    return with_space(domain, det.x, det.y, FitOptions(select=False))


# -- coverage -------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_afternoons():
    """Two weeks; on Mondays, Wednesdays and Fridays the robot leaves at 13:00."""
    sim, det = sim_sample(14)
    early = [d for d in range(14) if d % 7 in (0, 2, 4)]
    cut = np.zeros(len(det), dtype=bool)
    spans = []
    for t0, t1 in det.coverage:
        day = int((t0 - MONDAY) // DAY_S)
        if day in early:
            stop = MONDAY + day * DAY_S + 13 * H
            cut |= (det.t >= stop) & (det.t < t1)
            t1 = stop
        spans.append((t0, t1))
    keep = ~cut
    return sim, det.t[keep], det.x[keep], det.y[keep], spans, det.coverage


def test_unobserved_afternoons_are_not_learned_as_empty(short_afternoons):
    sim, t, x, y, spans, full = short_afternoons
    opt = FitOptions(select=False, periods_s=(DAY_S,))
    honest = fit(t, x, y, domain=Domain.from_coverage(spans, BOUNDS), options=opt)
    naive = fit(t, x, y, domain=Domain.from_coverage(full, BOUNDS), options=opt)
    tuesday, monday = MONDAY + 7 * DAY_S + DAY_S, MONDAY + 7 * DAY_S
    truth = np.mean(
        [sim.expected_count(d + 16 * H, d + 17 * H) for d in (monday, tuesday, tuesday + DAY_S)]
    )
    # a 16:00 hour, never observed on three days a week: the honest model knows its size
    assert _hour_count(honest, tuesday + 16 * H) == pytest.approx(truth, rel=0.2)
    # claiming those afternoons were watched teaches "fewer people" (3 of 5 empty)
    assert _hour_count(naive, tuesday + 16 * H) < 0.75 * _hour_count(honest, tuesday + 16 * H)


def test_closed_hours_make_nights_empty_and_leave_days_alone():
    sim, det = sim_sample(14)
    opt = FitOptions(select=False, periods_s=(DAY_S,))
    closed = Domain.from_coverage(det.coverage, BOUNDS, closed_hours="19:00-07:00")
    model = fit(det.t, det.x, det.y, domain=closed, options=opt)
    wednesday = MONDAY + 9 * DAY_S
    day = _hour_count(model, wednesday + 12 * H)
    assert _hour_count(model, wednesday + 2 * H) < 0.01 * day
    assert day == pytest.approx(
        sim.expected_count(wednesday + 12 * H, wednesday + 13 * H), rel=0.25
    )


def test_without_coverage_the_domain_is_estimated_from_the_data():
    sim, det = sim_sample(14)
    model = fit(det.t, det.x, det.y, options=FitOptions(select=False, periods_s=(DAY_S,)))
    wednesday = MONDAY + 9 * DAY_S
    for hour in (12, 16):
        truth = sim.expected_count(wednesday + hour * H, wednesday + (hour + 1) * H)
        assert _hour_count(model, wednesday + hour * H) == pytest.approx(truth, rel=0.25)
    assert model.metadata["coverage"]["obs_s"] == pytest.approx(10 * 9 * H, rel=0.1)


# -- the disc fast path ---------------------------------------------------------
def test_fast_disc_path_matches_the_plain_mixture_on_materialised_points():
    from sklearn.mixture import GaussianMixture

    from whyte.query.disc import disc_covariance
    from whyte.query.model import project_time
    from whyte.store.expansion import expand

    _, det = sim_sample(7, per_day=600.0)
    t, x, y = det.t, det.x, det.y
    z = np.column_stack([x, y, project_time(t, [DAY_S])])
    extra = np.zeros((4, 4))
    extra[0, 0] = extra[1, 1] = disc_covariance(0.5)
    fast = fit_mixture(z, np.ones(t.size), 3, extra_cov=extra, subsample=None, n_init=3)
    te, xe, ye, _ = expand(t, x, y, diameter_m=0.5, points=19)
    ze = np.column_stack([xe, ye, project_time(te, [DAY_S])])
    plain = GaussianMixture(
        3, covariance_type="full", n_init=3, random_state=0, reg_covar=1e-6, tol=1e-5
    ).fit(ze)
    order_f, order_p = np.argsort(fast.means[:, 0]), np.argsort(plain.means_[:, 0])
    assert np.allclose(fast.means[order_f], plain.means_[order_p], atol=0.03)
    assert np.allclose(fast.covariances[order_f], plain.covariances_[order_p], atol=0.02, rtol=0.03)
    assert np.allclose(fast.weights[order_f], plain.weights_[order_p], atol=0.01)


def test_weights_act_like_repeated_detections():
    _, det = sim_sample(7, per_day=800.0)
    opt = FitOptions(select=False, periods_s=(DAY_S,), subsample=None)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    weighted = fit(det.t, det.x, det.y, weights=np.full(len(det), 2.0), domain=domain, options=opt)
    rep = [np.repeat(a, 2) for a in (det.t, det.x, det.y)]
    repeated = fit(*rep, domain=domain, options=opt)
    assert np.allclose(weighted.means_, repeated.means_, atol=1e-4)
    assert np.allclose(weighted.alphas_, repeated.alphas_, rtol=1e-3)


# -- seeds ----------------------------------------------------------------------
@pytest.mark.parametrize("periods", [(DAY_S,), (DAY_S, WEEK_S)])
def test_results_are_stable_across_seeds(weekday_fit, periods):
    _, det, domain, _ = weekday_fit
    rmsds = []
    for seed in range(4):
        model = fit(
            det.t,
            det.x,
            det.y,
            domain=domain,
            options=FitOptions(select=False, seed=seed, periods_s=periods),
        )
        rmsds.append(model.metadata["rmsd"][-1])
    assert (max(rmsds) - min(rmsds)) / min(rmsds) < 0.01


def test_same_seed_same_model():
    _, det = sim_sample(7)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    a = fit(
        det.t, det.x, det.y, domain=domain, options=FitOptions(select=False, periods_s=(DAY_S,))
    )
    b = fit(
        det.t, det.x, det.y, domain=domain, options=FitOptions(select=False, periods_s=(DAY_S,))
    )
    assert np.array_equal(a.means_, b.means_) and np.array_equal(a.alphas_, b.alphas_)


# -- cluster count --------------------------------------------------------------
def test_cluster_count_is_chosen_on_held_out_days():
    _, det = sim_sample(10, per_day=1500.0)
    model = fit(
        det.t,
        det.x,
        det.y,
        domain=Domain.from_coverage(det.coverage, BOUNDS),
        options=FitOptions(select=False, clusters=None, cluster_range=(1, 4), max_periods=1),
    )
    scores = model.metadata["k_scores"]
    assert set(scores) == {"1", "2", "3", "4"}
    assert model.n_clusters >= 3  # three flows
    assert scores["3"] < scores["1"]


def test_one_day_falls_back_to_poisson_thinning():
    _, det = sim_sample(1, per_day=3000.0)
    model = fit(
        det.t,
        det.x,
        det.y,
        options=FitOptions(select=False, clusters=None, cluster_range=(1, 3), max_periods=1),
    )
    assert set(model.metadata["k_scores"]) == {"1", "2", "3"}
    assert model.n_clusters >= 2


# -- bad input ------------------------------------------------------------------
@pytest.mark.parametrize(
    "args, kwargs, message",
    [
        (([1.0, np.nan], [0, 1], [0, 1]), {}, "non-finite"),
        (([], [], []), {}, "no detections"),
        (([1.0, 2.0], [0.0], [0, 1]), {}, "same length"),
        (([1.0, 2.0], [0, 1], [0, 1]), {"weights": [1.0, -1.0]}, "weights must be >= 0"),
        (([1.0, 2.0], [0, 1], [0, 1]), {"weights": [0.0, 0.0]}, "sum to zero"),
        (([1.0, 2.0], [0, 1], [0, 1]), {"weights": [1.0]}, "shape"),
        (([[1.0, 2.0]], [0, 1], [0, 1]), {}, "1-dimensional"),
        ((["a", "b"], [0, 1], [0, 1]), {}, "numeric"),
    ],
)
def test_bad_inputs_raise_clear_value_errors(args, kwargs, message):
    with pytest.raises(ValueError, match=message):
        fit(*args, **kwargs)


def test_detections_outside_the_domain_are_an_error_when_none_is_left():
    domain = Domain.from_coverage([(0.0, 10.0)], BOUNDS)
    with pytest.raises(ValueError, match="inside the observed domain"):
        fit([100.0, 200.0], [0.0, 1.0], [0.0, 1.0], domain=domain)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"clusters": 0},
        {"init": "random"},
        {"cell_m": 0},
        {"min_period_s": 10.0, "max_period_s": 1.0},
        {"space": "sky"},
        {"periods_s": (0.0,)},
    ],
)
def test_bad_options_are_rejected(kwargs):
    with pytest.raises(ValueError):
        FitOptions(**kwargs)


# -- real data --------------------------------------------------------------------
@pytest.mark.lincoln
def test_lincoln_whyte_beats_mean_on_the_next_day():
    if not (LINCOLN / "2017-05-25.txt").exists():
        pytest.skip(f"Lincoln sample data set not found at {LINCOLN}")
    train, test = lincoln_day("2017-05-25.txt"), lincoln_day("2017-05-26.txt")
    model = fit(*train, options=FitOptions(select=False))
    cell, bin_s = 0.5, 1800.0
    xs, ys = np.concatenate([train[1], test[1]]), np.concatenate([train[2], test[2]])
    xe = np.arange(np.floor(xs.min()), xs.max() + cell, cell)
    ye = np.arange(np.floor(ys.min()), ys.max() + cell, cell)

    def counts(t, x, y, te):
        return np.histogramdd(np.column_stack([t, x, y]), bins=(te, xe, ye))[0]

    train_edges = np.arange(train[0].min() // bin_s * bin_s, train[0].max() + bin_s, bin_s)
    mean = counts(*train, train_edges).mean(axis=0)  # per cell, per bin of the watched day
    test_edges = np.arange(test[0].min() // bin_s * bin_s, test[0].max() + bin_s, bin_s)
    truth = counts(*test, test_edges)
    rmsd_whyte = np.sqrt(np.mean((model.grid_counts(xe, ye, test_edges) - truth) ** 2))
    rmsd_mean = np.sqrt(np.mean((mean[None] - truth) ** 2))
    assert rmsd_whyte < 0.97 * rmsd_mean, (rmsd_whyte, rmsd_mean)


def test_screening_picks_among_shortlisted_periods_by_rmsd():
    _, det = sim_sample(14)
    model = fit(
        det.t,
        det.x,
        det.y,
        domain=Domain.from_coverage(det.coverage, BOUNDS),
        options=FitOptions(select=False, screen=2, max_periods=1),
    )
    assert model.periods_.tolist() == [DAY_S]  # 24 h beats the window's 4 h comb on RMSD


def test_settings_map_to_fit_options():
    from whyte.core.settings import load
    from whyte.trainer.settings import fit_options

    config = load(
        environ={
            "WHYTE_MODEL_CLUSTERS": "0",
            "WHYTE_MODEL_INIT": "kmeans++",
            "WHYTE_MODEL_BIN_S": "600",
        }
    )
    options = fit_options(config.model)
    assert options.clusters is None and options.init == "kmeans++" and options.bin_s == 600.0
    assert fit_options(load(environ={}).model) == FitOptions()


def test_the_model_section_defaults_are_fit_options_defaults():
    from dataclasses import fields

    from whyte.core.settings import SETTINGS, ModelSettings
    from whyte.trainer.em import INITS

    for f in fields(ModelSettings):
        assert getattr(ModelSettings(), f.name) == getattr(FitOptions(), f.name), f.name
    assert SETTINGS["model.init"].check.rule == " or ".join(f"`{i}`" for i in INITS)


def test_poisson_refinement_fits_the_observed_window_and_keeps_the_mass():
    _, det = sim_sample(14)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    base = fit(
        det.t, det.x, det.y, domain=domain, options=FitOptions(select=False, periods_s=(DAY_S,))
    )
    opt = FitOptions(select=False, periods_s=(DAY_S,), poisson_iter=5)
    refined = fit(det.t, det.x, det.y, domain=domain, options=opt)
    assert refined.metadata["rmsd"][0] < 0.97 * base.metadata["rmsd"][0]
    data = prepare(det.t, det.x, det.y, np.ones(len(det)), _masked(domain, det), opt)
    assert predicted_histogram(refined, data).sum() == pytest.approx(len(det), rel=1e-5)


def test_posteriors_match_the_gaussian_densities_written_out():
    # The E-step is one product over quadratic features: check it against the formula.
    rng = np.random.default_rng(5)
    z = rng.normal(size=(400, 4)) * [3.0, 2.0, 0.5, 0.5] + [10.0, -4.0, 0.0, 0.0]
    mix = fit_mixture(z, np.ones(400), 3, subsample=None, seed=2)
    dens = []
    for pi, mu, cov in zip(mix.weights, mix.means, mix.covariances, strict=True):
        diff = z - mu
        maha = np.einsum("nd,de,ne->n", diff, np.linalg.inv(cov), diff)
        dens.append(pi * np.exp(-0.5 * maha) / np.sqrt(np.linalg.det(2 * np.pi * cov)))
    dens = np.array(dens).T
    assert np.allclose(posteriors(z, mix), dens / dens.sum(axis=1, keepdims=True), atol=1e-9)


def test_a_warm_start_with_one_period_more_fits_as_well_as_seeded_starts():
    _, det = sim_sample(6, per_day=3000.0)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    opt = FitOptions(clusters=3, select=False)
    data = prepare(det.t, det.x, det.y, np.ones(det.t.size), domain, opt)
    *_, incumbent = fit_from(data, (), 3, opt)
    _, warm_rmsd, _, mix = fit_from(data, (DAY_S,), 3, opt, start=incumbent)
    _, seeded_rmsd, _ = fit_periods(data, (DAY_S,), 3, opt)
    assert mix.means.shape == (3, 4) and mix.converged
    assert warm_rmsd <= 1.05 * seeded_rmsd  # measured: the same optimum (ratio 1.000)
    with pytest.raises(ValueError, match="dimensions"):
        extend(np.column_stack([data.x, data.y]), data.w, mix)  # space only: 2 < 4


def test_resized_splits_the_heaviest_keeping_its_moments_and_shrinks_to_the_heaviest():
    rng = np.random.default_rng(3)
    z = rng.normal(size=(600, 4)) * [3.0, 1.0, 0.5, 0.5]
    mix = fit_mixture(z, np.ones(600), 3, subsample=None, seed=1)
    grown = resized(mix, 4)
    j = int(np.argmax(mix.weights))
    pair = [i for i in range(4) if not any(np.allclose(grown.means[i], m) for m in mix.means)]
    assert len(pair) == 2 and np.isclose(grown.weights[pair].sum(), mix.weights[j])
    mean = grown.means[pair].mean(axis=0)
    spread = np.cov(grown.means[pair].T, bias=True)
    assert np.allclose(mean, mix.means[j])
    assert np.allclose(grown.covariances[pair[0]] + spread, mix.covariances[j])
    shrunk = resized(mix, 2)
    heaviest = np.sort(np.argsort(mix.weights)[::-1][:2])
    assert np.allclose(shrunk.means, mix.means[heaviest])
    assert np.isclose(shrunk.weights.sum(), 1.0)
