"""Readers of detection files: ``read_detections(path)`` picks one by the file's suffix.

- text (any other suffix, the Lincoln data set's format; ``read_text``);
- ``.csv``: a header row naming ``t``, ``x``, ``y`` (and optionally ``w``;
  other columns such as ``robot`` are ignored), or no header and ``t,x,y``;
- ``.npy``: an n x 3 (or wider) float array of t, x, y;
- ``.json``: a day written by ``whyte-store export --json``;
- a ROS bag — a rosbag2 directory (holding ``metadata.yaml``), ``.db3``,
  ``.mcap`` or a ROS 1 ``.bag`` — read by ``whyte.ros.bags`` (needs the
  ``rosbags`` library, ``whyte[ros]``) with the options of ``bag``.

Every reader returns a ``TextData``; its ``coverage`` holds the spans the file
says were watched (``# coverage T0 T1`` comment lines in text and CSV, the
coverage of a JSON export, a bag topic's first to last message), or None when
the file does not say; a bag's ``origins`` also say where the rows came from
(bag, topic, frame).

The text format:

One detection per line, ``t x y [more columns]``: t in Unix seconds, x and y in
metres; further columns are ignored (unless ``weighted``: the 4th is then a
non-negative weight, e.g. an aggregated count). A file may start with a
3-line range header that declares its domain::

    t0 t1
    xmin xmax
    ymin ymax

Blank lines and lines starting with ``#`` are skipped, except ``# coverage T0
T1`` (a watched span, as ``whyte-store export`` writes them). Every problem
is a ``TextDataError`` naming the file and line.

Whatever the kind, what is read is hostile until checked: a file over
`MAX_FILE_BYTES` is refused before it is read (a bag is bounded by its row
count instead), and `read_detections` applies the one plausibility rule of
``formats/validation.py``: detections stamped before 2000-01-01 or beyond
``max_future_s`` ahead, or placed beyond `MAX_COORD_M`, are left out and
counted (``TextData.left_out``); watched spans are clipped to the same
times; a file left with nothing, or whose times span more than
`MAX_EXTENT_S`, is refused.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from whyte.core.errors import WhyteError
from whyte.core.local_days import LocalDays
from whyte.formats.validation import extent_problem, plausible_rows, plausible_window
from whyte.ros import bags
from whyte.ros.bags import Origin

__all__ = [
    "Origin",
    "TextData",
    "TextDataError",
    "concat",
    "daily_watch",
    "parse_lines",
    "read_detections",
    "read_text",
    "watched_spans",
]

COVERAGE_TAG = "# coverage"
MAX_FILE_BYTES = 256 * 1024 * 1024  # a text, CSV or .npy file: parsed well under 2 GB
MAX_JSON_BYTES = 64 * 1024 * 1024  # a JSON export: its parsed form is ~10x its size
DEFAULT_MAX_FUTURE_S = 3600.0  # ingest.max_future_s's default


class TextDataError(WhyteError, ValueError):
    """A detection file is missing, unreadable or malformed."""


@dataclass(frozen=True)
class TextData:
    """Detections of one or more files, as float arrays of equal length."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    w: np.ndarray
    span: tuple[float, float] | None = None  # header's [t0, t1], seconds
    bounds: tuple[float, float, float, float] | None = None  # header's xmin, xmax, ymin, ymax
    name: str = "<data>"
    coverage: np.ndarray | None = None  # (n, 2) watched [t0, t1) spans the file declares
    origins: tuple[Origin, ...] = ()  # bags: bag, topic and frame of the rows
    tz: str | None = None  # the site's zone, where the file records it (a store export)
    left_out: int = 0  # detections not plausible (validation.plausible_rows): not here

    def __len__(self) -> int:
        return int(self.t.size)

    def clipped(self, bounds: tuple[float, float, float, float]) -> TextData:
        """The detections inside `bounds` (xmin, xmax, ymin, ymax), which become the area:
        days seen by different fields of view are compared on their common extent."""
        x0, x1, y0, y1 = (float(v) for v in bounds)
        keep = (self.x >= x0) & (self.x <= x1) & (self.y >= y0) & (self.y <= y1)
        t, x, y, w = self.t[keep], self.x[keep], self.y[keep], self.w[keep]
        return replace(self, t=t, x=x, y=y, w=w, bounds=(x0, x1, y0, y1))


