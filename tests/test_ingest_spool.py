"""The robot's disk spool and the publisher's plan: pure, no zenoh."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from whyte.core.signing import Verifier
from whyte.formats import wire
from whyte.ingest import publisher as pub
from whyte.ingest.spool import Spool, SpoolError

START_T = 1772409600.0  # 2026-03-02 00:00 UTC


def _fill(spool: Spool, n: int, first: int = 0) -> None:
    for seq in range(first, first + n):
        spool.append(seq, "detections" if seq % 3 else "coverage", bytes([seq % 256]) * 100)


def test_append_ack_and_trim_segments(tmp_path):
    spool = Spool(tmp_path, segment_bytes=1000, fsync=False)
    _fill(spool, 30)
    assert len(spool.pending) == 30 and spool.next_seq == 30
    segments = sorted(tmp_path.glob("seg-*.log"))
    assert len(segments) > 3
    assert spool.ack(19, [25, 26]) == 22
    assert sorted(spool.pending) == [20, 21, 22, 23, 24, 27, 28, 29]
    assert len(sorted(tmp_path.glob("seg-*.log"))) < len(segments)  # fully acked ones are gone
    spool.close()


def test_restart_resumes_after_spooled_and_acked(tmp_path):
    spool = Spool(tmp_path, fsync=False)
    _fill(spool, 10)
    spool.ack(5)
    spool.close()
    again = Spool(tmp_path, fsync=False)
    assert again.next_seq == 10 and again.acked_through == 5
    assert sorted(again.pending) == [6, 7, 8, 9]
    assert again.pending[7].leaf == "detections" and again.pending[6].leaf == "coverage"
    assert again.pending[8].payload == bytes([8]) * 100
    with pytest.raises(SpoolError):
        again.append(3, "detections", b"x")  # never reuse a seq
    again.ack(9)
    again.close()
    assert not list(tmp_path.glob("seg-*.log"))  # everything acked: only the state is left
    last = Spool(tmp_path, fsync=False)
    assert last.next_seq == 10 and not last.pending


def test_one_publisher_per_spool(tmp_path):
    spool = Spool(tmp_path, fsync=False)
    with pytest.raises(SpoolError, match="in use"):
        Spool(tmp_path, fsync=False)
    spool.close()
    Spool(tmp_path, fsync=False).close()


def test_torn_tail_is_cut_to_the_last_whole_record(tmp_path):
    spool = Spool(tmp_path, fsync=False)
    _fill(spool, 5)
    spool.close()
    segment = sorted(tmp_path.glob("seg-*.log"))[-1]
    data = segment.read_bytes()
    segment.write_bytes(data[:-37])  # a kill in the middle of writing seq 4
    again = Spool(tmp_path, fsync=False)
    assert sorted(again.pending) == [0, 1, 2, 3] and again.next_seq == 4
    assert again.torn_bytes > 0
    again.append(4, "detections", b"regenerated")
    again.close()
    assert sorted(Spool(tmp_path, fsync=False).pending) == [0, 1, 2, 3, 4]


def test_source_keeps_its_seq_base_and_start(tmp_path):
    spool = Spool(tmp_path, fsync=False)
    assert spool.begin_source("a", 100.0) == (0, 100.0)
    _fill(spool, 4)
    spool.close()
    again = Spool(tmp_path, fsync=False)
    assert again.begin_source("a", 999.0) == (0, 100.0)  # same source: same seqs, same start
    assert again.begin_source("b", 5.0) == (4, 5.0)  # another source continues the seq space


def test_in_flight_bytes_follow_sends_and_acks(tmp_path):
    spool = Spool(tmp_path, fsync=False)
    _fill(spool, 4)
    assert spool.in_flight_bytes == 0
    spool.mark_sent(spool.pending[0], 1.0)
    spool.mark_sent(spool.pending[1], 1.0)
    spool.mark_sent(spool.pending[1], 2.0)  # a resend is not more bytes in flight
    assert spool.in_flight_bytes == 200
    assert [i.seq for i in spool.overdue(100.0, 1.0, 10)] == [0, 1]  # never-sent ones wait
    spool.ack(0)
    assert spool.in_flight_bytes == 100 and spool.pending_bytes == 300


def test_bounded_and_overdue_with_backoff(tmp_path):
    spool = Spool(tmp_path, max_bytes=450, fsync=False)
    _fill(spool, 4)
    assert not spool.full() and spool.full(100)
    for item in spool.pending.values():
        item.sent_at, item.attempts = 10.0, 3
    assert spool.overdue(12.0, 1.0, 100) == []  # attempt 3 waits 4 s
    assert len(spool.overdue(14.0, 1.0, 100)) == 4
    assert len(spool.overdue(11.0, 1.0, 2, backoff=False)) == 2


def _source(n: int = 2000) -> pub.Source:
    rng = np.random.default_rng(0)
    t = np.sort(START_T + 32_400 + rng.uniform(0, 3600, n))
    return pub.Source(
        t,
        rng.uniform(-5, 5, n),
        rng.uniform(-1, 1, n),
        ((START_T + 32_400, START_T + 36_000),),
        (-8, 10, -2, 15),
        "test",
    )


def test_plan_covers_every_detection_once_in_ready_order():
    source = _source()
    planned = list(pub.plan(source, 100, 30.0, 300.0))
    ready = [p.ready_t for p in planned]
    assert ready == sorted(ready)
    rows = [(p.lo, p.hi) for p in planned if p.leaf == "detections"]
    assert rows[0][0] == 0 and rows[-1][1] == len(source)
    assert all(a[1] == b[0] for a, b in itertools.pairwise(rows))
    for lo, hi in rows:
        assert hi - lo <= 100
        assert source.t[hi - 1] - source.t[lo] < 30.0
    cover = [(p.t0, p.t1) for p in planned if p.leaf == "coverage"]
    assert cover[0][0] == START_T + 32_400 and cover[-1][1] == START_T + 36_000
    assert all(a[1] == b[0] for a, b in itertools.pairwise(cover))
    assert len(cover) == 12  # one hour cut every 5 minutes


def test_plan_is_deterministic_so_restarts_regenerate_the_same_messages():
    source = _source()
    first = list(pub.encoded(source, pub.plan(source, 100, 30.0, 300.0), "s", "r", "map", 7))
    again = list(
        pub.encoded(source, pub.plan(source, 100, 30.0, 300.0), "s", "r", "map", 7, skip_below=20)
    )
    assert [m[0] for m in first] == list(range(7, 7 + len(first)))
    assert again == first[13:]
    msg = wire.decode(first[0][3])
    assert msg.seq == 7 and msg.robot == "r"


def test_sim_source_splits_the_simulator_between_robots():
    parts = [pub.sim_source(f"robot{i}", 3, 1.0, 7, 9000.0, START_T, "UTC") for i in (1, 2, 3)]
    assert all(len(p) > 1000 for p in parts)
    assert all(p.spans == parts[0].spans for p in parts)
    with pytest.raises(ValueError):
        pub.sim_source("robot4", 3, 1.0, 7, 9000.0, START_T, "UTC")


def test_lincoln_reader_accepts_the_header_and_extra_columns(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text(
        "1495706022.77 2.5404 -0.8932 7.9005 1.1034 WP4\n1495706020.00 1.0 2.0 3.0 4.0 WP1\n"
    )
    t, x, y, header = pub.read_lincoln(plain)
    assert header is None and list(t) == [1495706020.0, 1495706022.77] and x[1] == 2.5404
    headed = tmp_path / "headed.txt"
    headed.write_text("100 200\n-7 11\n-3 16\n150 1.0 2.0 1\n160 3.0 4.0 1\n")
    t, x, y, header = pub.read_lincoln(headed)
    assert header == (100.0, 200.0, -7.0, 11.0, -3.0, 16.0) and list(y) == [2.0, 4.0]
    source = pub.lincoln_source(headed, START_T, "UTC", (-8, 10, -2, 15))
    assert source.spans == ((START_T + 100, START_T + 200),)  # 1970-01-01 midnight -> start
    assert source.area == (-7.0, 11.0, -3.0, 16.0)
    now = pub.lincoln_source(headed, 5000.0, "UTC", (-8, 10, -2, 15), align_midnight=False)
    assert now.t[0] == 5050.0


def test_progress_names_the_replayed_local_day_and_whether_the_robot_watched():
    monday = 1_764_547_200.0  # 2025-12-01 00:00 UTC
    watched = [(monday + 9 * 3600, monday + 18 * 3600)]
    night = pub.replay_position(monday + 3 * 3600, "Europe/London", watched)
    assert night == "replaying Mon 2025-12-01 03:00 GMT, unobserved (the robot is not watching)"
    day = pub.replay_position(monday + 10.5 * 3600, "America/New_York", watched)
    assert day == "replaying Mon 2025-12-01 05:30 EST, watched"
    assert pub.replay_position(monday, "UTC") == "replaying Mon 2025-12-01 00:00 UTC"


def test_progress_lines_carry_the_replay_position(tmp_path):
    lines: list[str] = []
    spool = Spool(tmp_path / "r1")
    publisher = pub.Publisher(
        None, "site1", "r1", spool, pub.PublisherSettings(), lines.append, Verifier(None, "store")
    )
    publisher.progress(0.0)
    assert "replaying" not in lines[-1]  # nothing replayed yet
    publisher.tz, publisher.watched = "UTC", [(0.0, 3600.0)]
    publisher.replay_t = 7200.0
    publisher.progress(1.0)
    assert lines[-1].endswith(
        "0 detections/s; replaying Thu 1970-01-01 02:00 UTC, unobserved (the robot is not watching)"
    )
    spool.close()
