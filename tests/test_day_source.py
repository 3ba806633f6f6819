"""The trainer's BusSource reads the store's answers through their formats (no zenoh here)."""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest

from whyte.core import keys
from whyte.formats import day as day_format
from whyte.formats import day_list
from whyte.formats.day import CoverageSpans, DayData
from whyte.formats.day_list import DayInfo
from whyte.trainer.day_source import BusSource, SourceError

SITE = "site1"


@dataclass
class FakeSession:
    """Answers `get(key)` with one ok reply from `answers` (a session of one store)."""

    answers: dict[str, bytes]

    def get(self, key: str, timeout: float) -> list[SimpleNamespace]:
        payload = SimpleNamespace(to_bytes=lambda: self.answers[key])
        return [SimpleNamespace(ok=SimpleNamespace(payload=payload), err=None)]


def info(day: str, closed: bool) -> DayInfo:
    return DayInfo(day, 3, 4, 1, 60.0, ("r1",), closed, 100, 0, 0, 1.0, 2.0, f"/d/{day}.shard")


def one_day(day: str) -> DayData:
    t = np.array([10.0, 20.0, 30.0])
    spans = CoverageSpans(np.zeros(1, np.int32), np.array([0.0]), np.array([60.0]), np.ones((1, 4)))
    return DayData(
        day, t, t + 1, t + 2, np.full(3, np.nan), np.zeros(3, np.int32), ("r1",), spans, 0
    )


def source(answers: dict[str, bytes]) -> BusSource:
    return BusSource(FakeSession(answers), SITE)  # type: ignore[arg-type]


def test_closed_days_come_from_the_day_list():
    listing = day_list.encode([info("2026-03-03", False), info("2026-03-02", True)])
    assert source({keys.shards(SITE): listing}).closed_days() == ["2026-03-02"]


@pytest.mark.parametrize(
    "listing",
    [
        msgpack.packb({"schema": "whyte/days/2", "days": []}),
        msgpack.packb({"days": [{"day": "2026-03-02", "closed": True}]}),  # the old inline shape
        msgpack.packb({"schema": "whyte/days/1", "days": [{"day": "2026-03-02", "closed": 1}]}),
        b"\xc1",
    ],
)
def test_a_malformed_day_list_is_a_source_error(listing):
    with pytest.raises(SourceError, match="day list is malformed"):
        source({keys.shards(SITE): listing}).closed_days()


def test_a_day_is_read_through_its_format():
    key = f"{keys.shards(SITE)}/2026-03-02"
    day = source({key: day_format.encode(one_day("2026-03-02"))}).read("2026-03-02")
    assert np.array_equal(day.t, [10.0, 20.0, 30.0]) and np.array_equal(day.x, [11.0, 21.0, 31.0])
    assert day.coverage.tolist() == [[0.0, 60.0]]


def test_a_day_answered_for_another_day_or_malformed_is_a_source_error():
    key = f"{keys.shards(SITE)}/2026-03-02"
    with pytest.raises(SourceError, match="answered 2026-03-09"):
        source({key: day_format.encode(one_day("2026-03-09"))}).read("2026-03-02")
    with pytest.raises(SourceError, match="malformed"):
        source({key: day_format.encode(one_day("2026-03-02"))[:-3]}).read("2026-03-02")
