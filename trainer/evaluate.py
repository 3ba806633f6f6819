"""Evaluation of whyte against the per-cell baselines: the paper's Fig. 3 and Table I.

Pure core, no I/O: ``sample_of`` turns parsed files into a sample with its
domain, ``evaluate`` fits every method on the training sample only and scores
it on the test sample's space-time grids, ``format_report`` renders the
result for people. The result is the JSON object that ``whyte-trainer
evaluate --json`` prints (see docs/evaluation.md for every decision).

Scoring: for each grid (cell_m x bin) the test detections (expanded like the
training data) are counted per box; RMSD = sqrt(mean over the scored boxes
of (M - H)^2), i.e. eq. 6 divided by the number of boxes, so that grids of
different sizes are comparable; the ratio 1 - RMSD/RMSD_Mean (eq. 9) is the
same for the sum and the mean form.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np

from whyte.ingest.readers import TextData
from whyte.query.core.local_days import LocalDays
from whyte.store.expansion import expand
from whyte.trainer.baselines import (
    CellSeries,
    FreMEn,
    Hist,
    Mean,
    cell_series,
    fremen_from_spectrum,
    fremen_periods,
    fremen_spectrum,
)
from whyte.trainer.domain import (
    Domain,
    daily_watch,
    local_day_starts,
    merge_spans,
    parse_closed_hours,
)

__all__ = [
    "DEFAULT_BINS_MIN",
    "DEFAULT_CELLS_M",
    "METHODS",
    "EvalOptions",
    "EvaluationError",
    "Sample",
    "check_options",
    "check_samples",
    "evaluate",
    "format_report",
    "parse_bins",
    "parse_cells",
    "sample_of",
]

DAY_S = 86_400.0
DEFAULT_CELLS_M = (0.1, 0.2, 0.5, 1.0)
DEFAULT_BINS_MIN = (10.0, 20.0, 30.0, 60.0)
TABLE_CELLS_M = (1.0, 0.5, 0.2, 0.1)  # the paper's Table I
HIST_INTERVALS = (1, 2, 3, 4, 6, 8, 12, 24)
FREMEN_COMPONENTS = (1, 2, 3, 4, 5)
METHODS = ("whyte", "mean", "hist", "fremen")
SCORINGS = ("domain", "watched")

Progress = Callable[[str], None]


class EvaluationError(ValueError):
    """The evaluation cannot run on these inputs (a user error: one clear line)."""


@dataclass(frozen=True)
class EvalOptions:
    cells_m: tuple[float, ...] = DEFAULT_CELLS_M
    bins_min: tuple[float, ...] = DEFAULT_BINS_MIN
    tz: str = "UTC"
    closed: str | None = None  # "HH:MM-HH:MM" local, counted as observed and empty
    disc_m: float = 0.5  # expansion diameter for every method's training data; 0 = off
    clusters: int | str | None = None  # whyte's clusters; None: FitOptions' default; "auto"
    seed: int = 0  # parameter-search randomness (Poisson thinning)
    periods_s: tuple[float, ...] | None = None  # whyte's fixed periods (no search); None = search


@dataclass(frozen=True)
class Sample:
    """Raw detections of a training or test set and where and when they were taken."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    w: np.ndarray
    domain: Domain  # bounds; observed (+ closed) time: what models learn from
    spans: np.ndarray = field(repr=False)  # (n, 2) the files' time domains (whole days/header)
    watched: np.ndarray = field(repr=False)  # (n, 2) each day's first-to-last detection
    name: str = "<sample>"

    def __len__(self) -> int:
        return int(self.t.size)


# -- options ----------------------------------------------------------------------
def parse_cells(text: str) -> tuple[float, ...]:
    """'0.1,0.2,0.5,1.0' -> cell sizes in metres (positive, distinct)."""
    return _positive_list(text, "--cells", "cell sizes in metres, e.g. 0.1,0.2,0.5,1.0")


def parse_bins(text: str) -> tuple[float, ...]:
    """'10,20,30,60' -> time bins in minutes (positive, distinct)."""
    return _positive_list(text, "--bins", "time bins in minutes, e.g. 10,20,30,60")


