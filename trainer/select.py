"""Structure selection by forward validation: periods, recency, clusters, levels, smoothing, ….

The training fit cannot choose the model's structure: two days 48 h apart
fit a 22.4 h period as well as 24 h, and a week later its phase is wrong.
So the structure is chosen on held-out days with a rolling origin: fold i
trains on the days before the i-th most recent day and is scored on that
day (at most `MAX_FOLDS` folds, newest first). Stages, each starting from
the incumbent of the last:

1. periods, forward: the strongest period of the incumbent's residual on
   the newest fold's training days (the search's ranking, span rule
   included) and the calendar periods 24 h and 7 d whenever the training
   days make them identifiable (24 h: always; 7 d: the fold's training days
   span a week), whatever the span rule says, and any `offer_periods_s`;
   the best of them is added while it wins; the week added to a daily
   model is also offered with the next cluster count of `CLUSTERS` (a
   weekday of its own shape needs components of its own), and the
   incumbent is also challenged by itself with recency (2.): the newest
   days may differ by a rhythm the model lacks or because the site changed
   its timetable, and the folds tell which;
2. recency: the model's kernels fitted to the newest days first
   (`FitData.recency`, half-lives `HALF_LIVES_S`; with the week, each
   weekday keeping its share), when the newest fold's training days span a
   week; its α still count every day alike, so volumes are not forgotten;
3. clusters: `CLUSTERS` besides the incumbent's;
4. weekday levels (query/levels.py: how many people each weekday, the
   mixture keeping where and when), when the newest fold's training days
   span a week; laid on the incumbent's fitted mixture on each fold;
5. a temporal smoothing floor of `FLOOR_S` (no kernel narrower in time),
   switched on (or off, if the first period came with it: the first period
   step offers each period with and without the floor, as the floor acts
   on periods only);
6. Poisson refinement (`POISSON_ITER` iterations, em.py), not with recency:
   it fits kernels and levels on one likelihood, so the levels would follow
   the newest days too;
7. a per-cell spatial layer under the mixture (trainer/spatial.py) of each
   prior strength in `SPATIAL_PRIORS`, laid on the incumbent's fitted
   model on each fold (no refit: the layer only redraws space).

Each test day is also scored moved by each of `shift_folds_s` (default one
hour earlier and later: a crowd that arrives an hour early or late, as
after a timetable change). A challenger must win in season as before, and
must not raise the blended deviance, in which the shifted days weigh
`SHIFT_WEIGHT`, unless it wins the in-season deviance by `VETO_BELOW` or
more: a sharper structure whose small in-season gain is bought with a
larger loss an hour out is turned down, and in-season accuracy is never
traded away for robustness (the shifted days veto near-ties, they never
buy).

A candidate whose parameters would take more than `PARAM_BYTES` in the
snapshot (8 clusters with 3 periods: 1,440 B) is not tried: without a
spatial layer the snapshot stays under 2 KiB with its metadata, and a layer
adds at most 4,096 int8 cells before compression (16 KiB is the budget). A
challenger wins when its held-out Poisson deviance (per bin, over the
observed bins of the test days) is not higher, its held-out RMSD not higher
by more than `RMSD_SLACK`, and the geometric mean of the two ratios lower
by at least `MIN_GAIN` (near-ties keep the simpler model), and the blend
above is not higher. So no choice ever raises the held-out deviance. With
one observed day nothing can be validated: the defaults stand (and the
period search runs as before); with two, one fold of one training day: 7 d
cannot be validated. The record of what was tried and why goes into the
snapshot metadata (compact). The winner's predictions on the folds also
give the answers' dispersion (dispersion.py).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from whyte.query.model import WhyteModel
from whyte.query.watch import WATCH_BIN_S, DailyWatch
from whyte.trainer.clustering import (
    FitData,
    fit_from,
    predicted_histogram,
    prepare,
    with_layer,
    with_levels,
)
from whyte.trainer.dispersion import measured_dispersion, raw_counts
from whyte.trainer.domain import DAY_S, Domain
from whyte.trainer.em import Mixture, resized
from whyte.trainer.options import FitOptions
from whyte.trainer.periods import candidate_periods, strongest_period
from whyte.trainer.workers import SharedWorkers, can_spawn

WEEK_S = 7 * DAY_S
CALENDAR_S = (DAY_S, WEEK_S)
CLUSTERS = (2, 5, 8)
FLOOR_S = 3600.0
HALF_LIVES_S = (DAY_S, 2 * DAY_S, 4 * DAY_S)  # recency weighting: the newest days count more
SPATIAL_PRIORS = (3.0, 30.0)  # Gamma prior strengths of the spatial layer, in detections
SHIFT_WEIGHT = 0.2  # the shifted days' share of the blended deviance: a guard, not the goal
VETO_BELOW = 0.05  # the shifted days veto an in-season deviance gain below this share only
POISSON_ITER = 10
MAX_FOLDS = 2
LIGHT_DAY = 0.25  # a day under this share of the median day's weight is not held out
RMSD_SLACK = 0.02
MIN_GAIN = 0.005
PARALLEL_MIN = 40_000  # detections: below, two spawned workers cost more than they save
PARAM_BYTES = 1000  # a candidate's mixture parameters at most (2 KiB without a layer)
MAX_ROWS = 6  # tried candidates kept in the record (a compact record)
SAMPLE = 20_000  # training detections per fold: candidates are compared, not finished

Progress = Callable[[str], None] | None


@dataclass(frozen=True)
class Structure:
    """One candidate: what the selection varies."""

    periods_s: tuple[float, ...]
    clusters: int
    time_floor_s: float = 0.0
    poisson_iter: int = 0
    spatial_prior: float = 0.0  # 0: no spatial layer
    half_life_s: float = 0.0  # 0: every training day weighs the same
    weekday_levels: bool = False  # a level per weekday over the mixture (query/levels.py)

    def param_bytes(self) -> int:
        """Snapshot bytes of the parameters: float32 means, covariance triangles, weights."""
        d = 2 + 2 * len(self.periods_s)
        return 4 * self.clusters * (d + d * (d + 1) // 2 + 1) + 8 * len(self.periods_s)

    def label(self) -> str:
        """Compact name: ``k3 24h+168h f1h p10`` (the snapshot keeps these)."""
        periods = "+".join(f"{p / 3600:.4g}h" for p in self.periods_s) or "static"
        text = f"k{self.clusters} {periods}"
        if self.time_floor_s > 0:
            text += f" f{self.time_floor_s / 3600:.3g}h"
        if self.half_life_s > 0:
            text += f" h{self.half_life_s / DAY_S:g}d"
        if self.weekday_levels:
            text += " w"
        if self.poisson_iter > 0:
            text += f" p{self.poisson_iter}"
        if self.spatial_prior > 0:
            text += f" s{self.spatial_prior:g}"
        return text


@dataclass(frozen=True)
class Score:
    rmsd: float
    deviance: float  # mean Poisson deviance per observed bin
    shifted_deviance: float | None = None  # the same on the shifted test days; None: none
    by_fold: tuple[float, ...] = ()  # the deviance per observed bin of each fold's test day

    @property
    def blend(self) -> float:
        """The deviance a gain is judged on: the in-season one, `SHIFT_WEIGHT` of it the
        shifted days'."""
        if self.shifted_deviance is None:
            return self.deviance
        return (1.0 - SHIFT_WEIGHT) * self.deviance + SHIFT_WEIGHT * self.shifted_deviance

    def beats(self, other: Score) -> bool:
        """The in-season rule (deviance not higher, RMSD within `RMSD_SLACK`, a gain of
        `MIN_GAIN`), and, for an in-season gain under `VETO_BELOW`, no higher blended
        deviance: the shifted days can veto a near-tie, never buy, and never cost a clear
        in-season gain (measured: after a timetable change the veto kept a 1 h floor that
        the newest days had outgrown, 18 % worse in season)."""
        r = self.rmsd / max(other.rmsd, 1e-300)
        d = self.deviance / max(other.deviance, 1e-300)
        in_season = d <= 1.0 and r <= 1.0 + RMSD_SLACK and math.sqrt(r * d) < 1.0 - MIN_GAIN
        return in_season and (d <= 1.0 - VETO_BELOW or self.blend <= other.blend)


