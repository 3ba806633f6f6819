"""Shard engine: de-dup across reopen, torn tails, corruption, day routing, closing, late data."""

from __future__ import annotations

import os
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from whyte.formats.wire import CoverageReport, DetectionBatch
from whyte.store.engine import ShardStore
from whyte.store.errors import StoreError
from whyte.store.framing import FRAME, scan_file
from whyte.store.reader import ShardReader
from whyte.store.seq_index import SeqIndex
from whyte.store.sync import SyncPolicy

T0 = datetime(2026, 3, 4, 10, 0, tzinfo=ZoneInfo("UTC")).timestamp()  # a Wednesday
MANUAL = SyncPolicy(every_records=10**9, every_bytes=10**12, every_s=1e9, fsync=True)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def batch(
    seq: int,
    n: int = 50,
    start: float = T0,
    span_s: float = 60.0,
    robot: str = "r1",
    seed: int | None = None,
) -> DetectionBatch:
    rng = np.random.default_rng(seq if seed is None else seed)
    return DetectionBatch(
        "s1",
        robot,
        "map",
        seq,
        start + np.sort(rng.uniform(0, span_s, n)),
        rng.uniform(-8, 10, n),
        rng.uniform(-2, 15, n),
    )


def store(path: Path, tz: str = "UTC", sync: SyncPolicy = MANUAL, **kw) -> ShardStore:
    return ShardStore(path, "s1", tz, sync, wall_clock=lambda: T0, **kw)


def rows(data) -> set[tuple[float, float, float]]:
    return set(zip(data.t.tolist(), data.x.tolist(), data.y.tolist(), strict=True))


def batch_rows(*batches: DetectionBatch) -> set[tuple[float, float, float]]:
    out: set[tuple[float, float, float]] = set()
    for b in batches:
        out |= set(zip(b.t.tolist(), b.x.tolist(), b.y.tolist(), strict=True))
    return out


# -- the index --------------------------------------------------------------------------


@settings(max_examples=200)
@given(st.lists(st.integers(0, 300), max_size=300))
def test_seq_index_matches_a_set(seqs):
    index, oracle = SeqIndex(), set()
    for seq in seqs:
        assert index.add(seq) == (seq not in oracle)
        oracle.add(seq)
    assert all((s in index) == (s in oracle) for s in range(0, 320))
    through = -1
    while through + 1 in oracle:
        through += 1
    assert index.through == through
    assert index.extra(10) == sorted(s for s in oracle if s > through)[-10:]
    assert index.extra(1000) == sorted(s for s in oracle if s > through)


def test_index_memory_stays_small_for_reordered_arrivals():
    index = SeqIndex()
    rng = np.random.default_rng(1)
    seqs = np.arange(100_000)
    for lo in range(0, seqs.size, 64):  # shuffled within windows of 64
        for seq in rng.permutation(seqs[lo : lo + 64]):
            index.add(int(seq))
        assert index.gaps <= 32
    assert index.through == 99_999 and index.gaps == 0


# -- appending, acks, duplicates ------------------------------------------------------------


def test_acks_only_cover_flushed_data(tmp_path):
    with store(tmp_path) as s:
        assert s.append(batch(0)) and s.append(batch(1)) and s.append(batch(3))
        assert s.acks() == {}
        s.flush()
        ack = s.acks()["r1"]
        assert (ack.stored_through, ack.stored) == (1, [3])
        assert not s.append(batch(1))
        assert s.counters["duplicates"] == 1 and s.counters["appended"] == 3


def test_sync_policy_by_records_and_time(tmp_path):
    clock = Clock()
    policy = SyncPolicy(every_records=3, every_bytes=10**9, every_s=0.5, fsync=False)
    with ShardStore(tmp_path, "s1", "UTC", policy, clock=clock) as s:
        s.append(batch(0))
        s.append(batch(1))
        assert s.acks() == {}
        s.append(batch(2))  # third record: flushed
        assert s.acks()["r1"].stored_through == 2
        s.append(batch(3))
        assert not s.flush_if_due()
        clock.now = 0.6
        assert s.flush_if_due() and s.acks()["r1"].stored_through == 3


