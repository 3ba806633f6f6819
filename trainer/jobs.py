"""One retraining job: fit on the training days, score against the current model, decide.

Pure apart from the clock; runs in a spawned worker process so that fitting
never blocks the trainer's zenoh session (see `trainer.serve`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from whyte.query import snapshot
from whyte.query.coverage import WEEK_S, WeekCoverage
from whyte.query.model import WhyteModel
from whyte.trainer.domain import Domain, closed_spans, merge_spans
from whyte.trainer.fit import FitOptions, fit

SCORE_CELL_M = 0.5
SCORE_BIN_S = 1800.0


@dataclass(frozen=True)
class TrainingDay:
    """One day of raw detections and the spans watched that day (Unix s)."""

    day: str
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    coverage: np.ndarray  # (n, 2) watched [t0, t1) spans

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass(frozen=True)
class Job:
    """Fit on `train`; score it and the current model on `holdout`, which neither saw; if
    it passes, refit on `train` and `holdout` (`refit`)."""

    train: Sequence[TrainingDay]
    holdout: TrainingDay | None  # the most recent closed day
    bounds: tuple[float, float, float, float]
    closed_hours: str
    tz: str
    options: FitOptions
    version: int
    current: bytes | None = None  # the published snapshot to beat
    policy: str = "not-worse"  # or "always"
    tolerance: float = 0.0  # relative slack on the holdout RMSD
    site: str = ""  # recorded in the snapshot (empty: not recorded)
    area: str = ""
    refit: bool = True  # publish a model refitted with the holdout day, once it has passed


@dataclass
class Outcome:
    publish: bool
    reason: str
    snapshot: bytes | None
    metrics: dict = field(default_factory=dict)
    model: WhyteModel | None = None  # the in-memory model the snapshot was made from


def run(job: Job, progress: Callable[[str], None] | None = None) -> Outcome:
    """Fit on the training days, score new and current on the holdout day, decide; publish
    the new model refitted with the holdout day too (`job.refit`).

    The holdout day is the most recent closed day: the current model was
    trained before it closed and the new one is trained without it, so both
    are scored on a day neither saw. Once the new model has passed, the same
    fit is run again with that day included: the comparison judged the
    procedure on the newest day, and the newest day is the one a changed
    timetable shows first (without the refit the published model lags a day).
    """
    started = time.perf_counter()
    model = fit_days(job.train, job, progress)
    metrics: dict = {"validated_days": [d.day for d in job.train]}
    current = _load_current(job.current)
    if job.holdout is not None and len(job.holdout):
        metrics.update(
            holdout_day=job.holdout.day, holdout_rmsd=holdout_rmsd(model, job.holdout, job.bounds)
        )
        if current is not None and job.holdout.day in current.metadata.get("train_days", ()):
            metrics["current_saw_holdout"] = True  # refitted with it: no honest comparison
        elif current is not None:
            metrics["current_holdout_rmsd"] = holdout_rmsd(current, job.holdout, job.bounds)
    publish, reason = decide(metrics, current is not None, job.policy, job.tolerance)
    days = list(job.train)
    if publish and job.refit and "holdout_day" in metrics:
        days.append(job.holdout)
        model = fit_days(days, job, progress)
    t, _, _, spans = _concatenate(days)
    metrics.update(
        train_days=[d.day for d in days],
        train_detections=int(t.size),
        fit_s=round(time.perf_counter() - started, 3),
    )
    data = snapshot.dumps(
        model,
        job.version,
        **coverage_metadata(t, spans, job.tz, job.closed_hours, job.site, job.area),
        trained_through=days[-1].day,
        train_days=metrics["train_days"],  # a day that closes late is new to this model
        holdout=metrics.get("holdout_day"),
        holdout_rmsd=metrics.get("holdout_rmsd"),  # of the fit without the holdout day
    )
    metrics["snapshot_check_max_diff"] = snapshot_difference(
        model, data, job.bounds, (float(t.min()), float(t.max()))
    )
    if metrics["snapshot_check_max_diff"] > 0.0:  # never publish what robots would misread
        return Outcome(
            False,
            f"snapshot does not reproduce the fitted model "
            f"(max relative difference {metrics['snapshot_check_max_diff']:.3g})",
            None,
            metrics,
            model,
        )
    return Outcome(publish, reason, data, metrics, model)


def coverage_metadata(
    t: np.ndarray, spans: np.ndarray, tz: str, closed_hours: str, site: str = "", area: str = ""
) -> dict:
    """What a snapshot records of its coverage: site, area, zone, training span (detections
    and watched spans), watched seconds, and the week bitmap of observed and closed hours."""
    observed = merge_spans(spans)
    closed = np.empty((0, 2))
    if closed_hours:  # the site's closed hours hold every day: lay them over a whole week
        start = float(observed[0, 0]) if observed.size else float(t.min())
        closed = closed_spans(closed_hours, start, start + WEEK_S, tz)
    ends = [float(t.min()), float(t.max())] if t.size else []
    if observed.size:
        ends += [float(observed[0, 0]), float(observed[-1, 1])]
    meta: dict = {
        "tz": tz,
        "training_span": [min(ends), max(ends)],
        "coverage_s": float(np.sum(np.diff(observed, axis=1))),
        "week": WeekCoverage.from_spans(observed, tz, closed).to_plain(),
    }
    meta.update({k: v for k, v in (("site", site), ("area", area)) if v})
    return meta


def snapshot_difference(model: WhyteModel, data: bytes, bounds, span) -> float:
    """Largest relative difference between the in-memory model and its snapshot, on probe
    points over the area and the training span (0.0: the snapshot predicts identically)."""
    loaded = snapshot.loads(data)
    t = np.linspace(span[0], span[1], 7)
    x, y, t = np.meshgrid(
        np.linspace(bounds[0], bounds[1], 16),
        np.linspace(bounds[2], bounds[3], 16),
        t,
        indexing="ij",
    )
    expected, got = model.density(x, y, t), loaded.density(x, y, t)
    scale = max(float(np.max(np.abs(expected))), np.finfo(float).tiny)
    return float(np.max(np.abs(got - expected)) / scale)


def fit_days(days: Sequence[TrainingDay], job: Job, progress=None) -> WhyteModel:
    """The model of these days, with their coverage as the observed domain."""
    t, x, y, spans = _concatenate(days)
    if t.size == 0:
        raise ValueError(f"no detections in {', '.join(d.day for d in days) or 'no days'}")
    domain = Domain.from_coverage(spans, job.bounds, job.closed_hours or None, job.tz)
    return fit(t, x, y, domain=domain, options=job.options, progress=progress)


def decide(metrics: dict, has_current: bool, policy: str, tolerance: float) -> tuple[bool, str]:
    """Publish when there is nothing yet, when asked to always, or when not worse."""
    if not has_current:
        return True, "first model"
    if policy == "always":
        return True, "policy: always publish"
    new, old = metrics.get("holdout_rmsd"), metrics.get("current_holdout_rmsd")
    if metrics.get("current_saw_holdout"):  # a day closed late, no newer one since
        return True, f"the current model trained on {metrics['holdout_day']}: nothing to compare on"
    if new is None or old is None:
        return True, "no holdout day to compare on"
    if new <= old * (1.0 + tolerance):
        return True, f"holdout RMSD {new:.4g} <= current {old:.4g}"
    return False, f"holdout RMSD {new:.4g} worse than current {old:.4g}"


def holdout_rmsd(model: WhyteModel, day: TrainingDay, bounds) -> float:
    """RMSD (mean over bins) of predicted vs observed counts on the day's watched bins."""
    x_edges = np.arange(bounds[0], bounds[1] + SCORE_CELL_M / 2, SCORE_CELL_M)
    y_edges = np.arange(bounds[2], bounds[3] + SCORE_CELL_M / 2, SCORE_CELL_M)
    squares, bins = 0.0, 0
    for t0, t1 in merge_spans(day.coverage):  # robots report coverage in short pieces
        t_edges = np.append(np.arange(t0, t1, SCORE_BIN_S), t1)
        if t_edges[-1] - t_edges[-2] < 1.0:  # drop a sliver of a last bin
            t_edges = np.delete(t_edges, -2)
        if t_edges.size < 2:
            continue
        predicted = model.grid_counts(x_edges, y_edges, t_edges)
        observed, _ = np.histogramdd(
            np.column_stack([day.t, day.x, day.y]), bins=(t_edges, x_edges, y_edges)
        )
        squares += float(np.sum((predicted - observed) ** 2))
        bins += observed.size
    return float(np.sqrt(squares / bins)) if bins else float("nan")


def _concatenate(days: Sequence[TrainingDay]):
    if not days:
        empty = np.empty(0)
        return empty, empty, empty, np.empty((0, 2))
    t = np.concatenate([d.t for d in days])
    x = np.concatenate([d.x for d in days])
    y = np.concatenate([d.y for d in days])
    spans = np.concatenate([np.asarray(d.coverage, dtype=float).reshape(-1, 2) for d in days])
    return t, x, y, spans


def _load_current(data: bytes | None) -> WhyteModel | None:
    if data is None:
        return None
    try:
        return snapshot.loads(data)
    except snapshot.SnapshotError:
        return None