@dataclass
class _Fold:
    train: FitData
    test: FitData
    test_day: float  # UTC midnight of the held-out day
    counts: np.ndarray  # (K, nx, ny) raw detections in the test day's bins
    shifted: list[FitData] = field(default_factory=list)  # the test day moved by each shift


def select_structure(
    t, x, y, w, domain: Domain, opt: FitOptions, progress: Progress = None
) -> tuple[FitOptions, dict, Mixture | None, dict[str, Any]]:
    """The options of the chosen structure, the record of the choice, the winner's EM
    mixture on the newest fold (the final fit's warm start; None if nothing was fitted),
    and the dispersion of the winner's held-out counts as snapshot metadata
    (dispersion.measured_dispersion: empty if not measured)."""
    say = progress or (lambda _line: None)
    started = time.perf_counter()
    deadline = started + opt.select_budget_s
    base = Structure(tuple(opt.periods_s or ()), int(opt.clusters or 3))
    folds = _folds(t, x, y, w, domain, opt)
    record: dict = {"folds": len(folds)}
    work = replace(opt, select=False, refine_iter=min(opt.refine_iter, 10))
    if not folds:
        record["note"] = "one observed day: nothing validated, defaults and period search kept"
        say("selection: one observed day, nothing to validate on")
        return replace(opt, select=False), record, None, {}  # fit.py: shifted_day_dispersion
    tried: dict[Structure, Score] = {}
    residuals: dict[Structure, np.ndarray] = {}  # on the newest fold's training days
    mixtures: dict[tuple[Structure, int], Mixture] = {}  # each fold's fitted EM mixture
    predicted: dict[tuple[Structure, int], np.ndarray] = {}  # each fold's held-out counts
    models: dict[tuple[Structure, int], WhyteModel] = {}  # each fold's fitted model
    pool = _pool(folds, work, int(np.asarray(t).size), say)
    say(f"selection: {len(folds)} fold(s), {1 if pool is None else _workers()} worker(s)")
    try:

        def score_all(cands: list[Structure], incumbent: Structure | None = None) -> None:
            fresh = [c for c in cands if c not in tried and c.param_bytes() <= PARAM_BYTES]
            layered = [c for c in fresh if _layers_on(c, incumbent)]
            jobs = [
                (c, i, _warm_start(c, incumbent, mixtures.get((incumbent, i))))
                for c in fresh
                if c not in layered
                for i in range(len(folds))
            ]
            if pool is None:
                results = [_fold_error(c, folds[i], work, start) for c, i, start in jobs]
            else:
                results = pool.map(jobs)
            for c in layered:  # cheap: laid on the incumbent's models, in this process
                for i, fold in enumerate(folds):
                    jobs.append((c, i, None))
                    start = mixtures[(incumbent, i)]
                    results.append(_layer_error(c, fold, models[(incumbent, i)], start))
            for (c, i, _), result in zip(jobs, results, strict=True):
                mixtures[(c, i)], models[(c, i)] = result.mixture, result.model
                predicted[(c, i)] = result.predicted
            for c in fresh:
                mine = [r for (cand, _, _), r in zip(jobs, results, strict=True) if cand is c]
                tried[c] = _combine(mine)
                if mine[0].residual is not None:
                    residuals[c] = mine[0].residual
                say(
                    f"selection: {c.label()}: held-out RMSD {tried[c].rmsd:.4g}, "
                    f"deviance {tried[c].deviance:.4g}, shifted {_shown(tried[c])}"
                )

        best = base
        score_all([best])
        stages = []
        if opt.periods_s is None and "periods" in opt.select_stages:
            stages.append("periods")
            best = _period_stage(best, folds[0], work, tried, residuals, score_all, deadline)
        for stage, make in (
            ("recency", lambda b: _recency(b, opt, folds[0].train)),
            ("clusters", lambda b: [replace(b, clusters=k) for k in CLUSTERS if k != b.clusters]),
            ("levels", lambda b: _levels(b, folds[0].train)),
            (
                "floor",
                lambda b: [replace(b, time_floor_s=FLOOR_S - b.time_floor_s)] * bool(b.periods_s),
            ),
            ("poisson", lambda b: [replace(b, poisson_iter=POISSON_ITER)] * (b.half_life_s == 0)),
            ("spatial", lambda b: [replace(b, spatial_prior=a) for a in SPATIAL_PRIORS]),
        ):
            if stage not in opt.select_stages:
                continue
            if time.perf_counter() > deadline:
                record["budget"] = f"stopped before {stage}"
                break
            stages.append(stage)
            best = _challenge(best, make(best), tried, score_all)
    finally:
        if pool is not None:
            pool.close()
    record.update(_summary(best, base, tried, folds, opt, stages))
    dispersion = measured_dispersion(
        [(predicted[(best, i)], fold.counts) for i, fold in enumerate(folds)], opt.cell_m, opt.bin_s
    )
    record["s"] = round(time.perf_counter() - started, 2)
    say(f"selection: chose {best.label()} ({record['why']}), {_dispersions(dispersion)}")
    chosen = replace(
        opt,
        select=False,
        clusters=best.clusters,
        periods_s=best.periods_s,
        time_floor_s=best.time_floor_s,
        poisson_iter=best.poisson_iter,
        spatial_prior=best.spatial_prior,
        half_life_s=best.half_life_s,
        weekday_levels=best.weekday_levels,
    )
    return chosen, record, mixtures.get((best, 0)), dispersion


