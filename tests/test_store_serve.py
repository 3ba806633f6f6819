"""The store service's pure parts: day payloads, and what it does when the disk fails."""

from __future__ import annotations

import numpy as np

from whyte.core.settings import load
from whyte.formats import day as day_format
from whyte.formats import wire
from whyte.store.engine import ShardStore
from whyte.store.errors import StoreError
from whyte.store.serve import StoreService

START_T = 1772409600.0


def _store(tmp_path) -> ShardStore:
    return ShardStore(tmp_path, "site1", "UTC")


def test_a_stored_day_round_trips_through_its_format(tmp_path):
    shards = _store(tmp_path)
    t = START_T + 36_000 + np.arange(5.0)
    shards.append(wire.DetectionBatch("site1", "r1", "map", 0, t, np.arange(5.0), -np.ones(5)))
    shards.append(
        wire.CoverageReport("site1", "r1", 1, START_T + 3.6e4, START_T + 3.7e4, (-8, 10, -2, 15))
    )
    data = shards.read_day("2026-03-02")
    back = day_format.decode(day_format.encode(data))
    shards.close()
    assert len(back) == 5 and back.robots == ("r1",) and back.day == "2026-03-02"
    assert np.array_equal(back.t, t) and np.array_equal(back.y, -np.ones(5))
    assert np.isnan(back.confidence).all()
    assert back.coverage.area.shape == (1, 4) and back.coverage.t0[0] == START_T + 3.6e4


class FailingShards:
    def __init__(self) -> None:
        self.site = "site1"
        self.counters = {"flushes": 0}

    def flush_if_due(self) -> bool:
        raise StoreError("cannot write shards: No space left on device")


class Clock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_a_failing_disk_is_counted_then_fatal(tmp_path):
    config = load(None, overrides={"store.error_exit_s": "0.2"})
    clock = Clock()
    service = StoreService(None, config, FailingShards(), "test", clock=clock)  # no bus
    service.after_work(clock())
    assert service.counters["store_errors"] == 1 and not service.fatal
    clock.now += 0.1
    service.after_work(clock())
    assert service.counters["store_errors"] == 2 and not service.fatal
    clock.now += 0.15  # 0.25 s of errors: past store.error_exit_s
    service.after_work(clock())
    assert service.fatal.startswith("writes failing")
