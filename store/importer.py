"""``whyte-store import``: detection files into the daily shards, exactly once.

A file becomes the messages a robot would have sent: its detections in time
order, in batches of ``BATCH`` with sequence numbers 0, 1, …, then its watched
spans as coverage reports. The robot is ``import-<digest>``, the digest of
the detections and spans as read (not the file name), so a second import of
the same data — under any name or from another copy — carries the same
(robot, seq) pairs and the store's de-duplication stores nothing new.

What was watched: the spans a file declares (``# coverage`` lines, a JSON
export's reports), else its range header, else each local day's first to
last detection. Detections outside ``site.bounds`` are left out and counted
(ingest would reject them too), and so are implausible ones (the readers'
rule, ``formats/validation.py``: stamped before 2000-01-01 or in the future).

All or nothing: every file is read and checked first, then the messages are
written into a staging copy of the days they touch (``<data>/.import-staging``,
a store of its own), and only when all of them are written are the staged
shards renamed over the site's. A failure before that (a bad file, a full
disk, too many open files) leaves the data directory as it was; a crash
during the renames leaves whole shards, and running the import again
completes it (the same data, the same robot and seqs).
"""

from __future__ import annotations

import hashlib
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

from whyte.formats.files import TextData, read_detections, watched_spans
from whyte.formats.wire import CoverageReport, DetectionBatch
from whyte.store.disk import fsync_dir
from whyte.store.engine import ShardStore
from whyte.store.shard_file import SUFFIX

BATCH = 1000  # detections per message, as a robot's publisher sends them
FRAME = "map"
STAGING = ".import-staging"  # under the data directory: a site name never starts with a dot


@dataclass(frozen=True)
class Imported:
    """What one file gave: its robot id, the messages and detections newly stored."""

    path: str
    robot: str
    detections: int  # in the file, inside the site's bounds
    outside: int  # left out: outside site.bounds
    implausible: int  # left out: implausible times or places (the readers' rule)
    stored_messages: int
    duplicate_messages: int
    stored_detections: int


def plan(
    data: TextData, site: str, tz: str, bounds: tuple[float, float, float, float]
) -> tuple[list[DetectionBatch | CoverageReport], int]:
    """The messages of one file (deterministic) and how many detections fell outside."""
    xmin, xmax, ymin, ymax = bounds
    inside = (data.x >= xmin) & (data.x <= xmax) & (data.y >= ymin) & (data.y <= ymax)
    order = np.argsort(data.t[inside], kind="stable")
    t, x, y = (a[inside][order] for a in (data.t, data.x, data.y))
    spans = watched_spans(data, tz)
    robot = robot_id(t, x, y, spans)
    messages: list[DetectionBatch | CoverageReport] = [
        DetectionBatch(
            site, robot, FRAME, i // BATCH, t[i : i + BATCH], x[i : i + BATCH], y[i : i + BATCH]
        )
        for i in range(0, t.size, BATCH)
    ]
    first = len(messages)
    messages += [
        CoverageReport(site, robot, first + k, float(lo), float(hi), bounds)
        for k, (lo, hi) in enumerate(spans)
    ]
    return messages, int(np.count_nonzero(~inside))


def robot_id(t: np.ndarray, x: np.ndarray, y: np.ndarray, spans: np.ndarray) -> str:
    """``import-`` and 16 hex digits of the data's SHA-256: the same data, the same robot."""
    digest = hashlib.sha256()
    for column in (t, x, y, spans):
        digest.update(np.ascontiguousarray(column, dtype="<f8").tobytes())
        digest.update(b"|")
    return f"import-{digest.hexdigest()[:16]}"


def import_files(
    paths: list[str],
    store: ShardStore,
    tz: str,
    bounds: tuple[float, float, float, float],
    bag: Any = None,
    max_future_s: float = 3600.0,
) -> list[Imported]:
    """Read every file first (a bad one stores nothing), stage their messages, then commit
    the staged days into `store`'s directory (the module docstring). `store` is held open
    for its lock; reopen it to see what was imported.

    `bag`: the ``whyte.ros.bags.BagOptions`` for files that are ROS bags."""
    planned = []
    for path in paths:
        data = read_detections(path, bag=bag, max_future_s=max_future_s)
        messages, outside = plan(data, store.site, tz, bounds)
        planned.append((path, messages, outside, data.left_out))
    every = [msg for _, messages, _, _ in planned for msg in messages]
    with staged(store, touched_days(store, every)) as stage:
        results = [
            _append(stage, path, messages, outside, implausible)
            for path, messages, outside, implausible in planned
        ]
        stage.flush()
    return results


def _append(
    store: ShardStore,
    path: str,
    messages: list[DetectionBatch | CoverageReport],
    outside: int,
    implausible: int,
) -> Imported:
    stored = duplicates = detections = 0
    for msg in messages:
        if store.append(msg):
            stored += 1
            detections += len(msg) if isinstance(msg, DetectionBatch) else 0
        else:
            duplicates += 1
    total = sum(len(m) for m in messages if isinstance(m, DetectionBatch))
    robot = messages[0].robot if messages else "-"
    return Imported(str(path), robot, total, outside, implausible, stored, duplicates, detections)


def touched_days(store: ShardStore, messages: list[DetectionBatch | CoverageReport]) -> set[date]:
    """The local days the messages' records land on (a message spanning midnight: both)."""
    days: set[date] = set()
    for msg in messages:
        if isinstance(msg, DetectionBatch):
            if not len(msg):
                continue
            lo, hi = float(msg.t.min()), float(msg.t.max())
        else:
            lo, hi = msg.t0, msg.t1
        days.update(store.days_of.days(store.days_of.day_of(lo), store.days_of.day_of(hi)))
    return days


@contextmanager
def staged(store: ShardStore, days: set[date]) -> Iterator[ShardStore]:
    """A store over copies of `days`' shards; on a clean exit they replace the originals.

    On any failure the staging copy is removed and the data directory is untouched."""
    root = store.root / STAGING
    shutil.rmtree(root, ignore_errors=True)  # what an interrupted import left
    stage_dir = root / store.site
    stage_dir.mkdir(parents=True)
    try:
        for day in days:
            original = store.directory / f"{day.isoformat()}{SUFFIX}"
            if original.exists():
                shutil.copy2(original, stage_dir / original.name)
        with ShardStore(root, store.site, store.tz, grace_s=store.grace_s) as stage:
            yield stage
        _commit(stage_dir, store.directory)
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _commit(stage_dir: Path, directory: Path) -> None:
    """Rename every staged shard over its original, each whole (fsynced first)."""
    for staged_shard in sorted(stage_dir.glob(f"*{SUFFIX}")):
        with open(staged_shard, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(staged_shard, directory / staged_shard.name)
    fsync_dir(directory)