def _period_stage(best, newest, work, tried, residuals, score_all, deadline) -> Structure:
    """Add periods forward while one of the proposals wins on the held-out days. Recency
    competes with them (`_recency`): the newest days may differ from the others by a
    rhythm the model lacks, or because the site changed; the folds tell which."""
    while len(best.periods_s) < work.max_periods and time.perf_counter() < deadline:
        proposals = _proposals(best, residuals[best], newest.train, work)
        if not proposals:
            break
        cands = [replace(best, periods_s=p) for p in proposals]
        more = _more_clusters(best.clusters)
        cands += [replace(c, clusters=more) for c in cands if more and _opens_days(c, best)]
        if not best.periods_s and best.time_floor_s == 0:  # the floor only acts on periods
            cands += [replace(c, time_floor_s=FLOOR_S) for c in cands]
        cands += _recency(best, work, newest.train)
        challenger = _challenge(best, cands, tried, score_all)
        if challenger is best:
            break
        best = challenger
    return best


def _proposals(
    best: Structure, residual: np.ndarray, train: FitData, opt: FitOptions
) -> list[tuple[float, ...]]:
    """The search's next period in the incumbent's residual on the newest fold's training
    days (kept from its scoring), and the calendar ones."""
    span = train.domain.span
    candidates = candidate_periods(opt.min_period_s, opt.max_period_s, span[1] - span[0])
    found, _ = strongest_period(train.tc_wall, residual, train.frac, candidates, best.periods_s)
    offered = [] if found is None else [found]
    for period in (*identifiable_calendar(train), *opt.offer_periods_s):
        if period not in offered:
            offered.append(period)
    used = np.asarray(best.periods_s)
    fresh = [p for p in offered if not (used.size and np.any(np.abs(used - p) < 1e-3 * p))]
    return [(*best.periods_s, p) for p in fresh]