def _positive_list(text: str, flag: str, what: str) -> tuple[float, ...]:
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise EvaluationError(f"{flag}: expected {what}, got {text!r}") from None
    if not values or not all(np.isfinite(v) and v > 0 for v in values):
        raise EvaluationError(f"{flag}: expected positive {what}, got {text!r}")
    if len(set(values)) != len(values):
        raise EvaluationError(f"{flag}: values repeat in {text!r}")
    return values


def check_options(options: EvalOptions) -> None:
    """Raise EvaluationError for options that cannot work."""
    try:
        ZoneInfo(options.tz)
    except (ZoneInfoNotFoundError, ValueError):
        raise EvaluationError(
            f"--tz: unknown time zone {options.tz!r} (expected an IANA name such as Europe/London)"
        ) from None
    if options.closed:
        try:
            parse_closed_hours(options.closed)
        except ValueError as exc:
            raise EvaluationError(f"--closed: {exc}") from None
    if not (np.isfinite(options.disc_m) and options.disc_m >= 0):
        raise EvaluationError(f"--disc: expected a diameter in metres >= 0, got {options.disc_m}")
    if options.clusters not in (None, "auto") and not (
        isinstance(options.clusters, int) and options.clusters >= 1
    ):
        raise EvaluationError(
            f"--clusters: expected a positive integer or 'auto', got {options.clusters!r}"
        )
    for minutes in options.bins_min:
        if minutes * 60.0 > DAY_S:
            raise EvaluationError(f"--bins: a bin of {minutes:g} min is longer than a day")


# -- samples ----------------------------------------------------------------------
def sample_of(files: Sequence[TextData], options: EvalOptions, name: str) -> Sample:
    """The sample of one or more parsed files, with its domain.

    A file's range header is its domain (bounds and time, all observed).
    Without one: the data's extent (widened by the disc's radius) and the
    whole local days it touches; the observed time is each day's first to
    last detection (the robot's watch), plus any closed hours.
    """
    if not files:
        raise EvaluationError(f"{name}: no files given")
    spans, watched, observed, boxes = [], [], [], []
    for data in files:
        if len(data) == 0 and data.span is None:
            raise EvaluationError(f"{data.name}: no detections (and no range header)")
        day_watch = daily_watch(data.t, options.tz)
        watched.append(day_watch)
        if data.origins:  # a ROS bag: its topic's first to last message was watched
            cover = np.asarray(data.coverage, dtype=float).reshape(-1, 2)
            spans.append(cover)
            observed.append(cover)
            boxes.append(_extent(data, options.disc_m))
        elif data.span is not None:
            spans.append(np.array([data.span]))
            observed.append(np.array([data.span]))
            boxes.append(data.bounds)
        else:
            spans.append(_whole_days(data.t, options.tz))
            observed.append(day_watch)
            boxes.append(_extent(data, options.disc_m))
    t = np.concatenate([d.t for d in files])
    if t.size == 0:
        raise EvaluationError(f"{name}: the files hold no detections")
    order = np.argsort(t, kind="stable")
    bounds = _union_box(boxes, options.disc_m)
    domain = Domain.from_coverage(
        merge_spans(np.concatenate(observed)), bounds, options.closed or None, options.tz
    )
    return Sample(
        t[order],
        np.concatenate([d.x for d in files])[order],
        np.concatenate([d.y for d in files])[order],
        np.concatenate([d.w for d in files])[order],
        domain,
        merge_spans(np.concatenate(spans)),
        merge_spans(np.concatenate(watched)),
        name,
    )


def _extent(data: TextData, disc_m: float) -> tuple[float, float, float, float]:
    """The detections' extent widened by the disc's radius."""
    pad = 0.5 * disc_m
    return data.x.min() - pad, data.x.max() + pad, data.y.min() - pad, data.y.max() + pad


def _union_box(boxes, disc_m: float) -> tuple[float, float, float, float]:
    x0 = min(b[0] for b in boxes)
    x1 = max(b[1] for b in boxes)
    y0 = min(b[2] for b in boxes)
    y1 = max(b[3] for b in boxes)
    grow = max(disc_m, 0.1)  # a single point still gets an area
    if x1 <= x0:
        x0, x1 = x0 - grow, x1 + grow
    if y1 <= y0:
        y0, y1 = y0 - grow, y1 + grow
    return (float(x0), float(x1), float(y0), float(y1))


