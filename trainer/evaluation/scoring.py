"""Fitting every method on the training sample and scoring it on the test sample's grids."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from whyte.core.local_days import LocalDays, WallClock
from whyte.trainer.baselines import FreMEn, Hist, Mean, cell_series
from whyte.trainer.evaluation.baseline_params import (
    Folds,
    fold_series,
    folds_of,
    select_parameter,
)
from whyte.trainer.evaluation.options import (
    DAY_S,
    METHODS,
    SCORINGS,
    TABLE_CELLS_M,
    EvalOptions,
    EvaluationError,
    Progress,
    check_options,
)
from whyte.trainer.evaluation.samples import Points, Sample, check_samples, expanded

WEEK_S = 7 * DAY_S
WORST = 5  # cells and time bins whose share of the squared error is reported


def evaluate(
    train: Sample,
    test: Sample,
    options: EvalOptions | None = None,
    progress: Progress | None = None,
    whyte_fit=None,
    keep: dict | None = None,
) -> dict:
    """Fit every method on `train` only; score each on `test`'s grids.

    ``whyte_fit(sample, options, progress) -> (model, info)`` replaces the
    whyte fit (tests use it); by default ``trainer.fit.fit`` is used.
    ``keep``, if given, receives the fitted whyte model (``"model"``) and the
    per-time-bin totals of every method and grid (``"series"``: rows for
    the CSV and the plots of ``--out``).
    """
    say = progress or (lambda _msg: None)
    options = options or EvalOptions()
    check_options(options)
    check_samples(train, test)
    methods = {name: {"fit_s": 0.0, "model_bytes": {}, "params": {}} for name in METHODS}
    whyte_model, whyte_info = _fit_whyte(train, options, say, whyte_fit, methods)
    points = expanded(train, options.disc_m)
    test_points = expanded(test, options.disc_m)
    folds = folds_of(train)
    say(
        f"baselines: parameters by {folds.method} validation, {len(folds)} fold(s)"
        if folds.days
        else f"baselines: {folds.record()['note']}"
    )
    trained = TrainedTimes(train.domain.counted, options.tz)
    run = _Run(train, test, points, test_points, folds, whyte_model, options, trained, methods)
    grids: list[dict] = []
    total = len(options.cells_m) * len(options.bins_min)
    started = time.perf_counter()
    for cell_m in options.cells_m:
        for bin_min in options.bins_min:
            say(
                f"grid {len(grids) // len(SCORINGS) + 1}/{total}: {cell_m:g} m x {bin_min:g} min"
                + _eta(started, len(grids) // len(SCORINGS), total)
            )
            grids.extend(_score_grid(run, cell_m, bin_min * 60.0))
    _finish_methods(methods, run.chosen, train, whyte_info, folds)
    if keep is not None:
        keep.update(model=whyte_model, series=run.bin_rows)
    return {"methods": methods, "grids": grids, "trained_cycle_h": trained.cycle_s / 3600.0}


def _eta(started: float, done: int, total: int) -> str:
    """', ETA 40 s' from the mean time per grid so far (nothing before the first)."""
    if done <= 0:
        return ""
    left = (time.perf_counter() - started) / done * (total - done)
    return f", ETA {left:.0f} s"


class TrainedTimes:
    """Times of the day (or of the week) the training observed: what `trained` scores.

    The cycle is the week when the training spans a week or more, else the
    day (shorter training cannot observe a time of the week twice, and
    asking a model trained on Wednesday and Friday about Thursday 10:00 is
    asking about 10:00). Resolution one minute, in the local zone.
    """

    def __init__(self, spans: np.ndarray, tz: str) -> None:
        spans = np.asarray(spans, float).reshape(-1, 2)
        length = float(spans[-1, 1] - spans[0, 0]) if spans.size else 0.0
        self.cycle_s = WEEK_S if length >= WEEK_S else DAY_S
        self.tz = tz
        self.seen = np.zeros(int(self.cycle_s // 60), bool)
        for a, b in spans:
            minutes = np.arange(a, b, 60.0)
            self.seen[self._slot(minutes)] = True

    def _slot(self, t: np.ndarray) -> np.ndarray:
        local = WallClock(self.tz).local(t)
        return (np.floor(np.mod(local, self.cycle_s) / 60.0)).astype(np.int64) % self.seen.size

    def contains(self, t: np.ndarray) -> np.ndarray:
        return self.seen[self._slot(np.asarray(t, float))]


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

    kwargs: dict = {
        "disc_diameter_m": options.disc_m,
        "select": options.select,
        "seed": options.seed,
    }
    if options.periods_s is not None:
        kwargs["periods_s"] = tuple(options.periods_s)
    if options.clusters is not None:  # None keeps FitOptions' default
        kwargs["clusters"] = None if options.clusters == "auto" else options.clusters
        # clusters given by the user are kept; "auto" is the older held-out choice
        kwargs["select_stages"] = ("periods", "floor", "poisson")
        kwargs["select"] = options.select and options.clusters != "auto"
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
        "periods_h": [round(float(p) / 3600.0, 3) for p in model.periods_],
        "bytes": len(dumps(model, 0)),
    }
    if "selection" in model.metadata:
        info["selection"] = model.metadata["selection"]
    return model, info


@dataclass
class _Run:
    """What every grid of one evaluation shares, and what the grids add up."""

    train: Sample
    test: Sample
    points: Points
    test_points: Points
    folds: Any
    whyte_model: Any
    options: EvalOptions
    trained: TrainedTimes
    methods: dict
    chosen: dict = field(default_factory=lambda: {"hist": [], "fremen": []})
    bin_rows: list = field(default_factory=list)


def _score_grid(run: _Run, cell_m: float, bin_s: float) -> list[dict]:
    """Select h and f on the folds, fit on all training data, score on the test grids."""
    points, folds, train, options = run.points, run.folds, run.train, run.options
    methods, chosen = run.methods, run.chosen
    start = time.perf_counter()
    series = cell_series(points.t, points.x, points.y, points.w, points.spans, cell_m, bin_s)
    mean = Mean(cell_m, bin_s, options.tz).fit_series(series, train.domain.bounds)
    methods["mean"]["fit_s"] += time.perf_counter() - start
    start = time.perf_counter()
    per_fold = fold_series(series, folds)
    shared_s = time.perf_counter() - start  # the fold histograms serve both searches
    start = time.perf_counter()
    h, hist_cv = select_parameter(per_fold, cell_m, bin_s, options, "hist")
    hist = Hist(h, cell_m, bin_s, options.tz).fit_series(series, train.domain.bounds)
    methods["hist"]["fit_s"] += time.perf_counter() - start + shared_s / 2
    start = time.perf_counter()
    f, fremen_cv = select_parameter(per_fold, cell_m, bin_s, options, "fremen")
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
    models = {"whyte": run.whyte_model, "mean": mean, "hist": hist, "fremen": fremen}
    return _grid_scores(
        cell_m,
        bin_s,
        models,
        run.test,
        run.test_points,
        {"hist": {"h": h}, "fremen": {"f": f}},
        run.trained,
        run.bin_rows,
        options.tz,
    )


def _grid_scores(
    cell_m, bin_s, models, test: Sample, test_points: Points, params, trained, bin_rows, tz: str
) -> list[dict]:
    x_edges, y_edges = (
        lattice(lo, hi, cell_m)
        for lo, hi in (
            (test.domain.bounds[0], test.domain.bounds[1]),
            (test.domain.bounds[2], test.domain.bounds[3]),
        )
    )
    errors = {s: GridErrors(list(models), trained.tz) for s in SCORINGS}
    for t0, t1 in test.spans:
        t_edges = time_edges(t0, t1, bin_s, tz)
        counts = _histogram(test_points, x_edges, y_edges, t_edges)
        watched, in_trained = scored_shares(t_edges, test.watched, trained)
        weights = {"domain": np.ones(watched.size), "watched": watched, "trained": in_trained}
        totals = {"observed": counts.sum(axis=(1, 2))}
        for name, model in models.items():
            predicted = model.grid_counts(x_edges, y_edges, t_edges)
            totals[name] = predicted.sum(axis=(1, 2))
            for s, weight in weights.items():
                # a bin watched in part: its watched part against the observed counts,
                # weighing that share of a bin; `domain` scores whole bins (the paper's)
                scale = 1.0 if s == "domain" else watched[:, None, None]
                errors[s].add(name, t_edges, weight, (predicted * scale - counts) ** 2)
        for k in range(t_edges.size - 1):
            bin_rows.append(
                {
                    "cell_m": float(cell_m),
                    "bin_min": bin_s / 60.0,
                    "t0": float(t_edges[k]),
                    "t1": float(t_edges[k + 1]),
                    "watched": float(watched[k]),
                    "trained": float(in_trained[k]),
                    **{name: float(v[k]) for name, v in totals.items()},
                }
            )
    return [
        {
            "cell_m": float(cell_m),
            "bin_min": bin_s / 60.0,
            "scoring": s,
            **errors[s].summary(),
            "params": params,
        }
        for s in SCORINGS
    ]


def scored_shares(t_edges: np.ndarray, watched: np.ndarray, trained) -> tuple:
    """Per bin, the share of its minutes watched, and watched at a time the training saw."""
    shares_w, shares_t = np.zeros(t_edges.size - 1), np.zeros(t_edges.size - 1)
    for k in range(t_edges.size - 1):
        minutes = np.arange(t_edges[k] + 30.0, t_edges[k + 1], 60.0)
        if minutes.size == 0:  # a bin shorter than a minute: its middle
            minutes = np.array([0.5 * (t_edges[k] + t_edges[k + 1])])
        seen = in_any(minutes, watched)
        shares_w[k] = seen.mean()
        shares_t[k] = (seen & trained.contains(minutes)).mean()
    return shares_w, shares_t


class GridErrors:
    """One scoring's squared errors on one grid: per method in total, per cell, per time
    bin and per local test day (the bootstrap's unit), each box weighted by its share of
    scored time (pro rata)."""

    def __init__(self, methods: list[str], tz: str) -> None:
        self.methods = methods
        self.days = LocalDays(tz)
        self.boxes: dict = {}  # local day -> scored boxes (weighted)
        self.sq: dict = {m: {} for m in methods}  # method -> local day -> squared error
        self.cells: dict = {m: 0.0 for m in methods}  # method -> (nx, ny) squared error
        self.bins: dict = {m: [] for m in methods}  # method -> squared error per time bin

    def add(self, name: str, t_edges, weight: np.ndarray, sq: np.ndarray) -> None:
        weighted = sq * weight[:, None, None]
        per_bin = weighted.sum(axis=(1, 2))
        self.cells[name] = self.cells[name] + weighted.sum(axis=0)
        self.bins[name].extend(per_bin[weight > 0].tolist())
        first = name == self.methods[0]
        for k, day in enumerate(self._days(t_edges)):
            self.sq[name][day] = self.sq[name].get(day, 0.0) + float(per_bin[k])
            if first:
                self.boxes[day] = self.boxes.get(day, 0.0) + float(weight[k] * sq[k].size)

    def _days(self, t_edges) -> list[str]:
        middles = 0.5 * (t_edges[:-1] + t_edges[1:])
        return [self.days.day_of(float(t)).isoformat() for t in middles]

    def summary(self) -> dict:
        """RMSD and ratio per method, the share of the squared error in the worst cells and
        bins, the day-level bootstrap interval of the ratio, and the per-day sums."""
        days = sorted(d for d, b in self.boxes.items() if b > 0)
        boxes = np.array([self.boxes[d] for d in days])
        sq = {m: np.array([self.sq[m][d] for d in days]) for m in self.methods}
        total = max(float(boxes.sum()), 1.0)
        rmsd = {m: float(np.sqrt(sq[m].sum() / total)) for m in self.methods}
        return {
            "rmsd": rmsd,
            "ratio": ratios(rmsd),
            "boxes": round(float(boxes.sum())),
            "worst_share": {m: self._worst_share(m) for m in self.methods},
            "ratio_interval": bootstrap_ratio(sq, boxes),
            "per_day": {"days": days, "boxes": boxes.tolist(),
                        "sq": {m: v.tolist() for m, v in sq.items()}},
        }  # fmt: skip

    def _worst_share(self, name: str) -> dict:
        """Share of the squared error held by the WORST cells and the WORST time bins."""
        cells = np.sort(np.ravel(self.cells[name]))[::-1]
        bins = np.sort(np.asarray(self.bins[name]))[::-1]
        total = float(cells.sum())
        if total <= 0:
            return {"cells": 0.0, "bins": 0.0}
        return {
            "cells": float(cells[:WORST].sum() / total),
            "bins": float(bins[:WORST].sum() / total),
        }


def ratios(rmsd: dict) -> dict:
    """1 - RMSD / RMSD_Mean per method (0 when Mean's error is 0)."""
    base = rmsd["mean"]
    return {name: (1.0 - r / base) if base > 0 else 0.0 for name, r in rmsd.items()}


def bootstrap_ratio(sq: dict, boxes: np.ndarray, draws: int = 2000) -> dict | None:
    """Each method's ratio over test days drawn with replacement: its 5th and 95th
    percentiles (a 90 % interval); None with one test day (no spread to draw from)."""
    if boxes.size < 2:
        return None
    rng = np.random.default_rng(0)
    picks = rng.integers(0, boxes.size, (draws, boxes.size))
    mean = np.sqrt(sq["mean"][picks].sum(axis=1) / boxes[picks].sum(axis=1))
    out = {}
    for name, values in sq.items():
        rmsd = np.sqrt(values[picks].sum(axis=1) / boxes[picks].sum(axis=1))
        ratio = np.where(mean > 0, 1.0 - rmsd / np.where(mean > 0, mean, 1.0), 0.0)
        out[name] = [float(np.percentile(ratio, 5)), float(np.percentile(ratio, 95))]
    return out


def lattice(lo: float, hi: float, cell_m: float) -> np.ndarray:
    """Edges on multiples of cell_m covering [lo, hi] (shared by every method)."""
    i0 = int(np.floor(lo / cell_m + 1e-9))
    i1 = max(int(np.ceil(hi / cell_m - 1e-9)), i0 + 1)
    return cell_m * np.arange(i0, i1 + 1)


def time_edges(t0: float, t1: float, bin_s: float, tz: str) -> np.ndarray:
    """Edges of the bins covering [t0, t1), on the grid of `bin_s` from the local midnight of
    the day holding t0, the last one clipped at the midnight after t1.

    The same bins whatever the source: a bag's span starts at its first
    message and ends at its last, a text file's runs midnight to midnight.
    """
    days = LocalDays(tz)
    origin = days.start(days.day_of(float(t0)))
    first = origin + bin_s * np.floor((t0 - origin) / bin_s + 1e-9)
    n = max(1, int(np.ceil((t1 - first) / bin_s - 1e-9)))
    edges = first + bin_s * np.arange(n + 1)
    edges[-1] = min(edges[-1], days.end(days.day_of(float(np.nextafter(t1, -np.inf)))))
    return edges


def in_any(t: np.ndarray, spans: np.ndarray) -> np.ndarray:
    inside = np.zeros(t.size, bool)
    for a, b in spans:
        inside |= (t >= a) & (t < b)
    return inside


def _histogram(points: Points, x_edges, y_edges, t_edges) -> np.ndarray:
    """Weighted counts per box (nt, nx, ny); points outside the grid are dropped."""
    nt, nx, ny = t_edges.size - 1, x_edges.size - 1, y_edges.size - 1
    it = np.searchsorted(t_edges, points.t, side="right") - 1
    ix = np.searchsorted(x_edges, points.x, side="right") - 1
    iy = np.searchsorted(y_edges, points.y, side="right") - 1
    ok = (it >= 0) & (it < nt) & (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    flat = (it[ok] * nx + ix[ok]) * ny + iy[ok]
    return np.bincount(flat, weights=points.w[ok], minlength=nt * nx * ny).reshape(nt, nx, ny)


def _finish_methods(methods, chosen, train: Sample, whyte_info: dict, folds: Folds) -> None:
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
        "selection": folds.method,
        "validation": folds.record(),
        "h_for_size": hist_h,
        "by_grid": [_public(c, "h") for c in chosen["hist"]],
    }
    methods["fremen"]["params"] = {
        "selection": folds.method,
        "validation": folds.record(),
        "f_for_size": fremen_f,
        "by_grid": [_public(c, "f") for c in chosen["fremen"]],
    }


def _public(choice: dict, key: str) -> dict:
    out = {
        "cell_m": choice["cell_m"],
        "bin_min": choice["bin_min"],
        key: choice[key],
        "held_out": choice["cv"],
    }
    if "periods_h" in choice:
        top = list(choice["periods_h"].items())[:3]
        out["strongest_periods_h"] = {f"{p:g}": round(share, 3) for p, share in top}
    return out


def _cells(train: Sample, cell_m: float) -> int:
    """Cells of a dense grid at cell_m over the training area (Table I counts them all)."""
    x0, x1, y0, y1 = train.domain.bounds
    return (lattice(x0, x1, cell_m).size - 1) * (lattice(y0, y1, cell_m).size - 1)