def test_duplicates_rejected_across_reopen(tmp_path):
    with store(tmp_path) as s:
        for seq in (0, 1, 2, 5):
            s.append(batch(seq))
        s.append(CoverageReport("s1", "r1", 6, T0, T0 + 600, (0, 1, 0, 1)))
    with store(tmp_path) as s:
        assert s.acks()["r1"].stored_through == 2 and s.acks()["r1"].stored == [5, 6]
        assert not any(s.append(batch(seq)) for seq in (0, 1, 2, 5))
        assert not s.append(CoverageReport("s1", "r1", 6, T0, T0 + 600, (0, 1, 0, 1)))
        assert s.counters["duplicates"] == 5
        assert s.append(batch(3)) and s.append(batch(4))
        s.flush()
        assert s.acks()["r1"].stored_through == 6
        assert len(s.read_day("2026-03-04")) == 6 * 50


def test_tombstone_moves_the_ack_past_a_rejected_seq(tmp_path):
    with store(tmp_path) as s:
        s.append(batch(0))
        s.append(batch(2))
        assert s.append_rejected("r1", 1, "outside the site bounds")
        assert not s.append(batch(1))
        s.flush()
        assert s.acks()["r1"].stored_through == 2
        assert s.read_day("2026-03-04").rejected == 1
    with store(tmp_path) as s:
        assert s.acks()["r1"].stored_through == 2 and s.days()[0].rejected == 1


def test_one_store_per_directory_and_site_checks(tmp_path):
    with store(tmp_path) as s:
        with pytest.raises(StoreError, match="in use"):
            store(tmp_path)
        with pytest.raises(StoreError, match="site"):
            s.append(DetectionBatch("other", "r1", "map", 0, [T0], [0.0], [0.0]))
        s.append(batch(0))
    with pytest.raises(StoreError, match="time zone"):
        store(tmp_path, tz="Europe/Paris")
    with pytest.raises(StoreError, match="unknown time zone"):
        store(tmp_path / "x", tz="Mars/Olympus")


# -- torn tails and corruption -------------------------------------------------------------


def write_records(path: Path, count: int) -> Path:
    with store(path) as s:
        for seq in range(count):
            s.append(batch(seq))
            s.flush()
    return path / "s1" / "2026-03-04.shard"


def test_torn_tail_recovers_to_the_last_whole_record(tmp_path):
    shard = write_records(tmp_path, 5)
    scan, _ = scan_file(shard)
    last_offset = scan.records[-1][0]
    os.truncate(shard, last_offset + FRAME.size + 7)  # cut inside the last record
    reports = ShardReader(tmp_path, "s1").verify()
    assert not reports[0].ok and reports[0].torn_bytes == FRAME.size + 7
    with store(tmp_path) as s:
        assert s.counters["torn_bytes_truncated"] == FRAME.size + 7
        assert s.acks()["r1"].stored_through == 3  # seq 4 was torn
        assert s.append(batch(4))  # a replay restores it
    assert ShardReader(tmp_path, "s1").verify()[0].ok
    assert rows(ShardReader(tmp_path, "s1").read_day("2026-03-04")) == batch_rows(
        *(batch(i) for i in range(5))
    )


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_any_cut_point_keeps_exactly_the_whole_records(tmp_path_factory, data):
    root = tmp_path_factory.mktemp("cut")
    shard = write_records(root, 4)
    scan, _ = scan_file(shard)
    cut = data.draw(st.integers(0, scan.size - 1))
    os.truncate(shard, cut)
    whole = [off for off, length in scan.records if off + FRAME.size + length <= cut]
    with store(root) as s:
        kept = len(s.read_day("2026-03-04")) if s.days() else 0
        assert kept == max(0, len(whole) - 1) * 50  # the first record is the header
        assert s.acks().get("r1") is None or s.acks()["r1"].stored_through == len(whole) - 2