def _next_midnight(start: float, tz: str) -> float:
    days = LocalDays(tz)
    return days.end(days.day_of(start))


def _whole_days(t: np.ndarray, tz: str) -> np.ndarray:
    days = np.unique(local_day_starts(t, tz))
    return merge_spans(np.array([(d, _next_midnight(d, tz)) for d in days]))


# -- evaluation ---------------------------------------------------------------------
@dataclass
class _Points:
    """Expanded detections and the spans they were counted over."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    w: np.ndarray
    spans: list[tuple[float, float]]


def evaluate(
    train: Sample,
    test: Sample,
    options: EvalOptions = EvalOptions(),
    progress: Progress | None = None,
    whyte_fit=None,
) -> dict:
    """Fit every method on `train` only; score each on `test`'s grids.

    ``whyte_fit(sample, options, progress) -> (model, info)`` replaces the
    whyte fit (tests use it); by default ``trainer.fit.fit`` is used.
    """
    say = progress or (lambda _msg: None)
    check_options(options)
    check_samples(train, test)
    methods = {name: {"fit_s": 0.0, "model_bytes": {}, "params": {}} for name in METHODS}
    whyte_model, whyte_info = _fit_whyte(train, options, say, whyte_fit, methods)
    points = _expanded(train, options.disc_m)
    test_points = _expanded(test, options.disc_m)
    folds = _folds(train, options)
    say(f"baselines: parameters by {folds.method}; {len(folds)} folds")
    grids, chosen = [], {"hist": [], "fremen": []}
    for cell_m in options.cells_m:
        for bin_min in options.bins_min:
            say(f"grid {cell_m:g} m x {bin_min:g} min")
            grids.extend(
                _score_grid(
                    cell_m,
                    bin_min * 60.0,
                    points,
                    folds,
                    train,
                    test,
                    test_points,
                    whyte_model,
                    options,
                    methods,
                    chosen,
                )
            )
    _finish_methods(methods, chosen, train, whyte_info, folds.method)
    return {"methods": methods, "grids": grids}


def check_samples(train: Sample, test: Sample) -> None:
    """Both sets hold detections and the test set's domain starts after training's ends."""
    if len(train) == 0 or len(test) == 0:
        raise EvaluationError("the training and the test set must both hold detections")
    if test.spans[0, 0] < train.spans[-1, 1] - 1e-6:
        raise EvaluationError(
            f"the test data must come after the training data: test starts "
            f"{_iso(test.spans[0, 0])}, training ends {_iso(train.spans[-1, 1])}"
        )


def _iso(t: float) -> str:
    return datetime.fromtimestamp(float(t), ZoneInfo("UTC")).strftime("%Y-%m-%d %H:%M UTC")


def _fit_whyte(train: Sample, options: EvalOptions, say: Progress, whyte_fit, methods):
    say(f"whyte: fitting on {len(train)} training detections")
    fit_fn = whyte_fit or _default_whyte_fit
    start = time.perf_counter()
    model, info = fit_fn(train, options, say)
    methods["whyte"]["fit_s"] = time.perf_counter() - start
    return model, info


def _default_whyte_fit(train: Sample, options: EvalOptions, say: Progress):
    """The real model (trainer.fit), expansion handled as its known kernel."""
    from whyte.query.snapshot import dumps
    from whyte.trainer.fit import FitOptions, fit

    kwargs: dict = {"disc_diameter_m": options.disc_m}
    if options.periods_s is not None:
        kwargs["periods_s"] = tuple(options.periods_s)
    if options.clusters is not None:  # None keeps FitOptions' default
        kwargs["clusters"] = None if options.clusters == "auto" else options.clusters
    try:
        fit_options = FitOptions(**kwargs)
    except ValueError as exc:
        raise EvaluationError(f"whyte options: {exc}") from None
    try:
        model = fit(
            train.t,
            train.x,
            train.y,
            weights=train.w,
            domain=train.domain,
            options=fit_options,
            progress=lambda m: say(f"whyte: {m}"),
        )
    except ValueError as exc:  # the model's own input checks (e.g. all weights zero)
        raise EvaluationError(f"whyte cannot be fitted: {exc}") from None
    info = {
        "clusters": model.n_clusters,
        "periods_h": [round(float(p) / 3600.0, 3) for p in model.periods_s],
        "bytes": len(dumps(model, 0)),
    }
    return model, info


def _expanded(sample: Sample, disc_m: float) -> _Points:
    spans = [tuple(s) for s in sample.domain.counted]
    if disc_m > 0:
        t, x, y, w = expand(sample.t, sample.x, sample.y, sample.w, diameter_m=disc_m)
        return _Points(t, x, y, w, spans)
    return _Points(sample.t, sample.x, sample.y, sample.w, spans)


@dataclass(frozen=True)
class _Folds:
    """How the baselines' parameters are chosen on the training data."""

    method: str  # "leave-one-day-out" or "poisson-thinning"
    days: np.ndarray  # local midnights of the days held out in turn (leave one day out)
    halves: list[tuple[_Points, _Points]]  # (fit, held-out) points (Poisson thinning)

    def __len__(self) -> int:
        return int(self.days.size) if self.method == "leave-one-day-out" else len(self.halves)


