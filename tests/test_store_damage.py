"""Damage is never silent and never erased: quarantine, repair, torn tails, the directory lock,
and day closing on a robust watermark (the engine, no bus)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from test_shard import T0, batch, batch_rows, rows

from whyte.store.cli import main
from whyte.store.engine import ShardStore
from whyte.store.errors import StoreError
from whyte.store.framing import FRAME, scan_file
from whyte.store.reader import ShardReader
from whyte.store.repair import repair
from whyte.store.sync import SyncPolicy
from whyte.store.watermarks import Watermarks

MANUAL = SyncPolicy(every_records=10**9, every_bytes=10**12, every_s=1e9, fsync=False)
DAY = "2026-03-04"


def store(root: Path, **kw) -> ShardStore:
    return ShardStore(root, "s1", "UTC", MANUAL, wall_clock=lambda: T0, **kw)


def written(root: Path, count: int = 6) -> Path:
    with store(root) as s:
        for seq in range(count):
            s.append(batch(seq))
            s.flush()
    return root / "s1" / f"{DAY}.shard"


def damage(shard: Path, where: str) -> tuple[bytes, set[int]]:
    """Damage a shard of six 50-detection records; the seqs it makes unreadable."""
    scan, fd = scan_file(shard)
    os.close(fd)
    raw = bytearray(shard.read_bytes())
    if where == "start":  # 4 KB of zeros over the header and the first records
        raw[:4096] = bytes(4096)
        lost = {seq for seq, (off, _) in enumerate(scan.records[1:]) if off < 4096}
    elif where == "middle":
        off, length = scan.records[3]  # seq 2
        raw[off + FRAME.size + length // 2] ^= 0x40
        lost = {2}
    elif where == "end":  # a whole last record whose checksum fails: not a torn write
        off, length = scan.records[-1]
        raw[off + FRAME.size + length - 2] ^= 0x01
        lost = {5}
    else:
        raw = bytearray(bytes(range(256)) * 40)  # no record at all
        lost = set(range(6))
    shard.write_bytes(bytes(raw))
    return bytes(raw), lost


def cli(*argv: str, root: Path) -> tuple[int, str]:
    import io

    out = io.StringIO()
    code = main([*argv, "--data-dir", str(root), "--site", "s1", "--set", "site.tz=UTC"], out=out)
    return code, out.getvalue()


@pytest.mark.parametrize("where", ["start", "middle", "end", "garbage"])
def test_damage_is_quarantined_reported_and_repaired_keeping_every_readable_record(
    tmp_path, capsys, where
):
    shard = written(tmp_path)
    raw, lost = damage(shard, where)
    assert lost  # the test damages something
    assert cli("ls", root=tmp_path)[0] == 1  # damage before the store even ran
    assert "DAMAGED 2026-03-04" in capsys.readouterr().err
    with store(tmp_path) as s:
        assert s.counters["quarantined"] == 1 and s.days() == []
        assert s.counters["torn_bytes_truncated"] == 0  # damage is not a torn tail
        (entry,) = s.quarantined
        assert entry.findings  # each skipped range is named
        kept = set(range(6)) - lost
        assert {q for q in range(6) if s.ack("r1").covers(q)} == kept
        for seq in sorted(lost):  # the robots' replays of what was lost go to a new shard
            assert s.append(batch(seq))
    assert not shard.with_name(shard.name + ".tmp").exists()
    assert Path(entry.path).read_bytes() == raw  # moved whole, byte for byte
    code, text = cli("verify", "--json", root=tmp_path)
    report = json.loads(text)
    assert code == 1 and not report["ok"] and report["quarantined"][0]["day"] == DAY
    assert cli("ls", root=tmp_path)[0] == 1
    assert "QUARANTINED 2026-03-04" in capsys.readouterr().err

    code, text = cli("repair", root=tmp_path)
    assert code == 0 and "could not read" in text, text
    assert repair(tmp_path, "s1", "UTC", T0) == []  # nothing left to repair
    assert not Path(entry.path).exists()
    assert (tmp_path / "s1" / "quarantine" / "repaired" / Path(entry.path).name).read_bytes() == raw
    assert cli("verify", root=tmp_path)[0] == 0 and cli("ls", root=tmp_path)[0] == 0
    data = ShardReader(tmp_path, "s1").read_day(DAY)
    assert rows(data) == batch_rows(*(batch(q) for q in range(6)))  # every record exactly once
    assert len(data) == 300
    with store(tmp_path) as s:
        assert s.quarantined == [] and s.ack("r1").stored_through == 5


def test_repair_says_what_it_kept_and_could_not_read(tmp_path):
    shard = written(tmp_path)
    damage(shard, "middle")
    store(tmp_path).close()
    (report,) = repair(tmp_path, "s1", "UTC", T0)
    assert report.kept_records == 5 and report.kept_detections == 250
    assert report.live_records == 0 and report.duplicates == 0
    assert any("not a valid record" in line for line in report.unreadable)
    data = ShardReader(tmp_path, "s1").read_day(DAY)
    assert rows(data) == batch_rows(*(batch(q) for q in (0, 1, 3, 4, 5)))


def test_repair_refuses_while_a_store_holds_the_directory(tmp_path):
    written(tmp_path)
    with store(tmp_path), pytest.raises(StoreError, match="in use"):
        repair(tmp_path, "s1", "UTC", T0)


def test_a_torn_tail_stays_the_quiet_recovery(tmp_path):
    shard = written(tmp_path)
    os.truncate(shard, shard.stat().st_size - 9)  # the last record cut short by a crash
    assert cli("ls", root=tmp_path)[0] == 0
    with store(tmp_path) as s:
        assert s.counters["quarantined"] == 0 and s.counters["torn_bytes_truncated"] > 0
        assert len(s.read_day(DAY)) == 250
    assert ShardReader(tmp_path, "s1").quarantined() == []


def test_a_file_holding_only_a_torn_first_record_is_a_crash_not_damage(tmp_path):
    shard = written(tmp_path)
    scan, fd = scan_file(shard)
    os.close(fd)
    os.truncate(shard, scan.records[0][1] // 2)  # inside the header
    with store(tmp_path) as s:
        assert s.counters["quarantined"] == 0 and s.days() == []


def test_deleting_the_lock_file_does_not_let_a_second_store_in(tmp_path):
    with store(tmp_path) as s:
        (tmp_path / "s1" / ".lock").unlink()
        with pytest.raises(StoreError, match="in use by another store"):
            store(tmp_path)
        s.append(batch(0))
    with store(tmp_path) as again:  # released on close
        assert again.ack("r1").stored_through == 0


def test_one_stray_batch_does_not_move_the_watermark():
    marks = Watermarks(0.5)
    assert marks.site() is None
    for seq, t in enumerate((10.0, 20.0, 30.0)):
        marks.note("a", seq, t)
        marks.note("b", seq, t + 1)
    assert marks.site() == 20.0  # both robots: the lower of their second-latest times
    marks.note("a", 3, 1e9)  # one batch stamped far ahead
    assert marks.robot("a") == 30.0 and marks.site() == 21.0
    marks.note("b", 10**6, 1e9)  # "now" with a seq of its own: beyond a gap, not counted
    marks.note("b", 10**6 + 1, 1e9)
    assert marks.robot("b") == 21.0 and marks.site() == 21.0
    marks.note("b", 4, 40.0)  # out of order: waits for seq 3
    assert marks.robot("b") == 21.0
    marks.note("b", 3, None)  # a rejected seq (no event time) closes the gap
    assert marks.robot("b") == 31.0 and marks.site() == 30.0
    marks.note("c", 0, 1e9)  # a third robot with one message: no watermark yet
    assert marks.robot("c") == float("-inf") and marks.site() == 30.0
    with pytest.raises(ValueError, match="quorum"):
        Watermarks(1.0)


def test_a_lone_day_closes_when_every_robot_that_watched_it_has_left(tmp_path):
    wall = {"now": T0 + 86_400}  # the replayed day (it holds T0) is over
    with ShardStore(
        tmp_path, "s1", "UTC", MANUAL, grace_s=3600.0, wall_clock=lambda: wall["now"]
    ) as s:
        for robot in ("r1", "r2"):
            s.robot_alive(robot, joined=True)
            s.append(batch(0, robot=robot))
        assert s.close_due() == []  # no next day: the watermark never passes it
        (waiting,) = s.open_days()
        assert waiting["day"] == DAY and waiting["robots_connected"] == ["r1", "r2"]
        s.robot_alive("r1", joined=False)  # r1's publisher exited: everything acked
        assert s.close_due() == [] and s.open_days()[0]["robots_connected"] == ["r2"]
        s.robot_alive("r2", joined=False)
        assert s.close_due() == [DAY] and s.open_days() == []
        assert s.counters["days_closed_watchers_left"] == 1
        s.robot_alive("r1", joined=True)  # back, with today's data: today waits for it
        wall["now"] = T0 + 2 * 86_400
        s.append(batch(1, robot="r1", start=T0 + 86_400))
        s.robot_alive("r1", joined=False)
        s.robot_alive("r1", joined=True)
        assert s.close_due() == []


def test_days_close_on_the_quorum_watermark_and_by_wall_time_when_idle(tmp_path):
    wall = {"now": T0}
    with ShardStore(
        tmp_path, "s1", "UTC", MANUAL, grace_s=60.0, wall_clock=lambda: wall["now"], idle_s=300.0
    ) as s:
        for seq in range(3):
            s.append(batch(seq, robot="r1"))
            s.append(batch(seq, robot="r2"))
        s.append(batch(3, robot="r1", start=T0 + 2 * 86_400))  # one batch two days on
        assert s.close_due() == []  # the day holding T0 stays open
        for seq in (3, 4):
            s.append(batch(seq, robot="r2", start=T0 + 86_400))
            s.append(batch(seq + 1, robot="r1", start=T0 + 86_400 + 120))
        assert s.close_due() == [DAY]  # both robots are past it
        wall["now"] = T0 + 3 * 86_400  # later: past days close by wall time once idle
        s.append(batch(5, robot="r2", start=T0 + 2 * 86_400))  # 03-06 just got a record
        assert s.close_due() == ["2026-03-05"]
        wall["now"] += 300.0
        assert s.close_due() == ["2026-03-06"]
        assert s.counters["days_closed_idle"] == 2


# -- a closed day carries its integrity record (issue 18, point 5) ---------------------------
def closed_day(root: Path, count: int = 6) -> Path:
    """A day of `count` 50-detection records, closed and compacted (and the store stopped)."""
    shard = written(root, count)
    with store(root) as s:
        assert s.close_days_before(T0 + 2 * 86_400) == [DAY]
    return shard


def cut_out_record(shard: Path, index: int) -> None:
    """Remove one whole record (its framing intact around it): no checksum can see it."""
    scan, fd = scan_file(shard)
    os.close(fd)
    off, length = scan.records[index]
    raw = shard.read_bytes()
    shard.write_bytes(raw[:off] + raw[off + FRAME.size + length :])


@pytest.mark.parametrize("cut", ["half", "record boundary", "middle record"])
def test_a_closed_day_cut_short_is_quarantined_whole_not_taken_for_a_torn_tail(
    tmp_path, capsys, cut
):
    shard = closed_day(tmp_path)
    size = shard.stat().st_size
    scan, fd = scan_file(shard)
    os.close(fd)
    if cut == "half":  # truncate -s 50%: mid-record, what a crash's torn tail looks like
        os.truncate(shard, size // 2)
    elif cut == "record boundary":  # the last two records gone, exactly
        os.truncate(shard, scan.records[-2][0])
    else:
        cut_out_record(shard, 3)
    damaged = shard.read_bytes()
    assert cli("ls", root=tmp_path)[0] == 1
    err = capsys.readouterr().err
    assert "DAMAGED 2026-03-04" in err and "closed day cut short" in err, err
    with store(tmp_path) as s:
        assert s.counters["torn_bytes_truncated"] == 0  # not cut as a crash's torn tail
        assert s.counters["quarantined"] == 1 and s.days() == []
        assert [q.day for q in s.quarantined] == [DAY]
        copy = Path(s.quarantined[0].path)
    assert not shard.exists() and copy.read_bytes() == damaged  # moved whole
    code, out = cli("verify", root=tmp_path)
    assert code == 1 and "quarantined" in out + capsys.readouterr().err
    with store(tmp_path) as s:  # still reported on every later start, until repaired
        assert [q.day for q in s.quarantined] == [DAY]


def test_a_closed_day_whose_records_were_swapped_fails_its_digest(tmp_path, capsys):
    shard = closed_day(tmp_path)
    scan, fd = scan_file(shard)
    os.close(fd)
    raw = shard.read_bytes()
    (a, la), (b, lb) = scan.records[1], scan.records[2]
    first, second = raw[a : a + FRAME.size + la], raw[b : b + FRAME.size + lb]
    shard.write_bytes(raw[:a] + second + first + raw[b + FRAME.size + lb :])  # same bytes, count
    assert cli("ls", root=tmp_path)[0] == 1
    assert "do not match the digest written at close" in capsys.readouterr().err
    with store(tmp_path) as s:
        assert s.counters["quarantined"] == 1


def test_a_closed_day_keeps_taking_late_records_and_a_torn_late_one_is_still_cut(tmp_path):
    shard = closed_day(tmp_path)
    with store(tmp_path) as s:
        s.append(batch(100))  # a late record, appended after the integrity record's ones
        s.flush()
    os.truncate(shard, shard.stat().st_size - 9)  # a crash mid-way through the late one
    with store(tmp_path) as s:
        assert s.counters["quarantined"] == 0 and s.counters["torn_bytes_truncated"] > 0
        assert [d.day for d in s.days()] == [DAY]
