"""The trainer's decisions without zenoh: which days, whether to publish, the archive."""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import numpy as np
import pytest

from whyte.ingest.sim import BOUNDS, Simulator
from whyte.query import snapshot
from whyte.query.coverage import WeekCoverage
from whyte.trainer.fit import FitOptions
from whyte.trainer.jobs import Job, TrainingDay, decide, holdout_rmsd, run
from whyte.trainer.serve import SnapshotArchive, plan

MONDAY = 1772409600.0  # 2026-03-02 00:00 UTC
OPTIONS = FitOptions(clusters=3, max_periods=1, seed=0)


class FakeSource:
    def __init__(self, days: list[str]) -> None:
        self.days = days

    def closed_days(self) -> list[str]:
        return self.days


def simulated_days(n: int, seed: int = 3) -> list[TrainingDay]:
    detections = Simulator(seed=seed, detections_per_day=4000).sample(MONDAY, n)
    days = []
    for i in range(n):
        lo, hi = MONDAY + i * 86400, MONDAY + (i + 1) * 86400
        keep = (detections.t >= lo) & (detections.t < hi)
        spans = np.array([s for s in detections.coverage if lo <= s[0] < hi])
        days.append(
            TrainingDay(
                f"2026-03-0{2 + i}",
                detections.t[keep],
                detections.x[keep],
                detections.y[keep],
                spans,
            )
        )
    return days


def job(train, holdout=None, current=None, version=1, **extra) -> Job:
    return Job(
        train=train,
        holdout=holdout,
        bounds=BOUNDS,
        closed_hours="",
        tz="UTC",
        options=OPTIONS,
        version=version,
        current=current,
        **extra,
    )


def test_plan_holds_out_the_latest_closed_day_and_skips_what_was_trained():
    days = [f"2026-03-{d:02d}" for d in range(2, 9)]
    assert plan(FakeSource([]), 14) == ([], None)
    assert plan(FakeSource(days[:1]), 14) == (days[:1], None)
    assert plan(FakeSource(days), 3) == (days[-4:-1], days[-1])
    assert plan(FakeSource(days), 3, days) == ([], None)
    late = days[:3] + days[4:]  # 2026-03-05 had not closed yet
    assert plan(FakeSource(days), 3, late) == (days[-4:-1], days[-1])


def test_a_day_that_closes_late_triggers_a_retrain_that_includes_it(tmp_path, capsys):
    from whyte.core.settings import load
    from whyte.trainer.serve import Trainer

    days = simulated_days(3)
    archive = SnapshotArchive(tmp_path, "main")
    newer = [days[0], days[2]]  # 2026-03-03 arrives late (a robot that was offline)
    archive.save(1, run(job(newer[:1], holdout=newer[1])).snapshot)
    source = FakeSource([d.day for d in newer])
    fast = {"WHYTE_TRAINER_DAYS": "3", "WHYTE_MODEL_SELECT": "0", "WHYTE_MODEL_MAX_PERIODS": "1"}
    trainer = Trainer(load(None, environ=fast), source, archive)
    assert not trainer.maybe_start()  # v1 already saw 2026-03-02, 2026-03-04 is held out
    source.days = [d.day for d in days]  # the late day closed
    trainer.source = ReadingSource(days)
    assert trainer.maybe_start(), capsys.readouterr().err
    try:
        assert "(closed late: 2026-03-03)" in capsys.readouterr().err
        outcome = wait_for_fit(trainer)
        assert outcome.metrics["validated_days"] == ["2026-03-02", "2026-03-03"]
        assert outcome.metrics["train_days"] == ["2026-03-02", "2026-03-03", "2026-03-04"]
        assert outcome.metrics["current_saw_holdout"]  # v1 was refitted with 2026-03-04
        assert (
            snapshot.loads(outcome.snapshot).metadata["train_days"] == outcome.metrics["train_days"]
        )
    finally:
        if trainer.pending is not None:
            trainer.pending.stop()
    assert not trainer.maybe_start()  # handled now
    assert "no newly closed day since 2026-03-04" in capsys.readouterr().err


class ReadingSource(FakeSource):
    def __init__(self, days: list[TrainingDay]) -> None:
        super().__init__([d.day for d in days])
        self.by_day = {d.day: d for d in days}

    def read(self, day: str) -> TrainingDay:
        return self.by_day[day]


def wait_for_fit(trainer):
    from whyte.core.processes import wait_until

    class Publisher:
        def put(self, data: bytes, attachment: bytes | None = None) -> None:
            pass

    return wait_until(lambda: trainer.collect(Publisher()), 120, "the fit to finish")


def test_decide_publishes_the_first_model_and_only_not_worse_ones():
    assert decide({}, False, "not-worse", 0.0)[0]
    assert decide({"holdout_rmsd": 1.0, "current_holdout_rmsd": 1.0}, True, "not-worse", 0.0)[0]
    assert not decide({"holdout_rmsd": 1.2, "current_holdout_rmsd": 1.0}, True, "not-worse", 0.1)[0]
    assert decide({"holdout_rmsd": 1.05, "current_holdout_rmsd": 1.0}, True, "not-worse", 0.1)[0]
    assert decide({"holdout_rmsd": 9.0, "current_holdout_rmsd": 1.0}, True, "always", 0.0)[0]