def _folds(train: Sample, options: EvalOptions) -> _Folds:
    """Training-only folds for the baselines' parameters.

    Two or more days with counted (observed or closed) time: leave one day
    out. One day: Poisson thinning (each detection to one of two halves at
    random; each half is a Poisson process at half the rate, so a model
    fitted on one half predicts the other), both ways round.
    """
    counted = train.domain.counted
    days = _counted_days(counted, options.tz)
    if days.size >= 2:
        return _Folds("leave-one-day-out", days, [])
    rng = np.random.default_rng(options.seed)
    half = rng.random(len(train)) < 0.5
    a = _subset(train, half, counted, options.disc_m)
    b = _subset(train, ~half, counted, options.disc_m)
    return _Folds("poisson-thinning", np.empty(0), [(a, b), (b, a)])


def _counted_days(counted: np.ndarray, tz: str) -> np.ndarray:
    """Local midnights of the days that hold counted time."""
    days = []
    day = float(local_day_starts(counted[:1, 0], tz)[0])
    while day < counted[-1, 1]:
        after = _next_midnight(day, tz)
        overlap = np.minimum(counted[:, 1], after) - np.maximum(counted[:, 0], day)
        if np.clip(overlap, 0.0, None).sum() > 0:
            days.append(day)
        day = after
    return np.array(days)


def _fold_series(series: CellSeries, folds: _Folds, tz: str) -> list[tuple[CellSeries, CellSeries]]:
    """(fit, held-out) training histograms of each fold, on the cells of `series`.

    Leaving a day out only drops that day's bins (a bin belongs to the day of
    its centre), so the full histogram is sliced instead of rebuilt.
    """
    if folds.method == "leave-one-day-out":
        day = local_day_starts(series.starts + 0.5 * series.bin_s, tz)
        return [(_bins(series, day != d), _bins(series, day == d)) for d in folds.days]
    return [
        tuple(
            cell_series(p.t, p.x, p.y, p.w, p.spans, series.cell_m, series.bin_s, cells=series.keys)
            for p in pair
        )
        for pair in folds.halves
    ]


def _bins(series: CellSeries, keep: np.ndarray) -> CellSeries:
    return CellSeries(
        series.cell_m,
        series.bin_s,
        series.ix,
        series.iy,
        series.starts[keep],
        series.exposure_s[keep],
        series.counts[:, keep],
    )


def _subset(sample: Sample, keep: np.ndarray, spans: np.ndarray, disc_m: float) -> _Points:
    t, x, y, w = sample.t[keep], sample.x[keep], sample.y[keep], sample.w[keep]
    if disc_m > 0:
        t, x, y, w = expand(t, x, y, w, diameter_m=disc_m)
    return _Points(t, x, y, w, [tuple(s) for s in spans])


