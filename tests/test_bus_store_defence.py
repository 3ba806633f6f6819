"""The store as an attacker and an unlucky operator meet it, with real processes over loopback:
damaged shards, a second store after the lock file is deleted, puts that skip ingest, and one
live-stamped batch during a backfill replay."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh
from bus_stack import (
    REPO,
    SITE,
    START_T,
    assert_exactly_once,
    expected_detections,
    stored_detections,
    wait_until,
)

from whyte.core import keys
from whyte.formats import wire
from whyte.formats.dead_letters import read_dead_letters
from whyte.ingest.publisher import sim_source
from whyte.store.engine import ShardStore
from whyte.store.framing import FRAME, scan_file
from whyte.store.reader import ShardReader

pytestmark = pytest.mark.bus

STACK_SETTINGS = {"store": {"close_idle_s": 10.0}}
T0 = START_T + 2 * 86_400 + 10 * 3600  # Wednesday 2026-03-04 10:00 UTC
DAY = "2026-03-04"


def status(session: zenoh.Session, process: str = "store", ident: str = "store") -> dict:
    for reply in session.get(keys.status(SITE, process, ident), timeout=5.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError(f"no status from {process}/{ident}")


def whyte_store(stack, *argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "whyte.store", *argv, "--config", str(stack.config)],
        cwd=REPO,
        env=stack.env,
        capture_output=True,
        text=True,
        timeout=60,
    )


def batch(seq: int, t0: float = T0, n: int = 50, robot: str = "robot1") -> wire.DetectionBatch:
    rng = np.random.default_rng(seq)
    t = t0 + np.sort(rng.uniform(0, 60, n))
    return wire.DetectionBatch(
        SITE, robot, "map", seq, t, rng.uniform(-8, 10, n), rng.uniform(-2, 15, n)
    )


# -- 1. corruption is never silent and never erased ------------------------------------------


def damage(shard: Path, where: str) -> int:
    """Damage a shard of six records (after its header); how many records stay readable."""
    scan, fd = scan_file(shard)
    os.close(fd)
    raw = bytearray(shard.read_bytes())
    if where == "start":  # the reproduction of the issue: 4 KB of zeros at the start
        raw[:4096] = bytes(4096)
        readable = sum(off >= 4096 for off, _ in scan.records[1:])
    elif where == "middle":
        off, length = scan.records[3]
        raw[off + FRAME.size + length // 2] ^= 0x40
        readable = 5
    elif where == "end":
        off, length = scan.records[-1]
        raw[off + FRAME.size + length - 2] ^= 0x01
        readable = 5
    else:
        raw = bytearray(bytes(range(256)) * 40)
        readable = 0
    shard.write_bytes(bytes(raw))
    return readable


@pytest.mark.parametrize("where", ["start", "middle", "end", "garbage"])
def test_a_damaged_shard_is_quarantined_reported_and_repaired(stack, where):
    data = stack.root / "data"
    with ShardStore(data, SITE, "UTC") as shards:
        for seq in range(6):
            shards.append(batch(seq))
            shards.flush()
    shard = data / SITE / f"{DAY}.shard"
    original = shard.read_bytes()
    readable = damage(shard, where)
    damaged = shard.read_bytes()
    stack.router()
    store = stack.store()
    log = store.log()
    assert "ERROR: shard of 2026-03-04 is damaged and quarantined" in log, log
    assert "torn bytes cut 0" in log  # damage is not passed off as a torn tail
    with zenoh.open(stack.client_config()) as session:
        state = status(session)
    (entry,) = state["quarantined"]
    assert entry["day"] == DAY and entry["findings"], state
    assert state["shard"]["quarantined"] == 1 and state["days"] == 0
    assert Path(entry["path"]).read_bytes() == damaged  # moved whole, not rewritten
    listing = whyte_store(stack, "ls")
    assert listing.returncode == 1 and "QUARANTINED 2026-03-04" in listing.stderr
    assert whyte_store(stack, "verify").returncode == 1
    refused = whyte_store(stack, "repair")  # the store holds the directory
    assert refused.returncode == 2 and "in use by another store" in refused.stderr
    assert stack.procs["store"].terminate() == 0

    repaired = whyte_store(stack, "repair")
    assert repaired.returncode == 0, repaired.stderr
    assert f"kept {readable} records ({readable * 50} detections)" in repaired.stdout
    assert "could not read" in repaired.stdout
    check = whyte_store(stack, "verify")
    assert check.returncode == 0, check.stdout + check.stderr
    assert whyte_store(stack, "ls").returncode == 0
    kept = ShardReader(data, SITE).days() if readable else []
    assert sum(d.detections for d in kept) == readable * 50
    assert (data / SITE / "quarantine" / "repaired" / Path(entry["path"]).name).read_bytes() == (
        damaged
    )
    assert original != damaged


# -- 2. one store per data directory -----------------------------------------------------------


def test_deleting_the_lock_file_does_not_let_a_second_store_in(stack):
    stack.router()
    first = stack.store()
    stack.ingest()
    (stack.root / "data" / SITE / ".lock").unlink()
    second = stack.start(
        "store2", "-m", "whyte.store", "serve", "--config", str(stack.config), "--set",
        "store.ident=store2",
    )  # fmt: skip
    assert second.wait(30) == 2
    lines = second.log().strip().splitlines()
    assert len(lines) == 1 and "in use by another store" in lines[0], lines
    assert "Traceback" not in second.log()
    pub = stack.publisher("robot1")
    assert pub.wait(60) == 0, stack.logs()
    assert first.alive() and first.terminate() == 0
    assert_exactly_once(expected_detections(["robot1"]), stored_detections(stack.root / "data"))


# -- 3. the store re-validates: valid/* is no trust boundary ------------------------------------


def test_puts_that_skip_ingest_are_refused_counted_and_dead_lettered(stack):
    stack.router()
    stack.store()
    stack.ingest()
    pub = stack.publisher("robot1")
    assert pub.wait(60) == 0, stack.logs()
    nan_x, huge_y = batch(900_001), batch(900_002)
    nan_x.x[3] = np.nan
    huge_y.y[0] = 1e300
    year_2099 = batch(900_003, t0=4_070_908_800.0)  # 2099-01-01
    bad = [nan_x, huge_y, year_2099]
    with zenoh.open(stack.client_config()) as session:
        for msg in bad:
            session.put(
                keys.valid(SITE, "robot1", "detections"),
                wire.encode(msg),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        state = wait_until(  # the dead letter is counted once written, after the refusal
            lambda: (s := status(session))["refused"] >= 3 and s["dead_letters"] >= 3 and s,
            20,
            "3 refusals, dead-lettered",
            stack.logs,
        )
        ingest = status(session, "ingest", "ingest")
    assert state["refused"] == 3 and state["refused_detections"] == 150, state
    assert state["dead_letters"] == 3 and state["invalid"] == 0
    assert ingest["rejected"] == 0  # they never went through ingest
    letters = list(read_dead_letters(stack.root / "store-dead"))
    reasons = sorted(letter.reason for letter in letters)
    assert len(letters) == 3 and [letter.seq for letter in letters] == [
        900_001,
        900_002,
        900_003,
    ]
    assert any("x[3] is not finite" in r for r in reasons), reasons
    assert any("outside the site bounds" in r for r in reasons), reasons
    assert any("in the future" in r for r in reasons), reasons
    assert stack.procs["store"].terminate() == 0
    assert not list((stack.root / "data" / SITE).glob("2099-*"))
    assert_exactly_once(expected_detections(["robot1"]), stored_detections(stack.root / "data"))
    log = stack.procs["store"].log()
    assert "refused message 1 (robot robot1, seq 900001)" in log


# -- 4. event time is a robust watermark ---------------------------------------------------------


def test_a_live_stamped_batch_during_a_backfill_closes_no_day_early(stack):
    days, per_day = 3.0, 3000.0
    stack.router()
    stack.store()
    stack.ingest()
    closed: list[str] = []
    with zenoh.open(stack.client_config()) as session:
        sub = session.declare_subscriber(
            keys.all_days_closed(SITE), lambda s: closed.append(str(s.key_expr).split("/")[-2])
        )
        pubs = [
            stack.publisher(robot, robots=2, per_day=per_day, days=days, speed=30_000.0)
            for robot in ("robot1", "robot2")
        ]
        wait_until(lambda: status(session)["stored"] > 0, 30, "the replay to begin", stack.logs)
        now = time.time()
        live = batch(10**6, t0=now - 120.0, n=20)  # one batch stamped now, mid-replay
        session.put(
            keys.detections(SITE, "robot1"),
            wire.encode(live),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        for pub in pubs:
            assert pub.wait(120) == 0, stack.logs()
        replayed = ["2026-03-02", "2026-03-03", "2026-03-04"]
        wait_until(lambda: set(replayed) <= set(closed), 60, "every replayed day to close",
                   stack.logs)  # fmt: skip
        state = status(session)
        listing = {d["day"]: d for d in _days(session)}
        sub.undeclare()
    assert Counter(closed) == dict.fromkeys(replayed, 1), closed  # each day closed once
    assert state["shard"]["late_records"] == 0, state  # nothing arrived after its day closed
    assert state["shard"]["days_closed_idle"] <= 1  # the watermark closed the replay's days
    expected = {}
    for robot in ("robot1", "robot2"):
        source = sim_source(robot, 2, days, 7, per_day, START_T, "UTC")
        for day, count in Counter(
            time.strftime("%Y-%m-%d", time.gmtime(t)) for t in source.t
        ).items():
            expected[day] = expected.get(day, 0) + count
    today = time.strftime("%Y-%m-%d", time.gmtime(live.t.min()))
    for day in replayed:
        assert listing[day]["closed"] and listing[day]["detections"] == expected.get(day, 0), day
    assert listing[today]["detections"] == 20 and not listing[today]["closed"]
    published = sum(expected.values()) + len(live)
    assert state["stored_detections"] == published, (state, published)


def _days(session: zenoh.Session) -> list[dict]:
    import msgpack

    for reply in session.get(keys.shards(SITE), timeout=5.0):
        if reply.ok is not None:
            return msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)["days"]
    raise AssertionError("no shard listing")