def _recency(best: Structure, opt: FitOptions, train: FitData) -> list[Structure]:
    """The incumbent with the newest days weighing more (`HALF_LIVES_S`), if the selection may
    vary recency, the incumbent has periods and is not yet weighted, and the newest fold's
    training days span a week (a shorter memory has nothing to forget: every day is recent)."""
    if "recency" not in opt.select_stages or not best.periods_s or best.half_life_s > 0:
        return []
    return [replace(best, half_life_s=h) for h in HALF_LIVES_S] * _spans_week(train)


def _levels(best: Structure, train: FitData) -> list[Structure]:
    """The incumbent with a level per weekday, if it has periods and the newest fold's
    training days span a week (each weekday's level is then learnt from days before)."""
    if best.weekday_levels or not best.periods_s:
        return []
    return [replace(best, weekday_levels=True)] * _spans_week(train)


def _spans_week(train: FitData) -> bool:
    """True if these training days span a week: recency has old days to forget, and each
    weekday's level is learnt from days before the fold's test day."""
    return WEEK_S in identifiable_calendar(train)


def _more_clusters(clusters: int) -> int | None:
    """The next cluster count of `CLUSTERS` above this one (None: none)."""
    return next((k for k in CLUSTERS if k > clusters), None)


def _opens_days(cand: Structure, incumbent: Structure) -> bool:
    """True if the candidate adds the week to a daily model: then some weekdays can take a
    shape of their own, and a shape of its own needs components of its own."""
    return DAY_S in incumbent.periods_s and cand.periods_s[-1] == WEEK_S