def _score_grid(
    cell_m, bin_s, points, folds, train, test, test_points, whyte_model, options, methods, chosen
) -> list[dict]:
    """Select h and f on the folds, fit on all training data, score on the test grids."""
    start = time.perf_counter()
    series = cell_series(points.t, points.x, points.y, points.w, points.spans, cell_m, bin_s)
    mean = Mean(cell_m, bin_s, options.tz).fit_series(series, train.domain.bounds)
    methods["mean"]["fit_s"] += time.perf_counter() - start
    start = time.perf_counter()
    fold_series = _fold_series(series, folds, options.tz)
    shared_s = time.perf_counter() - start  # the fold histograms serve both searches
    start = time.perf_counter()
    h, hist_cv = _select(fold_series, cell_m, bin_s, options, "hist")
    hist = Hist(h, cell_m, bin_s, options.tz).fit_series(series, train.domain.bounds)
    methods["hist"]["fit_s"] += time.perf_counter() - start + shared_s / 2
    start = time.perf_counter()
    f, fremen_cv = _select(fold_series, cell_m, bin_s, options, "fremen")
    fremen = FreMEn(f, cell_m, bin_s, options.tz).fit_series(series, train.domain.bounds)
    methods["fremen"]["fit_s"] += time.perf_counter() - start + shared_s / 2
    chosen["hist"].append(
        {"cell_m": cell_m, "bin_min": bin_s / 60.0, "h": h, "cv": hist_cv, "model": hist}
    )
    chosen["fremen"].append(
        {
            "cell_m": cell_m,
            "bin_min": bin_s / 60.0,
            "f": f,
            "cv": fremen_cv,
            "model": fremen,
            "periods_h": fremen.periods_found(),
        }
    )
    models = {"whyte": whyte_model, "mean": mean, "hist": hist, "fremen": fremen}
    return _grid_scores(
        cell_m, bin_s, models, test, test_points, {"hist": {"h": h}, "fremen": {"f": f}}
    )


def _select(fold_series, cell_m, bin_s, options, method) -> tuple[int, dict]:
    """The parameter with the lowest held-out RMSD summed over the folds."""
    candidates = HIST_INTERVALS if method == "hist" else FREMEN_COMPONENTS
    sse = dict.fromkeys(candidates, 0.0)
    boxes = 0
    for a, b in fold_series:
        boxes += b.counts.size
        if a.exposure_s.size == 0 or b.exposure_s.size == 0:
            continue
        spectrum = fremen_spectrum(a, fremen_periods()) if method == "fremen" else None
        for p in candidates:
            if method == "hist":
                model = Hist(p, cell_m, bin_s, options.tz).fit_series(a)
            else:
                model = fremen_from_spectrum(a, spectrum, p, options.tz)
            sse[p] += float(((model.series_counts(b) - b.counts) ** 2).sum())
    cv = {str(p): float(np.sqrt(v / max(boxes, 1))) for p, v in sse.items()}
    best = min(candidates, key=lambda p: (sse[p], p))  # ties: the smaller model
    return int(best), cv


def _grid_scores(cell_m, bin_s, models, test: Sample, test_points: _Points, params) -> list[dict]:
    x_edges, y_edges = (
        _lattice(lo, hi, cell_m)
        for lo, hi in (
            (test.domain.bounds[0], test.domain.bounds[1]),
            (test.domain.bounds[2], test.domain.bounds[3]),
        )
    )
    sq = {name: {s: 0.0 for s in SCORINGS} for name in models}
    boxes = dict.fromkeys(SCORINGS, 0)
    for t0, t1 in test.spans:
        t_edges = _time_edges(t0, t1, bin_s)
        counts = _histogram(test_points, x_edges, y_edges, t_edges)
        centres = 0.5 * (t_edges[:-1] + t_edges[1:])
        masks = {"domain": np.ones(centres.size, bool), "watched": _in_any(centres, test.watched)}
        for s, mask in masks.items():
            boxes[s] += int(mask.sum()) * counts.shape[1] * counts.shape[2]
        for name, model in models.items():
            diff2 = (model.grid_counts(x_edges, y_edges, t_edges) - counts) ** 2
            per_bin = diff2.sum(axis=(1, 2))
            for s, mask in masks.items():
                sq[name][s] += float(per_bin[mask].sum())
    out = []
    for s in SCORINGS:
        rmsd = {name: float(np.sqrt(sq[name][s] / max(boxes[s], 1))) for name in models}
        base = rmsd["mean"]
        ratio = {name: (1.0 - r / base) if base > 0 else 0.0 for name, r in rmsd.items()}
        out.append(
            {
                "cell_m": float(cell_m),
                "bin_min": bin_s / 60.0,
                "scoring": s,
                "rmsd": rmsd,
                "ratio": ratio,
                "boxes": boxes[s],
                "params": params,
            }
        )
    return out


