"""Reader of whitespace-separated detection files (the Lincoln data set's format).

One detection per line, ``t x y [more columns]``: t in Unix seconds, x and y in
metres; further columns are ignored (unless ``weighted``: the 4th is then a
non-negative weight, e.g. an aggregated count). A file may start with a
3-line range header that declares its domain::

    t0 t1
    xmin xmax
    ymin ymax

Blank lines and lines starting with ``#`` are skipped. Every problem is a
``TextDataError`` naming the file and line.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["TextData", "TextDataError", "concat", "parse_lines", "read_text"]


class TextDataError(ValueError):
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

    def __len__(self) -> int:
        return int(self.t.size)


def read_text(path: str | Path, weighted: bool = False) -> TextData:
    """Read one file; raises TextDataError with the file name (and line) on any problem."""
    path = Path(path)
    try:
        with path.open("r", encoding="utf-8", errors="strict") as handle:
            return parse_lines(handle, str(path), weighted)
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
    for number, raw in enumerate(lines, start=1):
        text = raw.strip()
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
    )
    if header:
        _check_inside(data, numbers)
    return data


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
    return TextData(
        t[order],
        np.concatenate([p.x for p in parts])[order],
        np.concatenate([p.y for p in parts])[order],
        np.concatenate([p.w for p in parts])[order],
        span,
        box,
        name,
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
