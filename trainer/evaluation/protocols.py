"""Protocols over days: leave one day out (`lodo`) and `forward`, and their summary.

Each file given with ``--days`` is one day. `lodo` holds each day out in
turn and trains on the others; a test day that comes before the last
training day is moved on by whole weeks (same weekday, same time of day) so
that it follows the training, as a model is always asked about the future.
`forward` trains on the days before each day and tests on that day (from
the second day on). `shift_s` (``--shift D``, lodo only) then moves the test
day's times by D, as after a timetable change: the crowd that came at 16:00
comes at 17:00 (D = 1 h). The summary gives, per scoring, grid and method,
the median and the worst ratio across rotations, and the ratio over all
rotations' test days with its day-level bootstrap interval.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np

from whyte.formats.files import TextData
from whyte.trainer.evaluation.options import METHODS, SCORINGS, EvalOptions, EvaluationError
from whyte.trainer.evaluation.scoring import bootstrap_ratio, ratios

PROTOCOLS = ("lodo", "forward")
DAY_S = 86_400.0
WEEK_S = 7 * DAY_S


@dataclass(frozen=True)
class Rotation:
    train: list[TextData]
    test: TextData
    label: str  # the test day, and its shift if moved


def rotations(
    days: Sequence[TextData], protocol: str, tz: str = "UTC", shift_s: float = 0.0
) -> list[Rotation]:
    """The (training days, test day) pairs of a protocol, days in time order; lodo's test
    days' times moved by `shift_s` (a timetable change)."""
    if protocol not in PROTOCOLS:
        raise EvaluationError(
            f"--protocol: expected one of {', '.join(PROTOCOLS)}, got {protocol!r}"
        )
    if len(days) < 2:
        raise EvaluationError(f"--protocol {protocol}: needs at least two --days files")
    if shift_s and protocol != "lodo":
        raise EvaluationError("--shift: only the lodo protocol moves its test days")
    if not (np.isfinite(shift_s) and abs(shift_s) < DAY_S / 2):
        raise EvaluationError(f"--shift: expected less than 12 h either way, got {shift_s:g} s")
    days = sorted(days, key=_start)
    if protocol == "forward":
        return [
            Rotation(list(days[:i]), days[i], _label(days[i], 0, tz)) for i in range(1, len(days))
        ]
    out = []
    for i, test in enumerate(days):
        train = [d for j, d in enumerate(days) if j != i]
        end = max(_end(d) for d in train)
        weeks = max(0, int(np.ceil((end - _start(test) - min(shift_s, 0.0)) / WEEK_S)))
        label = _label(test, weeks, tz) + (f" shifted {shift_s / 3600:+g} h" if shift_s else "")
        out.append(Rotation(train, shifted(test, weeks * WEEK_S + shift_s), label))
    return out


def shifted(data: TextData, shift_s: float) -> TextData:
    """The same detections `shift_s` later (the range header and the coverage too)."""
    if shift_s == 0:
        return data
    span = None if data.span is None else (data.span[0] + shift_s, data.span[1] + shift_s)
    coverage = None if data.coverage is None else np.asarray(data.coverage) + shift_s
    return replace(data, t=data.t + shift_s, span=span, coverage=coverage)


def summarise(protocol: str, results: list[tuple[str, dict]]) -> dict:
    """Median and worst ratio per scoring, grid and method; per rotation, wins and losses."""
    keyed: dict[tuple, list[dict]] = {}
    for _, result in results:
        for g in result["grids"]:
            keyed.setdefault((g["scoring"], g["cell_m"], g["bin_min"]), []).append(g)
    grids = []
    for (scoring, cell_m, bin_min), rows in keyed.items():
        ratios = {m: [r["ratio"][m] for r in rows] for m in METHODS}
        grids.append(
            {
                "scoring": scoring,
                "cell_m": cell_m,
                "bin_min": bin_min,
                "median": {m: float(np.median(v)) for m, v in ratios.items()},
                "worst": {m: float(np.min(v)) for m, v in ratios.items()},
                **pooled_days(rows),
            }
        )
    per_rotation = []
    for label, result in results:
        counts: dict[str, dict[str, int]] = {
            "grids": {},
            "above_both": {},
            "above_both_by_5": {},  # the paper's claim: 5 points above both baselines
            "below_mean": {},
        }
        for s in SCORINGS:
            rows = [g for g in result["grids"] if g["scoring"] == s]
            lead = [
                g["ratio"]["whyte"] - max(g["ratio"]["hist"], g["ratio"]["fremen"]) for g in rows
            ]
            counts["grids"][s] = len(rows)
            counts["above_both"][s] = sum(d > 0 for d in lead)
            counts["above_both_by_5"][s] = sum(d >= 0.05 for d in lead)
            counts["below_mean"][s] = sum(g["ratio"]["whyte"] < 0 for g in rows)
        per_rotation.append({"test": label, **counts})
    return {
        "protocol": protocol,
        "rotations": len(results),
        "grids": grids,
        "per_rotation": per_rotation,
    }


def pooled_days(rows: list[dict]) -> dict:
    """The ratio over every rotation's test days together, and its day-level bootstrap
    interval (each rotation's days scored by its own models)."""
    days = [r["per_day"] for r in rows if "per_day" in r]
    if not days:
        return {}
    boxes = np.concatenate([np.asarray(d["boxes"], float) for d in days])
    sq = {m: np.concatenate([np.asarray(d["sq"][m], float) for d in days]) for m in METHODS}
    total = max(float(boxes.sum()), 1.0)
    rmsd = {m: float(np.sqrt(v.sum() / total)) for m, v in sq.items()}
    return {"pooled": ratios(rmsd), "pooled_interval": bootstrap_ratio(sq, boxes)}


def run_protocol(
    days: Sequence[TextData],
    protocol: str,
    options: EvalOptions,
    run_one: Callable[[Rotation, str], dict],
    say: Callable[[str], None],
) -> dict:
    """Every rotation through `run_one(rotation, prefix)`, then the summary."""
    plan = rotations(days, protocol, options.tz, options.shift_s)
    results, started = [], time.perf_counter()
    for i, rot in enumerate(plan):
        eta = ""
        if i:
            eta = f", ETA {(time.perf_counter() - started) / i * (len(plan) - i):.0f} s"
        say(f"rotation {i + 1}/{len(plan)}: test {rot.label}{eta}")
        results.append((rot.label, run_one(rot, f"rotation {i + 1}/{len(plan)}: ")))
    return {
        "protocol": protocol,
        "rotations": [{"test": label, "result": r} for label, r in results],
        "summary": summarise(protocol, results),
    }


def _start(d: TextData) -> float:
    return float(d.span[0]) if d.span is not None else float(d.t.min())


def _end(d: TextData) -> float:
    return float(d.span[1]) if d.span is not None else float(d.t.max())


def _label(d: TextData, weeks: int, tz: str) -> str:
    day = datetime.fromtimestamp(_start(d), ZoneInfo(tz)).strftime("%Y-%m-%d")
    return f"{day} (+{7 * weeks} d)" if weeks else day