def identifiable_calendar(data: FitData) -> list[float]:
    """Calendar periods these training days can identify: 24 h always, 7 d over a week."""
    span = data.domain.span
    return [p for p in CALENDAR_S if p <= DAY_S or span[1] - span[0] >= p - 1.0]


def _challenge(best: Structure, cands: list[Structure], tried, score_all) -> Structure:
    score_all(cands, best)
    return winner(best, [c for c in cands if _vouched(c, best, tried)], tried)


def _vouched(cand: Structure, incumbent: Structure, tried: dict) -> bool:
    """False for a candidate that forgets faster than the incumbent unless it lowers the
    deviance on every fold's test day: a change shows on all the newest days, a chance
    gain on one (measured: a steady site's two near-empty weekend folds chose a half-life
    whose next Tuesday's error was 7 times the long memory's)."""
    if cand.half_life_s == 0 or cand.half_life_s == incumbent.half_life_s:
        return True
    if cand not in tried or incumbent not in tried:
        return False
    mine, theirs = tried[cand].by_fold, tried[incumbent].by_fold
    return all(a < b for a, b in zip(mine, theirs, strict=True))


def _warm_start(cand: Structure, incumbent: Structure | None, mixture):
    """The incumbent's mixture on a fold, if the candidate can start from it: the
    incumbent's periods first (a period more, another floor, Poisson refinement), or
    the same periods and floor with other clusters (em.resized: the heaviest kept, or
    split). Forward selection then compares each challenger with the solution it
    extends, and a seeded start's luck no longer decides between them."""
    if incumbent is None or mixture is None:
        return None
    if cand.periods_s[: len(incumbent.periods_s)] != incumbent.periods_s:
        return None
    if cand.clusters == incumbent.clusters:
        return mixture
    if cand.periods_s == incumbent.periods_s and cand.time_floor_s == incumbent.time_floor_s:
        return resized(mixture, cand.clusters)
    return None


def winner(incumbent, challengers: list, scores: dict):
    """The challenger that beats the incumbent with the lowest held-out deviance, or the
    incumbent. The rule of the structure selection, shared with the baselines' parameters
    (trainer.evaluation.baseline_params): one protocol chooses both."""
    wins = [c for c in challengers if c in scores and scores[c].beats(scores[incumbent])]
    if not wins:
        return incumbent
    return min(wins, key=lambda c: (scores[c].deviance, scores[c].rmsd))


@dataclass
class _FoldResult:
    """One candidate on one fold: its held-out sums, and what later stages reuse."""

    sq: float  # squared error over the test day's observed bins
    deviance: float  # Poisson deviance over them
    bins: int
    shifted_deviance: float  # over the shifted test days' observed bins
    shifted_bins: int
    residual: np.ndarray | None  # per training time bin (the next period is sought in it)
    mixture: Mixture  # the EM mixture (its challengers' warm start)
    model: WhyteModel  # the fitted model (a spatial layer is laid on it)
    predicted: np.ndarray  # its counts on the test day (the winner's give the dispersion)


def _fold_error(cand: Structure, fold: _Fold, work: FitOptions, start=None) -> _FoldResult:
    """The candidate fitted on the fold (from `start`, a warm start, if given), scored on
    its test day and the shifted copies of it."""
    opt = replace(work, time_floor_s=cand.time_floor_s, poisson_iter=cand.poisson_iter)
    k = min(cand.clusters, fold.train.w.size)
    train = replace(fold.train, half_life_s=cand.half_life_s)
    model, _, residual, mixture = fit_from(train, cand.periods_s, k, opt, start)
    if cand.weekday_levels:
        model = with_levels(model, train)
    return _held_out(model, fold, residual, mixture)