def _lattice(lo: float, hi: float, cell_m: float) -> np.ndarray:
    """Edges on multiples of cell_m covering [lo, hi] (shared by every method)."""
    i0 = int(np.floor(lo / cell_m + 1e-9))
    i1 = max(int(np.ceil(hi / cell_m - 1e-9)), i0 + 1)
    return cell_m * np.arange(i0, i1 + 1)


def _time_edges(t0: float, t1: float, bin_s: float) -> np.ndarray:
    n = max(1, int(np.ceil((t1 - t0) / bin_s - 1e-9)))
    edges = t0 + bin_s * np.arange(n + 1)
    edges[-1] = min(edges[-1], t1)
    return edges


def _in_any(t: np.ndarray, spans: np.ndarray) -> np.ndarray:
    inside = np.zeros(t.size, bool)
    for a, b in spans:
        inside |= (t >= a) & (t < b)
    return inside


def _histogram(points: _Points, x_edges, y_edges, t_edges) -> np.ndarray:
    """Weighted counts per box (nt, nx, ny); points outside the grid are dropped."""
    nt, nx, ny = t_edges.size - 1, x_edges.size - 1, y_edges.size - 1
    it = np.searchsorted(t_edges, points.t, side="right") - 1
    ix = np.searchsorted(x_edges, points.x, side="right") - 1
    iy = np.searchsorted(y_edges, points.y, side="right") - 1
    ok = (it >= 0) & (it < nt) & (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    flat = (it[ok] * nx + ix[ok]) * ny + iy[ok]
    return np.bincount(flat, weights=points.w[ok], minlength=nt * nx * ny).reshape(nt, nx, ny)


def _finish_methods(methods, chosen, train: Sample, whyte_info: dict, selection: str) -> None:
    methods["whyte"]["params"] = {k: v for k, v in whyte_info.items() if k != "bytes"}
    hist_h = max(c["h"] for c in chosen["hist"])
    fremen_f = max(c["f"] for c in chosen["fremen"])
    for cell in TABLE_CELLS_M:
        key = f"{cell:g}"
        methods["whyte"]["model_bytes"][key] = int(whyte_info["bytes"])
        methods["mean"]["model_bytes"][key] = Mean().params_per_cell() * _cells(train, cell) * 8
        methods["hist"]["model_bytes"][key] = hist_h * _cells(train, cell) * 8
        methods["fremen"]["model_bytes"][key] = (2 + 3 * fremen_f) * _cells(train, cell) * 8
    methods["mean"]["params"] = {}
    methods["hist"]["params"] = {
        "selection": selection,
        "h_for_size": hist_h,
        "by_grid": [_public(c, "h") for c in chosen["hist"]],
    }
    methods["fremen"]["params"] = {
        "selection": selection,
        "f_for_size": fremen_f,
        "by_grid": [_public(c, "f") for c in chosen["fremen"]],
    }


def _public(choice: dict, key: str) -> dict:
    out = {
        "cell_m": choice["cell_m"],
        "bin_min": choice["bin_min"],
        key: choice[key],
        "cv_rmsd": choice["cv"],
    }
    if "periods_h" in choice:
        top = list(choice["periods_h"].items())[:3]
        out["strongest_periods_h"] = {f"{p:g}": round(share, 3) for p, share in top}
    return out


def _cells(train: Sample, cell_m: float) -> int:
    """Cells of a dense grid at cell_m over the training area (Table I counts them all)."""
    x0, x1, y0, y1 = train.domain.bounds
    return (_lattice(x0, x1, cell_m).size - 1) * (_lattice(y0, y1, cell_m).size - 1)


# -- report -----------------------------------------------------------------------
def format_report(result: dict) -> str:
    """The human-readable tables (Fig. 3 as numbers, Table I, fit times, what was found)."""
    lines = []
    for scoring in SCORINGS:
        lines.append(f"RMSD per box and ratio = 1 - RMSD/RMSD_Mean, scoring '{scoring}'")
        lines.append(
            f"{'cell':>6} {'bin':>7}  " + "  ".join(f"{m:>17}" for m in METHODS) + "  whyte best"
        )
        wins = total = 0
        for g in (g for g in result["grids"] if g["scoring"] == scoring):
            cells = []
            for m in METHODS:
                ratio = "" if m == "mean" else f" ({g['ratio'][m]:+.3f})"
                cells.append(f"{g['rmsd'][m]:.5f}{ratio}".rjust(17))
            best = g["ratio"]["whyte"] > max(g["ratio"]["hist"], g["ratio"]["fremen"])
            wins += best
            total += 1
            lines.append(
                f"{g['cell_m']:>5g}m {g['bin_min']:>4g}min  "
                + "  ".join(cells)
                + ("  yes" if best else "  no")
            )
        lines.append(f"whyte's ratio above Hist's and FreMEn's in {wins} of {total} grids")
        lines.append("")
    methods = result["methods"]
    lines.append("Model size (Table I; baselines: float64 parameters in every cell of the area)")
    hist_h = methods["hist"]["params"].get("h_for_size")
    fremen_f = methods["fremen"]["params"].get("f_for_size")
    names = {
        "whyte": "whyte",
        "mean": "mean",
        "hist": f"hist h={hist_h}",
        "fremen": f"fremen f={fremen_f}",
    }
    lines.append(f"{'cell':>6}  " + "  ".join(f"{names[m]:>12}" for m in METHODS))
    for cell in TABLE_CELLS_M:
        key = f"{cell:g}"
        row = [_size(methods[m]["model_bytes"][key]).rjust(12) for m in METHODS]
        lines.append(f"{cell:>5g}m  " + "  ".join(row))
    lines.append("")
    lines.append(
        "Fit time: "
        + ", ".join(f"{m} {methods[m]['fit_s']:.2f} s" for m in METHODS)
        + " (baselines: every grid, parameter search included)"
    )
    whyte = methods["whyte"]["params"]
    lines.append(
        f"whyte: {whyte.get('clusters')} clusters, periods "
        f"{', '.join(f'{p:g} h' for p in whyte.get('periods_h', [])) or 'none'}"
    )
    lines.append(_choices_line(methods["hist"]["params"], "hist", "h"))
    lines.append(_choices_line(methods["fremen"]["params"], "fremen", "f"))
    top = _fremen_periods_line(methods["fremen"]["params"])
    if top:
        lines.append(top)
    return "\n".join(lines) + "\n"


def _choices_line(params: dict, name: str, key: str) -> str:
    chosen = ", ".join(f"{c['cell_m']:g}m/{c['bin_min']:g}min:{c[key]}" for c in params["by_grid"])
    return f"{name}: {key} chosen by {params['selection']}: {chosen}"


def _fremen_periods_line(params: dict) -> str:
    shares: dict[str, float] = {}
    for c in params["by_grid"]:
        for p, share in c.get("strongest_periods_h", {}).items():
            shares[p] = shares.get(p, 0.0) + share / len(params["by_grid"])
    if not shares:
        return ""
    top = sorted(shares.items(), key=lambda kv: -kv[1])[:3]
    return "fremen: strongest per-cell period (share of detections): " + ", ".join(
        f"{p} h {s:.0%}" for p, s in top
    )


def _size(n: int) -> str:
    if n < 1024:
        return f"{n} B"
    if n < 1024**2:
        return f"{n / 1024:.1f} KiB"
    return f"{n / 1024**2:.1f} MiB"