def read_detections(
    path: str | Path,
    weighted: bool = False,
    bag: Any = None,
    now: float | None = None,
    max_future_s: float = DEFAULT_MAX_FUTURE_S,
    retimed: bool = False,
) -> TextData:
    """Read one detection file or ROS bag of any supported kind; TextDataError if unusable.

    `bag` is a ``whyte.ros.bags.BagOptions`` (topic, --msg-def files, time
    source, frame, transform), used when `path` is a bag; None = its defaults.
    Implausible detections are left out and counted (see the module docstring);
    `now` (default: the clock) and `max_future_s` set how far ahead is too far.
    `retimed`: the caller moves the times (a replay), so they are taken as
    they are; the rule then applies to what it makes of them (ingest's).
    """
    window = plausible_window(time.time() if now is None else now, max_future_s)
    if bags.is_bag(path):
        options = bag if bag is not None else bags.BagOptions()
        if retimed:
            return _read_bag(path, options)
        return plausible(_read_bag(path, replace(options, window=window)), window)
    path = Path(path)
    suffix = path.suffix.lower()
    _check_size(path, MAX_JSON_BYTES if suffix == ".json" else MAX_FILE_BYTES)
    if suffix == ".npy":
        data = _read_npy(path)
    elif suffix == ".csv":
        data = _read_csv(path, weighted)
    elif suffix == ".json":
        data = _read_json(path, weighted)
    else:
        data = read_text(path, weighted)
    return data if retimed else plausible(data, window)