def _layers_on(cand: Structure, incumbent: Structure | None) -> bool:
    """True if the candidate is the incumbent with a spatial layer or weekday levels added:
    laid on the incumbent's fitted mixture, with no refit (neither changes the kernels)."""
    if incumbent is None:
        return False
    adds_layer = incumbent.spatial_prior == 0 < cand.spatial_prior
    adds_levels = cand.weekday_levels and not incumbent.weekday_levels
    return (adds_layer and replace(cand, spatial_prior=0.0) == incumbent) or (
        adds_levels and replace(cand, weekday_levels=False) == incumbent
    )


def _layer_error(cand: Structure, fold: _Fold, model, mixture) -> _FoldResult:
    """The incumbent's model on the fold with the candidate's spatial layer or weekday
    levels (its mixture, the incumbent's, stays the final fit's warm start)."""
    if cand.weekday_levels and model.levels is None:
        layered = with_levels(model, fold.train)
    else:
        layered = with_layer(model, fold.train, cand.spatial_prior)
    return _held_out(layered, fold, None, mixture)


def _held_out(model: WhyteModel, fold: _Fold, residual, mixture) -> _FoldResult:
    """Scored as the final model will answer: with the fold's watch and its fallback."""
    watched = model.with_watch(DailyWatch.from_spans(fold.train.domain.counted, WATCH_BIN_S))
    pred = predicted_histogram(watched, fold.test)
    obs = fold.test.hist * fold.test.inside
    shifted_dev, shifted_bins = 0.0, 0
    for day in fold.shifted:
        shifted_dev += poisson_deviance(
            predicted_histogram(watched, day), day.hist * day.inside, day.inside
        )
        shifted_bins += day.tc.size * int(day.inside.sum())
    return _FoldResult(
        float(np.sum((pred - obs) ** 2)),
        poisson_deviance(pred, obs, fold.test.inside),
        fold.test.tc.size * int(fold.test.inside.sum()),
        shifted_dev,
        shifted_bins,
        residual,
        mixture,
        model,
        pred,
    )


def poisson_deviance(pred: np.ndarray, obs: np.ndarray, inside: np.ndarray) -> float:
    """Σ 2 (y log(y/μ) − (y − μ)) over the bins inside the domain (μ floored at 1e-9)."""
    mu = np.maximum(pred, 1e-9)
    term = np.where(obs > 0, obs * np.log(np.maximum(obs, 1e-300) / mu), 0.0) - (obs - mu)
    return float(2.0 * np.sum(term * inside))


def _combine(results: list[_FoldResult]) -> Score:
    bins = max(1, sum(r.bins for r in results))
    shifted_bins = sum(r.shifted_bins for r in results)
    shifted = sum(r.shifted_deviance for r in results) / shifted_bins if shifted_bins else None
    return Score(
        float(np.sqrt(sum(r.sq for r in results) / bins)),
        float(sum(r.deviance for r in results) / bins),
        shifted,
        tuple(r.deviance / max(1, r.bins) for r in results),
    )


def _row(score: Score) -> str:
    """RMSD/deviance in season, /deviance on the shifted days if they were scored."""
    text = f"{score.rmsd:.4g}/{score.deviance:.4g}"
    return text if score.shifted_deviance is None else f"{text}/{score.shifted_deviance:.4g}"


def _shown(score: Score) -> str:
    return "-" if score.shifted_deviance is None else f"{score.shifted_deviance:.4g}"


