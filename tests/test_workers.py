"""Spawned workers that hold shared data (`trainer/workers.py`): each pool its own."""

from __future__ import annotations

import operator

import pytest

from whyte.trainer.workers import SharedWorkers


def test_two_pools_hold_their_own_data_and_answer_in_order():
    with (
        SharedWorkers(operator.getitem, {"a": 1, "b": 2}, 2) as one,
        SharedWorkers(operator.getitem, {"a": 10, "b": 20}, 2) as two,
    ):
        assert one.map([("a",), ("b",), ("a",), ("b",), ("b",)]) == [1, 2, 1, 2, 2]
        assert two.map([("b",), ("a",)]) == [20, 10]
        assert one.map([]) == []


def test_a_jobs_exception_is_raised_and_the_workers_stay_usable():
    with SharedWorkers(operator.getitem, {"a": 1}, 2) as pool:
        with pytest.raises(KeyError, match="missing"):
            pool.map([("a",), ("missing",), ("a",), ("a",)])
        assert pool.map([("a",), ("a",), ("a",)]) == [1, 1, 1]  # no stale answers left
