"""Samples: the detections of the training or test files with their domain, and their expansion."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np

from whyte.formats.files import TextData
from whyte.store.expansion import expand
from whyte.trainer.domain import Domain, merge_spans
from whyte.trainer.evaluation.local_days import daily_watch, whole_days
from whyte.trainer.evaluation.options import EvalOptions, EvaluationError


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
            spans.append(whole_days(data.t, options.tz))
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


@dataclass
class Points:
    """Expanded detections and the spans they were counted over."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    w: np.ndarray
    spans: list[tuple[float, float]]


def expanded(sample: Sample, disc_m: float) -> Points:
    spans = [tuple(s) for s in sample.domain.counted]
    if disc_m > 0:
        t, x, y, w = expand(sample.t, sample.x, sample.y, sample.w, diameter_m=disc_m)
        return Points(t, x, y, w, spans)
    return Points(sample.t, sample.x, sample.y, sample.w, spans)