def test_new_and_current_models_are_scored_on_a_day_neither_saw():
    days = simulated_days(3)
    first = run(job(days[:1]))
    assert first.publish and first.metrics["train_days"] == [days[0].day]
    assert snapshot.loads(first.snapshot).metadata["trained_through"] == days[0].day
    second = run(job(days[:2], holdout=days[2], current=first.snapshot, version=2))
    assert second.metrics["validated_days"] == [days[0].day, days[1].day]
    published = [days[0].day, days[1].day] + [days[2].day] * second.publish
    assert second.metrics["train_days"] == published  # refitted with the day once it passed
    assert second.metrics["holdout_day"] == days[2].day
    assert second.metrics["holdout_rmsd"] > 0 and second.metrics["current_holdout_rmsd"] > 0
    assert second.publish == (
        second.metrics["holdout_rmsd"] <= second.metrics["current_holdout_rmsd"]
    )
    assert snapshot.snapshot_version(second.snapshot) == 2


def test_a_model_worse_on_the_holdout_day_is_not_published():
    days = simulated_days(3)
    # fitted on the holdout day's detections under another day's name: hard to beat, and
    # not a model that trained on the holdout day (that one would not be compared at all)
    twin = TrainingDay("2026-03-01", days[2].t, days[2].x, days[2].y, days[2].coverage)
    oracle = run(job([twin]))
    thin = TrainingDay(
        days[0].day, days[0].t[::50], days[0].x[::50], days[0].y[::50], days[0].coverage
    )
    outcome = run(job([thin], holdout=days[2], current=oracle.snapshot, version=2))
    assert outcome.metrics["holdout_rmsd"] > outcome.metrics["current_holdout_rmsd"]
    assert not outcome.publish
    assert outcome.metrics["train_days"] == [thin.day]  # no refit for a model not published


def test_a_published_model_is_refitted_with_the_holdout_day():
    days = simulated_days(3)
    outcome = run(job(days[:2], holdout=days[2]))
    assert outcome.publish
    meta = snapshot.loads(outcome.snapshot).metadata
    assert meta["train_days"] == [d.day for d in days] and meta["trained_through"] == days[2].day
    assert meta["holdout"] == days[2].day  # the comparison's day, scored before the refit
    assert holdout_rmsd(outcome.model, days[2], BOUNDS) < outcome.metrics["holdout_rmsd"]
    unrefitted = run(job(days[:2], holdout=days[2], refit=False))
    assert unrefitted.metrics["train_days"] == [days[0].day, days[1].day]
    assert unrefitted.metrics["holdout_rmsd"] == outcome.metrics["holdout_rmsd"]


def test_holdout_rmsd_is_lower_for_a_model_of_the_same_rhythm_than_for_an_empty_guess():
    days = simulated_days(2)
    model = run(job(days[:1])).model
    score = holdout_rmsd(model, days[1], BOUNDS)
    assert np.isfinite(score) and score > 0
    silent = run(
        job(
            [
                TrainingDay(
                    days[0].day, days[0].t[:5], days[0].x[:5], days[0].y[:5], days[0].coverage
                )
            ]
        )
    ).model
    assert holdout_rmsd(silent, days[1], BOUNDS) > score


def test_archive_keeps_every_version_and_skips_a_corrupt_latest(tmp_path):
    days = simulated_days(1)
    data = run(job(days)).snapshot
    archive = SnapshotArchive(tmp_path, "main")
    archive.save(1, data)
    archive.save(2, data[:-7] + b"garbage")
    assert archive.versions() == [1, 2]
    version, latest = archive.latest()
    assert version == 1 and latest == data
    with pytest.raises(ValueError):
        SnapshotArchive(tmp_path, "bad/area")


def test_the_overnight_retrain_fires_once_per_night_at_the_local_hour(tmp_path):
    from whyte.core.settings import load
    from whyte.trainer.serve import Trainer

    config = load(
        None, environ={}, overrides={"trainer.retrain_hour": "3", "site.tz": "Europe/London"}
    )
    trainer = Trainer(config, FakeSource([]), SnapshotArchive(tmp_path, "main"))
    july_3am = 1783131000.0  # 2026-07-04 02:10 UTC = 03:10 BST
    assert trainer.due_by_clock(july_3am)
    assert not trainer.due_by_clock(july_3am + 1200)  # same night: once
    assert not trainer.due_by_clock(july_3am + 3600)  # 04:10
    assert trainer.due_by_clock(july_3am + 86400)  # the next night
    off = Trainer(load(None, environ={}), FakeSource([]), SnapshotArchive(tmp_path, "main"))
    assert not off.due_by_clock(july_3am)


