"""Structure selection by forward validation (trainer/select.py) and the Poisson guard."""

import numpy as np
import pytest
from model_helpers import BOUNDS, DAY_S, LINCOLN, MONDAY, lincoln_day, sim_sample

from whyte.query import snapshot
from whyte.query.model import project_time
from whyte.trainer.domain import Domain
from whyte.trainer.em import kernel_peak_ratio
from whyte.trainer.fit import FitOptions, fit
from whyte.trainer.jobs import coverage_metadata
from whyte.trainer.select import PARAM_BYTES, VETO_BELOW, Score, Structure, fold_days

WEEK_S = 7 * DAY_S
PLANTED_S = 37 * 3600.0  # a period the simulator does not have


@pytest.fixture(scope="module")
def ten_days():
    """Ten consecutive days (Monday to the next Wednesday), daily and weekly rhythms."""
    _, det = sim_sample(10, per_day=3000.0, weekdays_only=False)
    return det, Domain.from_coverage(det.coverage, BOUNDS)


def _select(det, domain, lines=None, **kwargs):
    options = FitOptions(offer_periods_s=(PLANTED_S,), **kwargs)
    say = None if lines is None else lines.append
    return fit(det.t, det.x, det.y, domain=domain, options=options, progress=say)


PROGRESS: list[str] = []


@pytest.fixture(scope="module")
def selected(ten_days):
    return _select(*ten_days, lines=PROGRESS)


def _has(periods, period):
    return any(abs(p / period - 1) < 1e-3 for p in periods)


def test_selection_keeps_24_h_and_7_d_and_rejects_a_planted_period(selected):
    record = selected.metadata["selection"]
    assert _has(selected.periods_, DAY_S) and _has(selected.periods_, WEEK_S), record
    assert not _has(selected.periods_, PLANTED_S)
    # it was tried, and lost on the held-out days
    assert any("selection: k3 24h+" in line and "37h" in line for line in PROGRESS), PROGRESS
    labels = [row.rsplit(" ", 1)[0] for row in record["tried"]]
    assert record["folds"] == 2 and record["chosen"] in labels
    assert len(labels) <= 6 and record["tried_n"] >= len(labels)


def test_the_selection_record_round_trips_in_a_snapshot_of_at_most_2_kib(selected, ten_days):
    det, _ = ten_days
    meta = coverage_metadata(det.t, det.coverage, "Europe/London", "19:00-07:00", "lincoln", "main")
    # what the trainer service publishes: the coverage fields and the holdout score too
    data = snapshot.dumps(
        selected, 1, **meta, trained_through="2023-11-29", holdout="2023-11-29", holdout_rmsd=0.5
    )
    assert len(data) <= 2048
    assert snapshot.loads(data).metadata["selection"] == selected.metadata["selection"]


def test_no_candidate_too_big_for_the_snapshot_is_tried(selected):
    assert Structure((DAY_S, WEEK_S), 8).param_bytes() <= PARAM_BYTES
    assert Structure((DAY_S, WEEK_S, 12 * 3600.0), 8).param_bytes() > PARAM_BYTES
    for row in selected.metadata["selection"]["tried"]:
        clusters, periods = row.split()[:2]
        count = 0 if periods == "static" else periods.count("+") + 1
        assert Structure((DAY_S,) * count, int(clusters[1:])).param_bytes() <= PARAM_BYTES


def test_the_chosen_structure_is_stable_across_seeds(ten_days, selected):
    for seed in (1, 2):
        other = _select(*ten_days, seed=seed)
        assert other.metadata["selection"]["chosen"] == selected.metadata["selection"]["chosen"]


def test_the_same_data_and_seed_give_the_same_model(ten_days, selected):
    again = _select(*ten_days)
    for name in ("periods_", "means_", "covariances_", "alphas_"):
        assert np.array_equal(getattr(again, name), getattr(selected, name)), name
    assert (again.spatial is None) == (selected.spatial is None)
    if selected.spatial is not None:
        assert np.array_equal(again.spatial.codes, selected.spatial.codes)
    timing = ("fit_s", "s")  # wall times: the only things allowed to differ
    record, first = again.metadata["selection"], selected.metadata["selection"]
    assert {k: v for k, v in record.items() if k not in timing} == {
        k: v for k, v in first.items() if k not in timing
    }


def test_one_day_says_nothing_was_validated():
    _, det = sim_sample(1, per_day=3000.0)
    model = fit(det.t, det.x, det.y, domain=Domain.from_coverage(det.coverage, BOUNDS))
    assert model.metadata["selection"]["folds"] == 0
    assert "nothing validated" in model.metadata["selection"]["note"]