def test_crc_flip_is_found_by_verify_and_skipped(tmp_path):
    shard = write_records(tmp_path, 4)
    scan, _ = scan_file(shard)
    offset, length = scan.records[2]  # second data record
    raw = bytearray(shard.read_bytes())
    raw[offset + FRAME.size + length // 2] ^= 0x40
    shard.write_bytes(bytes(raw))
    report = ShardReader(tmp_path, "s1").verify()[0]
    assert not report.ok and len(report.bad_regions) == 1 and report.torn_bytes == 0
    assert report.records == 3
    with store(tmp_path) as s:  # the store still opens; the bad record counts as missing
        assert s.counters["corrupt_regions"] == 1
        assert s.acks()["r1"].stored_through == 0 and s.acks()["r1"].stored == [2, 3]
        assert s.append(batch(1))  # the robot's replay fills the hole


def test_interrupted_compaction_leaves_the_original(tmp_path):
    shard = write_records(tmp_path, 2)
    shard.with_name(shard.name + ".tmp").write_bytes(b"half a compaction")
    with store(tmp_path) as s:
        assert len(s.read_day("2026-03-04")) == 100
    assert not shard.with_name(shard.name + ".tmp").exists()


# -- day routing ------------------------------------------------------------------------------


def test_day_routing_in_a_non_utc_zone(tmp_path):
    zone = ZoneInfo("America/New_York")
    midnight = datetime(2026, 3, 5, 0, 0, tzinfo=zone).timestamp()  # 05:00 UTC
    spanning = batch(0, n=200, start=midnight - 30, span_s=60)
    with store(tmp_path, tz="America/New_York") as s:
        s.append(spanning)
        s.append(CoverageReport("s1", "r1", 1, midnight - 3600, midnight + 1800, (0, 1, 0, 1)))
        s.flush()
        days = {d.day: d for d in s.days()}
        assert sorted(days) == ["2026-03-04", "2026-03-05"]
        before = s.read_day("2026-03-04")
        after = s.read_day("2026-03-05")
        assert (before.t < midnight).all() and (after.t >= midnight).all()
        assert len(before) + len(after) == 200 and rows(before) | rows(after) == batch_rows(
            spanning
        )
        assert before.coverage.t1.tolist() == [midnight]
        assert after.coverage.t0.tolist() == [midnight]
        assert days["2026-03-04"].coverage_s == 3600 and days["2026-03-05"].coverage_s == 1800
        assert s.acks()["r1"].stored_through == 1
    with store(tmp_path, tz="America/New_York") as s:
        assert not s.append(spanning)


def test_dst_day_is_23_hours_long(tmp_path):
    zone = ZoneInfo("Europe/London")
    start = datetime(2026, 3, 29, 0, 0, tzinfo=zone).timestamp()  # clocks go forward
    end = datetime(2026, 3, 30, 0, 0, tzinfo=zone).timestamp()
    assert end - start == 23 * 3600
    with store(tmp_path, tz="Europe/London") as s:
        s.append(batch(0, n=2, start=end - 1, span_s=0.5))
        s.append(batch(1, n=2, start=end, span_s=0.5))
        s.flush()
        assert [(d.day, d.detections) for d in s.days()] == [("2026-03-29", 2), ("2026-03-30", 2)]


def test_a_split_batch_interrupted_between_its_parts_is_completed_by_a_replay(tmp_path):
    midnight = datetime(2026, 3, 5, tzinfo=ZoneInfo("UTC")).timestamp()
    spanning = batch(7, n=100, start=midnight - 30, span_s=60)
    with store(tmp_path) as s:
        s.append(spanning)
    second = tmp_path / "s1" / "2026-03-05.shard"
    second.unlink()  # as if killed after writing the first part only
    with store(tmp_path) as s:
        assert "r1" not in s.acks()  # an incomplete message is not acknowledged
        assert s.append(spanning)  # the replay writes only the missing part
        s.flush()
        assert s.acks()["r1"].stored_through == -1 and s.acks()["r1"].stored == [7]
        first = s.read_day("2026-03-04")
        later = s.read_day("2026-03-05")
        assert len(first) + len(later) == 100
        assert rows(first) | rows(later) == batch_rows(spanning)


# -- closing, compaction, late data -------------------------------------------------------------


def test_close_and_compaction_keep_every_record_once(tmp_path):
    rng = np.random.default_rng(5)
    batches = [batch(seq, start=T0 + float(rng.uniform(0, 40_000))) for seq in range(40)]
    with store(tmp_path, grace_s=600) as s:
        for b in batches[::-1]:
            s.append(b)
        assert s.close_days_before(T0 + 14 * 3600 + 300) == []  # not past the end + grace
        assert s.close_days_before() == []  # default: the latest event time
        closed = s.close_days_before(
            datetime(2026, 3, 5, 0, 10, tzinfo=ZoneInfo("UTC")).timestamp()
        )
        assert closed == ["2026-03-04"]
        info = s.days()[0]
        assert info.closed and info.records == 40 and info.detections == 2000
        data = s.read_day("2026-03-04")
        assert rows(data) == batch_rows(*batches) and len(data) == 2000
        assert np.all(np.diff(data.t) >= 0)
        assert s.close_days_before(T0 + 10 * 86_400) == []  # nothing more to do
    scan, _ = scan_file(tmp_path / "s1" / "2026-03-04.shard")
    assert len(scan.records) == 41 and ShardReader(tmp_path, "s1").verify()[0].ok
    with store(tmp_path) as s:
        assert s.days()[0].closed and s.acks()["r1"].stored_through == 39


def test_late_data_after_closing_is_kept(tmp_path):
    with store(tmp_path, grace_s=0) as s:
        s.append(batch(0))
        assert s.close_days_before(T0 + 2 * 86_400) == ["2026-03-04"]
        assert s.append(batch(1, start=T0 + 100))  # late for a closed day
        s.flush()
        info = s.days()[0]
        assert info.closed and info.late_records == 1 and info.detections == 100
        assert s.counters["late_records"] == 1
    with store(tmp_path, grace_s=0) as s:
        assert s.event_time_max == float(batch(1, start=T0 + 100).t.max())  # recovered
        assert s.days()[0].late_records == 1
        assert len(s.read_day("2026-03-04")) == 100
        assert not s.append(batch(1, start=T0 + 100))
        assert s.close_days_before(T0 + 2 * 86_400) == []  # late data waits for the next close
        assert s.append(batch(2, start=T0 + 86_400 + 100))
        assert s.close_days_before(T0 + 3 * 86_400) == ["2026-03-05"]
        assert s.days()[0].late_records == 0 and len(s.read_day("2026-03-04")) == 100  # folded


def test_read_day_errors_and_reader_without_data(tmp_path):
    with store(tmp_path) as s:
        s.append(batch(0))
        with pytest.raises(StoreError, match="no shard"):
            s.read_day("2026-01-01")
        with pytest.raises(StoreError, match="bad day"):
            s.read_day("yesterday")
    assert ShardReader(tmp_path / "missing", "s1").days() == []


def test_read_day_with_neighbourhood_expansion(tmp_path):
    from whyte.store import expansion

    with store(tmp_path) as s:
        s.append(batch(0, n=10))
        data = s.read_day("2026-03-04", expand_m=0.5)
    t, x, _, w = data.expanded
    assert len(data) == 10  # raw detections are always there
    assert t.size == 10 * expansion.DEFAULT_POINTS and np.isclose(w.sum(), 10.0)
    assert np.allclose(
        np.repeat(data.x, expansion.DEFAULT_POINTS).reshape(10, -1).mean(1),
        x.reshape(10, -1).mean(1),
    )


def test_a_lost_header_quarantines_the_shard_and_keeps_its_records_stored(tmp_path):
    shard = write_records(tmp_path, 3)
    raw = bytearray(shard.read_bytes())
    raw[FRAME.size + 2] ^= 0xFF  # inside the header's payload
    shard.write_bytes(bytes(raw))
    assert not ShardReader(tmp_path, "s1").verify()[0].ok
    with store(tmp_path) as s:
        assert s.counters["quarantined"] == 1 and len(s.quarantined) == 1
        assert s.acks()["r1"].stored_through == 2  # the readable records still count
        assert not s.append(batch(1))  # and are not taken twice
    assert not shard.exists()  # moved aside whole, not rewritten
    (copy,) = ShardReader(tmp_path, "s1").quarantined()
    assert Path(copy.path).read_bytes() == bytes(raw)


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_random_damage_never_raises_anything_but_store_errors(tmp_path_factory, data):
    root = tmp_path_factory.mktemp("damage")
    shard = write_records(root, 4)
    raw = bytearray(shard.read_bytes())
    for _ in range(data.draw(st.integers(1, 4))):
        what = data.draw(st.sampled_from(["flip", "insert", "cut", "zeros"]))
        at = data.draw(st.integers(0, len(raw) - 1))
        if what == "flip":
            raw[at] ^= 1 << data.draw(st.integers(0, 7))
        elif what == "insert":
            raw[at:at] = data.draw(st.binary(min_size=1, max_size=40))
        elif what == "cut":
            del raw[at:]
        else:
            raw[at : at + 64] = bytes(len(raw[at : at + 64]))
        if not raw:
            raw = bytearray(b"\x00")
    shard.write_bytes(bytes(raw))
    ShardReader(root, "s1").verify()  # reports, never raises
    try:
        s = store(root)
    except StoreError:
        return
    with s:
        kept = len(s.read_day("2026-03-04")) if s.days() else 0
        assert kept <= 200 and kept % 50 == 0
        assert all(
            s.append(batch(seq))
            == (seq not in s.ack("r1").stored and seq > s.ack("r1").stored_through)
            for seq in range(4)
        )
    report = ShardReader(root, "s1").verify()
    assert all(r.torn_bytes == 0 for r in report)  # the store cut any torn tail


@settings(max_examples=20, deadline=None)
@given(
    st.sampled_from(["UTC", "Europe/London", "America/New_York", "Asia/Kolkata"]),
    st.lists(
        st.tuples(
            st.integers(0, 2),
            st.integers(0, 15),
            st.floats(0, 3 * 86_400),
            st.integers(0, 30),
            st.booleans(),
        ),
        min_size=1,
        max_size=25,
    ),
)
def test_oracle_every_message_stored_once_whatever_the_order(tmp_path_factory, tz, plan):
    """Appends (with replays, reopens and closes) == the set of distinct messages."""
    root = tmp_path_factory.mktemp("oracle")
    messages = {}
    s = store(root, tz=tz, grace_s=0)
    try:
        for robot, seq, offset_s, n, reopen in plan:
            key = (f"r{robot}", seq)
            msg = (
                messages[key]
                if key in messages
                else batch(  # (an empty batch is falsy)
                    seq,
                    n=n,
                    start=T0 + offset_s,
                    span_s=7200,
                    robot=f"r{robot}",
                    seed=robot * 100 + seq,
                )
            )
            assert s.append(msg) == (key not in messages)
            messages[key] = msg
            if reopen:
                s.close()
                s = store(root, tz=tz, grace_s=0)
                s.close_days_before(T0 + offset_s)
        s.flush()
        stored = [s.read_day(d.day) for d in s.days()]
        assert sum(len(d) for d in stored) == sum(len(m) for m in messages.values())
        got = set().union(*(rows(d) for d in stored))
        assert got == batch_rows(*messages.values())
        for robot in {k[0] for k in messages}:
            seqs = sorted(k[1] for k in messages if k[0] == robot)
            ack = s.acks()[robot]
            assert [q for q in range(16) if ack.covers(q)] == seqs
    finally:
        s.close()


def test_a_failed_write_resumes_where_it_stopped(tmp_path, monkeypatch):
    import whyte.store.disk as disk_module

    real_write = os.write
    calls = {"n": 0}

    def disk_full_once(fd, data):
        calls["n"] += 1
        if calls["n"] == 1:
            return real_write(fd, bytes(data[: len(data) // 3]))  # a short write ...
        if calls["n"] == 2:
            raise OSError(28, "No space left on device")  # ... then the disk is full
        return real_write(fd, data)

    with store(tmp_path) as s:
        for seq in range(3):
            s.append(batch(seq))
        monkeypatch.setattr(disk_module.os, "write", disk_full_once)
        with pytest.raises(StoreError, match="No space left"):
            s.flush()
        assert s.acks() == {}  # nothing acknowledged that is not durable
        s.flush()  # space again: the rest is written
        assert s.acks()["r1"].stored_through == 2
    assert ShardReader(tmp_path, "s1").verify()[0].ok
    with store(tmp_path) as s:
        assert len(s.read_day("2026-03-04")) == 150 and s.days()[0].records == 3


def test_an_fsync_error_is_final(tmp_path, monkeypatch):
    import whyte.store.disk as disk_module

    def broken_fsync(fd):
        raise OSError(5, "Input/output error")

    s = store(tmp_path)
    s.append(batch(0))
    monkeypatch.setattr(disk_module.os, "fsync", broken_fsync)
    with pytest.raises(StoreError, match="fsync failed"):
        s.flush()
    monkeypatch.undo()
    with pytest.raises(StoreError, match="restart"):
        s.flush()
    assert s.acks() == {}
    with pytest.raises(StoreError):
        s.close()  # still releases the directory
    with store(tmp_path) as again:  # a restart recovers what is on disk
        assert again.acks()["r1"].stored_through == 0


def test_disk_full_during_appends_back_pressures_then_recovers(tmp_path, monkeypatch):
    import whyte.store.disk as disk_module

    real_write = os.write
    full = {"on": True}

    def write(fd, data):
        if full["on"]:
            raise OSError(28, "No space left on device")
        return real_write(fd, data)

    policy = SyncPolicy(every_records=1, every_bytes=5_000, every_s=1e9, fsync=False)
    monkeypatch.setattr(disk_module.os, "write", write)
    with ShardStore(tmp_path, "s1", "UTC", policy) as s:
        accepted = 0
        with pytest.raises(StoreError, match="No space left"):
            for seq in range(100):
                assert s.append(batch(seq))  # buffered although the flush failed
                accepted += 1
        assert 0 < accepted < 100 and s.counters["flush_errors"] == accepted
        assert s.acks() == {}
        full["on"] = False
        s.flush()
        assert s.acks()["r1"].stored_through == accepted - 1
        assert s.append(batch(accepted))  # the refused one comes again: now taken
    assert ShardReader(tmp_path, "s1").verify()[0].ok


def test_sync_policy_from_settings():
    from whyte.core.settings import load

    settings = load(environ={"WHYTE_STORE_SYNC_EVERY_RECORDS": "7", "WHYTE_STORE_FSYNC": "off"})
    assert SyncPolicy.from_settings(settings.store) == SyncPolicy(7, 16 * 1024 * 1024, 0.2, False)


def test_a_tombstone_goes_to_the_streams_latest_day_not_todays(tmp_path):
    a_month_later = T0 + 30 * 86_400  # the wall clock while a past day is replayed
    with ShardStore(tmp_path, "s1", "UTC", MANUAL, wall_clock=lambda: a_month_later) as s:
        s.append(batch(0))
        assert s.append_rejected("r1", 1, "out of bounds")
        s.flush()
        assert [d.day for d in s.days()] == ["2026-03-04"]
        assert s.days()[0].rejected == 1 and s.acks()["r1"].stored_through == 1