def fold_days(t, w, domain: Domain) -> list[float]:
    """The held-out days of the rolling origin: their starts (Unix s), newest first.

    A fold day runs a wall-clock day (`domain.tz`: 23 or 25 h across a
    daylight-saving change) from `day_offset` (the site's quiet hours, not
    midnight). The newest days holding weighted detections in the domain's
    observed time, each with such a day before it, at most `MAX_FOLDS`,
    passing over nearly empty days (under `LIGHT_DAY` of the median day's
    weight) while a fuller day is left: a weekend's two folds cannot tell a
    model that answers Monday from one that answers only weekends (measured:
    both sites of the timetable bench chose `k3 168h` on a Sunday night, a
    Monday error of 1.3 weeks' mean hourly count; holding out the Friday and
    Thursday instead, 0.04-0.12). The weekend is still trained on, and
    weekday levels carry its volume. Fold i trains on the domain before its
    day and is scored on that day.
    Empty with one observed day. The baselines' parameters are chosen on the
    same days (trainer.evaluation.baseline_params).
    """
    t, w = np.asarray(t, float), np.asarray(w, float)
    seen = domain.contains_time(t) & (w > 0)
    clock = domain.wall_clock
    wall = clock.local(t[seen])
    offset = day_offset(wall, w[seen])
    days, index = np.unique(np.floor((wall - offset) / DAY_S), return_inverse=True)
    weight = np.bincount(index, weights=w[seen])
    later = days[1:]  # the first day has no day before it
    full = later[weight[1:] >= LIGHT_DAY * np.median(weight)]
    newest = (full if full.size else later)[::-1][:MAX_FOLDS]
    return [float(start) for start in clock.utc(newest * DAY_S + offset)]


