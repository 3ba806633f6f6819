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
(ingest would reject them too).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from whyte.formats.files import TextData, read_detections, watched_spans
from whyte.formats.wire import CoverageReport, DetectionBatch
from whyte.store.engine import ShardStore

BATCH = 1000  # detections per message, as a robot's publisher sends them
FRAME = "map"


@dataclass(frozen=True)
class Imported:
    """What one file gave: its robot id, the messages and detections newly stored."""

    path: str
    robot: str
    detections: int  # in the file, inside the site's bounds
    outside: int  # left out: outside site.bounds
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
) -> list[Imported]:
    """Read every file first (a bad one stores nothing), then append their messages.

    `bag`: the ``whyte.ros.bags.BagOptions`` for files that are ROS bags."""
    planned = []
    for path in paths:
        messages, outside = plan(read_detections(path, bag=bag), store.site, tz, bounds)
        planned.append((path, messages, outside))
    results = []
    for path, messages, outside in planned:
        stored = duplicates = detections = 0
        for msg in messages:
            if store.append(msg):
                stored += 1
                detections += len(msg) if isinstance(msg, DetectionBatch) else 0
            else:
                duplicates += 1
        total = sum(len(m) for m in messages if isinstance(m, DetectionBatch))
        robot = messages[0].robot if messages else "-"
        results.append(Imported(str(path), robot, total, outside, stored, duplicates, detections))
    store.flush()
    return results