def _shifted(det, days_from: float, shift_s: float):
    """The detections and coverage with every day from `days_from` on moved later by shift_s."""
    start = np.floor(det.t.min() / DAY_S) * DAY_S + days_from * DAY_S
    t = np.where(det.t >= start, det.t + shift_s, det.t)
    cov = np.asarray(det.coverage, float)
    cov = np.where(cov >= start, cov + shift_s, cov)
    return t, cov


@pytest.mark.parametrize("shift_h", [0.0, 1.0])
def test_the_floor_is_chosen_when_test_days_shift_in_time_of_day(shift_h):
    _, det = sim_sample(10, per_day=3000.0, seed=3)  # eight weekdays
    t, cov = _shifted(det, 8, shift_h * 3600.0)  # the last two days (the held-out ones)
    model = fit(t, det.x, det.y, domain=Domain.from_coverage(cov, BOUNDS))
    floor = "f1h" in model.metadata["selection"]["chosen"]
    assert floor == (shift_h > 0), model.metadata["selection"]


def test_poisson_refinement_never_predicts_twice_the_observed_peak_where_unobserved():
    _, det = sim_sample(5, per_day=3000.0, watch=(9.0, 18.0))
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    opt = FitOptions(select=False, periods_s=(DAY_S,), poisson_iter=10, clusters=5)
    model = fit(det.t, det.x, det.y, domain=domain, options=opt)
    start = np.floor(det.t.min() / DAY_S) * DAY_S
    hours = start + 3600.0 * np.arange(14 * 24) + 1800.0
    seen = domain.contains_time(hours)
    totals = np.array([model.box_counts(*BOUNDS, h - 1800.0, h + 1800.0) for h in hours])
    assert totals[~seen].max() <= 2.0 * totals[seen].max()
    tc, _ = domain.time_bins(1800.0)
    probe = project_time(hours, model.periods_)
    for j in range(model.n_clusters):
        ratio = kernel_peak_ratio(
            model.means_[j], model.covariances_[j], project_time(tc, model.periods_), probe
        )
        assert ratio <= 2.0 + 1e-6


@pytest.mark.lincoln
def test_poisson_refinement_on_a_lincoln_day_stays_bounded_at_night():
    if not (LINCOLN / "2017-05-25.txt").exists():
        pytest.skip(f"Lincoln sample data set not found at {LINCOLN}")
    t, x, y = lincoln_day("2017-05-25.txt")
    domain = Domain.from_coverage([(t.min(), t.max())], (x.min(), x.max(), y.min(), y.max()))
    opt = FitOptions(select=False, periods_s=(DAY_S,), poisson_iter=10, clusters=8)
    model = fit(t, x, y, domain=domain, options=opt)
    night = np.floor(t.min() / DAY_S) * DAY_S + 4 * 3600.0
    bounds = domain.bounds
    at_four = float(model.box_counts(*bounds, night, night + 3600.0))
    hours = np.arange(np.ceil(t.min() / 3600.0), np.floor(t.max() / 3600.0)) * 3600.0
    busiest = max(float(model.box_counts(*bounds, h, h + 3600.0)) for h in hours)
    assert at_four <= 2.0 * busiest


def test_fold_days_start_in_the_sites_night_not_at_utc_midnight():
    # A site at UTC+9 watched 07:00-20:00 local: 22:00-11:00 UTC, across UTC midnight.
    rng = np.random.default_rng(0)
    monday = 1_700_438_400.0  # 00:00 UTC
    spans = [(monday + d * DAY_S - 2 * 3600, monday + d * DAY_S + 11 * 3600) for d in range(4)]
    t = np.concatenate([rng.uniform(lo, hi, 500) for lo, hi in spans])
    domain = Domain.from_coverage(np.array(spans), BOUNDS)
    starts = fold_days(t, np.ones(t.size), domain)
    assert len(starts) == 2
    for start, (lo, hi) in zip(starts, spans[::-1], strict=False):
        assert start + 1 <= lo and hi <= start + DAY_S - 1  # each working day held out whole
        assert int(((t >= start) & (t < start + DAY_S)).sum()) == 500
    assert all((s % DAY_S) / 3600 == 16 for s in starts)  # 01:00 local, mid-gap