def day_offset(t: np.ndarray, w: np.ndarray) -> float:
    """Where fold days start, in seconds after midnight of `t`'s clock: in the quietest hours.

    Even a local midnight can cut a working day in two (a night shift), and
    a site left in UTC would cut it far from Greenwich (UTC midnight is
    09:00 in Tokyo). The detections know where the night is: the middle of
    the longest run of hours of day (around the clock) that hold the least
    weight, on the hour.
    """
    if t.size == 0:
        return 0.0
    load = np.bincount(((t % DAY_S) // 3600).astype(np.int64), weights=w, minlength=24)[:24]
    quiet = np.append(load <= load.min(), load <= load.min())  # twice: runs wrap at midnight
    best_start, best_len, run = 0, 0, 0
    for hour, is_quiet in enumerate(quiet):
        run = run + 1 if is_quiet else 0
        if min(run, 24) > best_len:
            best_start, best_len = hour - run + 1, min(run, 24)
    return float((best_start + best_len // 2) % 24) * 3600.0


def _folds(t, x, y, w, domain: Domain, opt: FitOptions) -> list[_Fold]:
    """Rolling origin: the newest observed days held out in turn, each after the days before."""
    folds = []
    clock = domain.wall_clock
    for start in fold_days(t, w, domain):
        end = float(clock.days_later(start))
        train_t = t < start
        test_t = (t >= start) & (t < end)
        train_dom = domain.within(np.array([[domain.span[0], start]]))
        test_dom = domain.within(np.array([[start, end]]))
        tt, tx, ty, tw = _thinned(t[train_t], x[train_t], y[train_t], w[train_t], opt.seed)
        test_day = (t[test_t], x[test_t], y[test_t], w[test_t])
        try:
            train = prepare(tt, tx, ty, tw, train_dom, opt)
            test = prepare(*test_day, test_dom, opt)
        except ValueError:  # a day with nothing inside the domain's space: no fold
            continue
        shifted = [_shifted_day(test_day, test_dom, shift, opt) for shift in opt.shift_folds_s]
        counts = raw_counts(test, opt.cell_m, opt.bin_s)
        folds.append(_Fold(train, test, start, counts, [d for d in shifted if d is not None]))
    return folds


def _shifted_day(day: tuple, domain: Domain, shift_s: float, opt: FitOptions) -> FitData | None:
    """A test day whose crowd came shift_s later (earlier if < 0), under the same watch:
    the timetable moved, the robot's rounds did not. None if no detection stays watched."""
    t, x, y, w = day
    try:
        return prepare(t + shift_s, x, y, w, domain, opt)
    except ValueError:
        return None


def shifted_day_dispersion(
    model: WhyteModel, t, x, y, w, domain: Domain, opt: FitOptions
) -> dict[str, Any]:
    """The dispersion with one observed day, as snapshot metadata (empty: nothing busy).

    No later day is held out, so none can show how the next day departs from the
    model; the selection's stand-in for one is its shifted folds (a crowd an hour
    early or late). So the final model is scored against its own day as it was and
    moved by each of `opt.shift_folds_s`, pooled: a later day may keep the timetable
    or not. A rhythm fitted sharply to one day errs there as it will on the next day.
    (The day's odd hours held out from a fit on its even ones measured about two
    thirds of the dispersion a later Lincoln day showed at 1 m x 60 min: they share
    the day's own timing; docs/evaluation.md.)"""
    held_out = []
    for shift in (0.0, *opt.shift_folds_s):
        day = _shifted_day((t, x, y, w), domain, shift, opt)
        if day is not None:
            counts = raw_counts(day, opt.cell_m, opt.bin_s)
            held_out.append((predicted_histogram(model, day), counts))
    return measured_dispersion(held_out, opt.cell_m, opt.bin_s)


def _dispersions(meta: dict[str, Any]) -> str:
    """The measured dispersions in a progress line: ``dispersion 0.9 (0.5 to 1.7 by box)``."""
    if "dispersion" not in meta:
        return "no dispersion measured"
    alphas = [alpha for _, alpha in meta.get("dispersion_table", [])]
    by_box = f" ({min(alphas):.3g} to {max(alphas):.3g} by box)" if alphas else ""
    return f"dispersion {meta['dispersion']:.3g}{by_box}"


def _thinned(t, x, y, w, seed: int):
    """At most SAMPLE detections drawn by weight, each then carrying an equal share.

    Candidates only need to be ranked: a fit on a weighted random sample
    ranks them as the full fit does (the EM fits on such a sample anyway),
    and its cost no longer grows with the data (290,000 detections: the
    posteriors and refinement on all of them were most of the time).
    """
    if t.size <= SAMPLE:
        return t, x, y, w
    rng = np.random.default_rng(seed + 104_729)
    pick = np.sort(rng.choice(t.size, size=SAMPLE, replace=False, p=w / w.sum()))
    return t[pick], x[pick], y[pick], np.full(SAMPLE, w.sum() / SAMPLE)


def _summary(best, base, tried, folds, opt, stages) -> dict:
    """Compact record: folds, what was tried with its held-out scores, the winner, why."""
    keep = sorted(tried, key=lambda c: tried[c].deviance)[: MAX_ROWS - 2]
    shown = [c for c in tried if c in keep or c in (best, base)]  # in the order tried
    rows = [f"{c.label()} {_row(tried[c])}" for c in shown]
    newest = folds[0].train
    not_validated = []
    if WEEK_S not in identifiable_calendar(newest):
        not_validated.append("7 d: under a week")
    if len(folds) == 1:
        not_validated.append("1 fold")
    why = (  # the defaults are the first row of `tried`
        "no challenger lowered the held-out deviance"
        if best == base
        else f"held-out deviance {_sig(tried[best].deviance)} < {_sig(tried[base].deviance)}"
    )
    out = {
        "tried_n": len(tried),
        "test_days": [day_name(f.test_day) for f in folds],
        "stages": "".join(stage[0] for stage in stages),  # p(eriods) r(ecency) c(lusters) …
        "tried": rows,
        "chosen": best.label(),
        "why": why,
    }
    if not_validated:
        out["not_validated"] = not_validated
    return out


def _workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


# -- the worker pool: candidates are independent -------------------------------------
def _pool(folds: list[_Fold], work: FitOptions, size: int, say) -> SharedWorkers | None:
    """Two spawned workers holding the folds, or None (serial): small data, one core, or a
    main script that spawned workers would run again (`workers.can_spawn`).

    Threads measured no faster than serial here (the EM's arrays are small:
    the GIL, not numpy, bounds them).
    """
    if _workers() < 2 or size < PARALLEL_MIN:
        return None
    if not can_spawn():
        say("selection: serial (the main script calls the fit outside `if __name__ == '__main__'`)")
        return None
    return SharedWorkers(_task, (folds, work), _workers())


def _task(shared: tuple[list[_Fold], FitOptions], cand: Structure, fold: int, start) -> _FoldResult:
    folds, work = shared
    return _fold_error(cand, folds[fold], work, start)


def _sig(value: float) -> float:
    return float(f"{value:.4g}")


def day_name(start: float) -> str:
    """A fold day's name: the UTC date of its middle."""
    return time.strftime("%Y-%m-%d", time.gmtime(start + DAY_S / 2))