def _check_size(path: Path, limit: int) -> None:
    """Refuse a file over `limit` bytes before reading it (a sparse file is as big as it says)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise TextDataError(f"{path}: no such file") from None
    except OSError as exc:
        raise TextDataError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if size > limit:
        raise TextDataError(
            f"{path}: {size} bytes, over the {limit} a detection file may have; split it"
        )


def plausible(data: TextData, window: tuple[float, float]) -> TextData:
    """`data` without its implausible detections (counted in `left_out`), its watched spans
    clipped to `window`; TextDataError if nothing is left or it spans too many days."""
    keep = plausible_rows(data.t, data.x, data.y, window)
    dropped = int(keep.size - np.count_nonzero(keep))
    if dropped and not keep.any():
        raise TextDataError(
            f"{data.name}: none of its {dropped} detections is plausible (times from "
            "2000-01-01 to ingest.max_future_s ahead, places within 100 km of the origin)"
        )
    coverage = None if data.coverage is None else _clipped(data.coverage, window)
    span = None if data.span is None else _clipped(np.array([data.span]), window)
    kept = replace(
        data,
        t=data.t[keep],
        x=data.x[keep],
        y=data.y[keep],
        w=data.w[keep],
        span=tuple(span[0]) if span is not None and span.size else None,
        coverage=coverage,
        left_out=data.left_out + dropped,
    )
    times = [kept.t] + [s.ravel() for s in (coverage, span) if s is not None]
    joined = np.concatenate(times)
    problem = extent_problem(float(joined.min()), float(joined.max())) if joined.size else None
    if problem:
        raise TextDataError(f"{data.name}: {problem}; refused")
    return kept


def _clipped(spans: np.ndarray, window: tuple[float, float]) -> np.ndarray:
    """Watched spans cut to `window`; those wholly outside dropped."""
    spans = np.asarray(spans, dtype=float).reshape(-1, 2)
    meets = (spans[:, 1] >= window[0]) & (spans[:, 0] <= window[1])
    return np.clip(spans[meets], *window)


def _read_bag(path: str | Path, options: Any) -> TextData:
    try:
        got = bags.read_bag(path, options)
    except bags.BagError as exc:
        raise TextDataError(str(exc)) from None
    return TextData(
        got.t,
        got.x,
        got.y,
        np.ones(got.t.size),
        name=got.name,
        coverage=np.array([got.span], dtype=float),
        origins=got.origins,
        left_out=got.left_out,
    )


def watched_spans(data: TextData, tz: str) -> np.ndarray:
    """What a file says was watched: its coverage, else its range header, else each local
    day's first to last detection (the robot's watch, as far as the data shows)."""
    if data.coverage is not None and data.coverage.size:
        return np.asarray(data.coverage, dtype=float).reshape(-1, 2)
    if data.span is not None:
        return np.array([data.span], dtype=float)
    return daily_watch(data.t, tz)


def daily_watch(t: np.ndarray, tz: str) -> np.ndarray:
    """Each local day's first to last detection: the robot's watch when a file does not say."""
    if t.size == 0:
        return np.empty((0, 2))
    local = LocalDays(tz, TextDataError)
    ts = np.sort(np.asarray(t, dtype=float))
    first, last = local.day_of(float(ts[0])), local.day_of(float(ts[-1]))
    starts = np.array([local.start(day) for day in local.days(first, last)])
    cuts = np.flatnonzero(np.diff(np.searchsorted(starts, ts, side="right"))) + 1
    starts, ends = np.r_[0, cuts], np.r_[cuts, ts.size] - 1
    return np.column_stack([ts[starts], ts[ends]])


def read_text(path: str | Path, weighted: bool = False) -> TextData:
    """Read one file; raises TextDataError with the file name (and line) on any problem."""
    path = Path(path)
    with _read_errors(path), path.open("r", encoding="utf-8", errors="strict") as handle:
        return parse_lines(handle, str(path), weighted)


@contextmanager
def _read_errors(path: Path) -> Iterator[None]:
    """One line naming the file for whatever stops it being read as text."""
    try:
        yield
    except FileNotFoundError:
        raise TextDataError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise TextDataError(f"{path}: is a directory, expected a text file") from None
    except UnicodeDecodeError:
        raise TextDataError(f"{path}: not a text file (invalid UTF-8)") from None
    except OSError as exc:
        raise TextDataError(f"{path}: cannot read: {exc.strerror or exc}") from None


def parse_lines(lines: Iterable[str], name: str = "<data>", weighted: bool = False) -> TextData:
    """Parse detection lines (pure: no I/O); see the module docstring for the format."""
    need = 4 if weighted else 3
    header: list[tuple[float, float]] = []
    rows: list[tuple[float, ...]] = []
    numbers: list[int] = []
    coverage: list[tuple[float, float]] = []
    for number, raw in enumerate(lines, start=1):
        text = raw.strip()
        if text.startswith(COVERAGE_TAG):
            coverage.append(_coverage_line(text, name, number))
            continue
        if not text or text.startswith("#"):
            continue
        fields = text.split()
        if not rows and len(header) < 3 and (header or len(fields) == 2):
            header.append(_header_line(fields, name, number, len(header)))
            continue
        rows.append(_data_line(fields, name, number, need))
        numbers.append(number)
    if header and len(header) < 3:
        raise TextDataError(
            f"{name}: range header has {len(header)} of its 3 lines "
            f"('t0 t1', 'xmin xmax', 'ymin ymax')"
        )
    values = np.array(rows, dtype=float).reshape(-1, need)
    w = values[:, 3] if weighted else np.ones(len(values))
    data = TextData(
        values[:, 0].copy(),
        values[:, 1].copy(),
        values[:, 2].copy(),
        w.copy(),
        header[0] if header else None,
        (*header[1], *header[2]) if header else None,
        name,
        np.array(coverage, dtype=float).reshape(-1, 2) if coverage else None,
    )
    if header:
        _check_inside(data, numbers)
    return data


def _coverage_line(text: str, name: str, number: int) -> tuple[float, float]:
    fields = text[len(COVERAGE_TAG) :].replace(",", " ").split()
    if len(fields) != 2:
        raise TextDataError(f"{name}:{number}: a coverage line must be '# coverage T0 T1'")
    lo, hi = (_number(f, name, number) for f in fields)
    if hi < lo:
        raise TextDataError(f"{name}:{number}: coverage span ends before it starts")
    return lo, hi


def _read_npy(path: Path) -> TextData:
    try:
        rows = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise TextDataError(f"{path}: no such file") from None
    except (OSError, ValueError) as exc:
        raise TextDataError(f"{path}: not a readable .npy array: {exc}") from None
    if rows.ndim != 2 or rows.shape[1] < 3 or not np.issubdtype(rows.dtype, np.number):
        raise TextDataError(f"{path}: expected an n x 3 numeric array (t, x, y), got {rows.shape}")
    rows = np.asarray(rows[:, :3], dtype=np.float64)
    if not np.all(np.isfinite(rows)):
        raise TextDataError(f"{path}: values must be finite")
    rows = rows[np.argsort(rows[:, 0], kind="stable")]
    return TextData(
        rows[:, 0].copy(), rows[:, 1].copy(), rows[:, 2].copy(), np.ones(len(rows)), name=str(path)
    )


def _read_csv(path: Path, weighted: bool) -> TextData:
    with _read_errors(path), path.open("r", encoding="utf-8", errors="strict", newline="") as f:
        lines = f.read().splitlines()
    coverage, body = [], []
    for number, line in enumerate(lines, start=1):
        text = line.strip()
        if text.startswith(COVERAGE_TAG):
            coverage.append(_coverage_line(text, str(path), number))
        elif text and not text.startswith("#"):
            body.append((number, line))
    rows = list(csv.reader(line for _, line in body))
    columns = {"t": 0, "x": 1, "y": 2, "w": 3}
    if rows and not _numeric(rows[0][0]):  # a header row names the columns
        names = [c.strip().lower() for c in rows[0]]
        missing = [c for c in ("t", "x", "y") if c not in names]
        if missing:
            raise TextDataError(f"{path}:{body[0][0]}: CSV header lacks {', '.join(missing)}")
        columns = {c: names.index(c) for c in ("t", "x", "y", "w") if c in names}
        rows, body = rows[1:], body[1:]
    if weighted and "w" not in columns:
        raise TextDataError(f"{path}: weighted data needs a 'w' column")
    wanted = [columns[c] for c in ("t", "x", "y", "w") if c in columns and (c != "w" or weighted)]
    values = [
        tuple(_number(_cell(row, i, path, number), str(path), number) for i in wanted)
        for (number, _), row in zip(body, rows, strict=True)
    ]
    table = np.array(values, dtype=float).reshape(-1, len(wanted))
    if weighted and np.any(table[:, 3] < 0):
        raise TextDataError(f"{path}: weights must be >= 0")
    order = np.argsort(table[:, 0], kind="stable")
    table = table[order]
    w = table[:, 3] if weighted else np.ones(len(table))
    return TextData(
        table[:, 0].copy(),
        table[:, 1].copy(),
        table[:, 2].copy(),
        w.copy(),
        name=str(path),
        coverage=np.array(coverage, dtype=float).reshape(-1, 2) if coverage else None,
    )


def _numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _cell(row: list[str], index: int, path: Path, number: int) -> str:
    if index >= len(row):
        raise TextDataError(f"{path}:{number}: expected at least {index + 1} columns")
    return row[index]


def _read_json(path: Path, weighted: bool) -> TextData:
    """A day of ``whyte-store export --json``: raw columns, coverage, the day's domain."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TextDataError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise TextDataError(f"{path}: not a readable JSON export: {exc}") from None
    except RecursionError:
        raise TextDataError(f"{path}: not a readable JSON export: nested too deeply") from None
    try:
        source = doc["expanded"] if weighted else doc
        cols = [np.asarray(source[c], dtype=float).ravel() for c in ("t", "x", "y")]
        w = np.asarray(source["w"], dtype=float).ravel() if weighted else np.ones(cols[0].size)
        cover = doc.get("coverage") or {}
        spans = np.column_stack(
            [np.asarray(cover.get("t0", []), float), np.asarray(cover.get("t1", []), float)]
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise TextDataError(f"{path}: not a whyte-store JSON export: {exc}") from None
    if len({c.size for c in (*cols, w)}) != 1:
        raise TextDataError(f"{path}: columns t, x, y have different lengths")
    if not all(np.all(np.isfinite(c)) for c in (*cols, w, spans)):
        raise TextDataError(f"{path}: values must be finite")
    tz = doc.get("tz")
    if tz is not None and not (isinstance(tz, str) and tz):
        raise TextDataError(f"{path}: tz must be a zone name, got {tz!r}")
    order = np.argsort(cols[0], kind="stable")
    data = TextData(*(c[order] for c in cols), w[order], name=str(path), tz=tz)
    return replace(data, coverage=spans) if spans.size else data


def concat(parts: list[TextData], name: str) -> TextData:
    """Join files: arrays concatenated and sorted by time; header domains united."""
    if not parts:
        raise TextDataError(f"{name}: no files given")
    t = np.concatenate([p.t for p in parts])
    order = np.argsort(t, kind="stable")
    spans = [p.span for p in parts if p.span is not None]
    bounds = [p.bounds for p in parts if p.bounds is not None]
    span = (min(s[0] for s in spans), max(s[1] for s in spans)) if spans else None
    box = (
        (
            min(b[0] for b in bounds),
            max(b[1] for b in bounds),
            min(b[2] for b in bounds),
            max(b[3] for b in bounds),
        )
        if bounds
        else None
    )
    covered = [p.coverage for p in parts if p.coverage is not None]
    return TextData(
        t[order],
        np.concatenate([p.x for p in parts])[order],
        np.concatenate([p.y for p in parts])[order],
        np.concatenate([p.w for p in parts])[order],
        span,
        box,
        name,
        np.concatenate(covered) if covered else None,
        tuple(o for p in parts for o in p.origins),
        sum(p.left_out for p in parts),
    )


_HEADER_NAMES = ("'t0 t1'", "'xmin xmax'", "'ymin ymax'")


def _header_line(fields: list[str], name: str, number: int, index: int) -> tuple[float, float]:
    what = _HEADER_NAMES[index]
    if len(fields) != 2:
        raise TextDataError(
            f"{name}:{number}: range header line {index + 1} must be {what}, "
            f"got {len(fields)} fields"
        )
    lo, hi = (_number(f, name, number) for f in fields)
    if not lo < hi:
        raise TextDataError(
            f"{name}:{number}: range header {what} needs min < max, got {fields[0]} {fields[1]}"
        )
    return lo, hi


def _data_line(fields: list[str], name: str, number: int, need: int) -> tuple[float, ...]:
    if len(fields) < need:
        cols = "t x y weight" if need == 4 else "t x y"
        raise TextDataError(
            f"{name}:{number}: expected at least {need} columns ({cols}), got {len(fields)}"
        )
    values = tuple(_number(f, name, number) for f in fields[:need])
    if need == 4 and values[3] < 0:
        raise TextDataError(f"{name}:{number}: weight must be >= 0, got {fields[3]}")
    return values


def _number(field: str, name: str, number: int) -> float:
    try:
        value = float(field)
    except ValueError:
        raise TextDataError(f"{name}:{number}: not a number: {field!r}") from None
    if not math.isfinite(value):
        raise TextDataError(f"{name}:{number}: value must be finite, got {field!r}")
    return value


def _check_inside(data: TextData, numbers: list[int]) -> None:
    """Detections must lie inside the domain their header declares."""
    t0, t1 = data.span  # type: ignore[misc]
    x0, x1, y0, y1 = data.bounds  # type: ignore[misc]
    outside = (
        (data.t < t0)
        | (data.t > t1)
        | (data.x < x0)
        | (data.x > x1)
        | (data.y < y0)
        | (data.y > y1)
    )
    if outside.any():
        k = int(np.argmax(outside))
        raise TextDataError(
            f"{data.name}:{numbers[k]}: detection (t={data.t[k]:.3f}, "
            f"x={data.x[k]:.3f}, y={data.y[k]:.3f}) lies outside the range "
            f"header's domain"
        )