def test_nearly_empty_days_are_not_held_out_while_a_fuller_day_is_left():
    rng = np.random.default_rng(1)
    spans = [(MONDAY + d * DAY_S + 7 * 3600, MONDAY + d * DAY_S + 20 * 3600) for d in range(9)]
    per_day = [1000, 1000, 1000, 1000, 1000, 40, 30, 1000, 50]  # Mon-Fri, a weekend, Mon, Tue
    t = np.concatenate([rng.uniform(lo, hi, n) for (lo, hi), n in zip(spans, per_day, strict=True)])
    domain = Domain.from_coverage(np.array(spans), BOUNDS)

    def held_out(days: int) -> list[int]:
        n = sum(per_day[:days])
        return [int((s - MONDAY) // DAY_S) for s in fold_days(t[:n], np.ones(n), domain)]

    assert held_out(5) == [4, 3]  # full days: the newest two
    assert held_out(7) == [4, 3]  # after a weekend: Friday and Thursday
    assert held_out(8) == [7, 4]  # Monday, then Friday
    assert held_out(9) == [7, 4]
    assert held_out(2) == [1]  # a day before it: held out
    light = np.concatenate([t[:1000], t[5000:5040]])  # Monday, then a nearly empty Saturday
    assert len(fold_days(light, np.ones(light.size), domain)) == 1  # no fuller day: as before


def _midday_crowd(sd_h: float, days: int = 6, per_day: int = 3000, seed: int = 0):
    """Days watched 07–20 h: 60 % a crowd around 13:00 (sd `sd_h`), 40 % spread evenly."""
    rng = np.random.default_rng(seed)
    parts = []
    for day in range(days):
        n = rng.poisson(per_day)
        crowd = rng.random(n) < 0.6
        hour = np.where(crowd, rng.normal(13.0, sd_h, n), rng.uniform(7.0, 20.0, n))
        x = np.where(crowd, rng.normal(2.0, 1.0, n), rng.normal(-2.0, 2.0, n))
        keep = (hour > 7.0) & (hour < 20.0)
        t = MONDAY + day * DAY_S + hour * 3600.0
        parts.append(np.column_stack([t, x, rng.normal(0.0, 1.5, n)])[keep])
    t, x, y = np.concatenate(parts).T
    watch = [
        (MONDAY + d * DAY_S + 7 * 3600.0, MONDAY + d * DAY_S + 20 * 3600.0) for d in range(days)
    ]
    return t, x, y, Domain.from_coverage(watch, (-8.0, 8.0, -6.0, 6.0))


def test_a_shifted_day_fold_turns_down_harmonics_that_do_not_survive_an_hour_out():
    t, x, y, domain = _midday_crowd(1.0)
    fits = {}
    for shifts in ((), (3600.0, -3600.0)):
        options = FitOptions(
            clusters=3,
            select_stages=("periods",),
            offer_periods_s=(12 * 3600.0, 8 * 3600.0),
            shift_folds_s=shifts,
        )
        fits[shifts] = fit(t, x, y, domain=domain, options=options)
    blind, shifted = fits[()], fits[(3600.0, -3600.0)]
    # in season alone, a third period sharpens the crowd; an hour out it loses
    assert len(blind.periods_) > len(shifted.periods_) >= 1, (
        blind.metadata["selection"],
        shifted.metadata["selection"],
    )
    rows = {
        r.rsplit(" ", 1)[0]: r.rsplit(" ", 1)[1] for r in shifted.metadata["selection"]["tried"]
    }
    chosen, other = shifted.metadata["selection"]["chosen"], blind.metadata["selection"]["chosen"]
    in_season, on_shift = (
        {label: float(rows[label].split("/")[i]) for label in (chosen, other)} for i in (1, 2)
    )
    assert in_season[chosen] <= 1.02 * in_season[other]  # in season: not paid for
    assert on_shift[chosen] < on_shift[other]


def test_the_shifted_days_veto_a_near_tie_but_never_a_clear_in_season_gain():
    incumbent = Score(rmsd=1.0, deviance=1.0, shifted_deviance=2.0)
    # 0.7 % better in season, 5.7 % worse an hour out: turned down
    assert not Score(0.993, 0.993, 2.114).beats(incumbent)
    assert Score(0.993, 0.993, 2.0).beats(incumbent)  # ... and taken when the shift agrees
    # 18 % better in season (the floor a timetable change had outgrown), 64 % worse shifted
    assert Score(0.876, 0.82, 3.28).beats(incumbent)
    assert Score(0.9, 1.0 - VETO_BELOW, 5.0).beats(incumbent)
    assert not Score(0.9, 1.0 - VETO_BELOW + 0.001, 5.0).beats(incumbent)
