"""One day read back from its shard into a `DayData` (formats/day.py): sorted columns."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from whyte.formats.day import CoverageSpans, DayData
from whyte.formats.wire import CoverageReport, DetectionBatch, WireError, decode
from whyte.store.errors import CorruptShard, StoreError
from whyte.store.framing import MAX_RECORD_BYTES
from whyte.store.shard_file import ShardFile

__all__ = ["read_day_file", "read_shard"]


def read_day_file(path: Path, expand_m: float | None) -> DayData:
    return read_shard(ShardFile(path), expand_m)


def read_shard(shard: ShardFile, expand_m: float | None) -> DayData:
    path = shard.path
    robots: dict[str, int] = {}
    columns: dict[str, list[np.ndarray]] = {"t": [], "x": [], "y": [], "c": [], "r": []}
    spans: list[tuple[int, float, float, tuple[float, ...]]] = []
    rejected = 0
    try:
        for _, _, record in shard.records():
            code = robots.setdefault(record["robot"], len(robots))
            if record["k"] == "r":
                rejected += 1
                continue
            msg = decode(record["w"], max_bytes=MAX_RECORD_BYTES)
            if isinstance(msg, DetectionBatch):
                _add_columns(columns, msg, code)
            elif isinstance(msg, CoverageReport):
                spans.append((code, msg.t0, msg.t1, msg.area))
    except WireError as exc:
        raise CorruptShard(f"{path}: bad wire bytes in a record: {exc.reason}") from None
    finally:
        shard.close()
    tz = str(shard.header.get("tz", "")) if shard.header else ""
    return _day_data(path.stem, columns, robots, spans, rejected, expand_m, tz)


def _add_columns(columns: dict[str, list[np.ndarray]], msg: DetectionBatch, code: int) -> None:
    n = len(msg)
    columns["t"].append(msg.t)
    columns["x"].append(msg.x)
    columns["y"].append(msg.y)
    columns["c"].append(msg.confidence if msg.confidence is not None else np.full(n, np.nan))
    columns["r"].append(np.full(n, code, dtype=np.int32))


def _day_data(
    day: str,
    columns: dict[str, list[np.ndarray]],
    robots: dict[str, int],
    spans: list[tuple[int, float, float, tuple[float, ...]]],
    rejected: int,
    expand_m: float | None,
    tz: str,
) -> DayData:
    empty = {
        "t": np.empty(0),
        "x": np.empty(0),
        "y": np.empty(0),
        "c": np.empty(0),
        "r": np.empty(0, np.int32),
    }
    arrays = {k: np.concatenate(v) if v else empty[k] for k, v in columns.items()}
    order = np.argsort(arrays["t"], kind="stable")
    arrays = {k: v[order] for k, v in arrays.items()}
    spans.sort(key=lambda s: (s[1], s[0]))
    coverage = CoverageSpans(
        np.array([s[0] for s in spans], dtype=np.int32),
        np.array([s[1] for s in spans], dtype=float),
        np.array([s[2] for s in spans], dtype=float),
        np.array([s[3] for s in spans], dtype=float).reshape(-1, 4),
    )
    expanded = None
    if expand_m is not None:
        expanded = _expand(arrays["t"], arrays["x"], arrays["y"], float(expand_m))
    return DayData(
        day,
        arrays["t"],
        arrays["x"],
        arrays["y"],
        arrays["c"],
        arrays["r"],
        tuple(robots),
        coverage,
        rejected,
        expanded,
        None if expand_m is None else float(expand_m),
        tz,
    )


def _expand(t: np.ndarray, x: np.ndarray, y: np.ndarray, diameter_m: float):
    try:
        from whyte.store.expansion import expand
    except ImportError as exc:
        raise StoreError(f"neighbourhood expansion is not available: {exc}") from None
    try:
        return expand(t, x, y, None, diameter_m=diameter_m)
    except ValueError as exc:
        raise StoreError(f"cannot expand by {diameter_m} m: {exc}") from None