def test_the_snapshot_check_compares_the_in_memory_model_with_its_bytes():
    from whyte.trainer.jobs import snapshot_difference

    days = simulated_days(2)
    first, second = run(job(days[:1])), run(job(days[1:2]))
    span = (float(days[0].t.min()), float(days[0].t.max()))
    assert first.metrics["snapshot_check_max_diff"] == 0.0
    assert snapshot_difference(first.model, first.snapshot, BOUNDS, span) == 0.0
    assert snapshot_difference(first.model, second.snapshot, BOUNDS, span) > 0.01


def test_a_restarted_trainer_refits_only_when_a_day_closed_that_its_model_has_not_seen(
    tmp_path, capsys
):
    from whyte.core.settings import load
    from whyte.trainer.serve import Trainer

    days = simulated_days(2)
    archive = SnapshotArchive(tmp_path, "main")
    archive.save(1, run(job(days[:1])).snapshot)  # trained through 2026-03-02
    trainer = Trainer(load(None, environ={}), FakeSource([days[0].day]), archive)
    assert trainer.latest_trained_through == days[0].day
    assert not trainer.maybe_start() and trainer.pending is None  # nothing new since
    assert trainer.handled_through == days[0].day
    assert "not retraining: v1 already trained through 2026-03-02" in capsys.readouterr().err


def test_the_snapshot_records_site_area_zone_span_and_the_watched_hours():
    days = simulated_days(1)
    watched = job(days, site="lincoln", area="corridor")
    outcome = run(dataclasses.replace(watched, closed_hours="22:00-06:00"))
    meta = snapshot.loads(outcome.snapshot).metadata
    assert (meta["site"], meta["area"], meta["tz"]) == ("lincoln", "corridor", "UTC")
    spans = days[0].coverage
    assert meta["training_span"][0] <= min(spans[:, 0].min(), days[0].t.min())
    assert meta["training_span"][1] >= max(spans[:, 1].max(), days[0].t.max())
    week = WeekCoverage.from_plain(meta["week"])
    assert week.hours()["observed"] == pytest.approx(np.sum(np.diff(spans, axis=1)) / 3600)
    assert week.hours()["closed"] == pytest.approx(7 * 8)  # 22:00-06:00 every day
    monday_noon = MONDAY + 7 * 86400 + 12 * 3600
    assert week.exposure(monday_noon, monday_noon + 3600).observed == pytest.approx(1.0)
    assert week.exposure(monday_noon + 86400, monday_noon + 86400 + 3600).unobserved == 1.0


class DoneFit:
    """A finished fit run, as `FitRun` looks once its worker has answered."""

    def __init__(self, outcome) -> None:
        self.outcome = outcome

    def done(self) -> bool:
        return True

    def result(self):
        return self.outcome


class StatusOnPut:
    """A model publisher that asks the trainer for its status when a snapshot goes out."""

    def __init__(self, trainer) -> None:
        self.trainer, self.seen = trainer, []

    def put(self, data: bytes, attachment: bytes | None = None) -> None:
        self.seen.append(self.trainer.status())


def test_status_shows_the_fit_running_until_its_publication_is_recorded(tmp_path, capsys):
    from whyte.core.settings import load
    from whyte.trainer.serve import Trainer

    days = simulated_days(2)
    trainer = Trainer(load(None, environ={}), FakeSource([]), SnapshotArchive(tmp_path, "main"))
    trainer.pending = DoneFit(run(job(days[:1])))
    trainer.pending_closed = [days[0].day, days[1].day]
    publisher = StatusOnPut(trainer)
    assert trainer.collect(publisher) is not None
    (during,) = publisher.seen  # a status query answered while the snapshot was being put
    assert during["fitting"] and during["handled_through"] is None
    assert (during["fits"], during["published"], during["history"]) == (0, 0, [])
    after = trainer.status()
    assert not after["fitting"] and after["handled_through"] == days[1].day
    assert (after["fits"], after["published"], after["latest_version"]) == (1, 1, 1)
    assert [h["version"] for h in after["history"]] == [1]
    assert "published v1:" in capsys.readouterr().err


def test_a_refused_snapshot_is_logged_with_the_reason_and_the_version_that_stays(tmp_path, capsys):
    from whyte.core.settings import load
    from whyte.trainer.serve import Trainer

    days = simulated_days(2)
    archive = SnapshotArchive(tmp_path, "main")
    archive.save(1, run(job(days[:1])).snapshot)
    trainer = Trainer(load(None, environ={}), FakeSource([]), archive)
    refused = replace(run(job(days[:1])), publish=False, reason="holdout RMSD 3 worse than 2")
    trainer.pending, trainer.pending_closed = DoneFit(refused), [days[0].day, days[1].day]
    trainer.collect(StatusOnPut(trainer))
    status = trainer.status()
    assert (status["fits"], status["published"], status["not_published"]) == (1, 0, 1)
    assert status["history"][-1]["published"] is False
    assert "not published (v1 stays): holdout RMSD 3 worse than 2" in capsys.readouterr().err
