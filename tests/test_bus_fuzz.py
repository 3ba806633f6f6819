"""Bad input over the bus: counted, dead-lettered, good data unaffected, processes alive.

While robot1's real publisher streams, the test (a zenoh client of the same
router) puts malformed and invalid messages on robot1's own keys: random
bytes, unknown schema and version, wrong types, NaN and infinity, a huge
batch, an oversized payload, out-of-bounds and future detections, an inverted
coverage span, an ack and another robot's payload on robot1's key, and a
duplicated good batch.
"""

from __future__ import annotations

import json
import time

import msgpack
import numpy as np
import pytest
import zenoh
from bus_stack import (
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

pytestmark = pytest.mark.bus

BASE = 10**6  # seqs of the well-formed bad messages: far above robot1's own


def _batch(seq: int, n: int = 5, **columns: np.ndarray) -> wire.DetectionBatch:
    rng = np.random.default_rng(seq)
    cols = {
        "t": START_T + 40_000 + rng.uniform(0, 60, n),
        "x": rng.uniform(-3, 3, n),
        "y": rng.uniform(-1, 1, n),
    }
    cols.update(columns)
    return wire.DetectionBatch(SITE, "robot1", "map", seq, **cols)


def bad_messages() -> list[tuple[str, bytes]]:
    """(leaf, payload) of messages ingest must reject."""
    rng = np.random.default_rng(3)
    bad: list[tuple[str, bytes]] = []
    for size in (0, 1, 7, 64, 300, 2000):  # random bytes
        bad.append(("detections", rng.bytes(size)))
    good = msgpack.unpackb(wire.encode(_batch(BASE)), raw=False)
    for change in (
        {"schema": "whyte/detections/9"},
        {"schema": "whyte/detects/1"},
        {"seq": "7"},
        {"t": [1.0, 2.0, 3.0, 4.0, 5.0]},
        {"site": 5},
        {"n": 6},
        {"extra": 1},
    ):
        bad.append(("detections", msgpack.packb({**good, **change}, use_bin_type=True)))
    bad.append(("detections", msgpack.packb([1, 2, 3])))
    bad.append(("detections", wire.encode(_batch(BASE + 1, x=np.array([0, np.nan, 1, 2, 3.0])))))
    bad.append(("detections", wire.encode(_batch(BASE + 2, t=np.full(5, np.inf)))))
    bad.append(("detections", wire.encode(_batch(BASE + 3, x=np.full(5, 1000.0)))))
    bad.append(("detections", wire.encode(_batch(BASE + 4, t=np.full(5, time.time() + 864_000)))))
    huge = 150_000  # more than ingest.max_batch (100 000), less than ingest.max_bytes
    bad.append(
        (
            "detections",
            wire.encode(
                _batch(
                    BASE + 5,
                    n=huge,
                    t=np.full(huge, START_T + 1e4),
                    x=np.zeros(huge),
                    y=np.zeros(huge),
                )
            ),
        )
    )
    bad.append(
        ("detections", msgpack.packb({**good, "t": b"\0" * (5 << 20)}, use_bin_type=True))
    )  # over ingest.max_bytes
    bad.append(
        (
            "coverage",
            wire.encode(
                wire.CoverageReport(
                    SITE, "robot1", BASE + 6, START_T + 9e4, START_T + 8e4, (-8, 10, -2, 15)
                )
            ),
        )
    )
    bad.append(
        (
            "detections",
            wire.encode(
                wire.CoverageReport(
                    SITE, "robot1", BASE + 7, START_T + 8e4, START_T + 9e4, (-8, 10, -2, 15)
                )
            ),
        )
    )
    bad.append(("detections", wire.encode(wire.Ack(SITE, "robot1", 3))))
    other = _batch(BASE + 8)
    bad.append(
        (
            "detections",
            wire.encode(
                wire.DetectionBatch(SITE, "robot2", "map", BASE + 8, other.t, other.x, other.y)
            ),
        )
    )
    bad.append(
        (
            "detections",
            wire.encode(
                wire.DetectionBatch(
                    "elsewhere", "robot1", "map", BASE + 9, other.t, other.x, other.y
                )
            ),
        )
    )
    return bad


def _first_good_message() -> bytes:
    """robot1's seq-0 message exactly as its publisher encodes it (the plan is deterministic)."""
    from whyte.ingest import publisher as pub

    source = pub.sim_source("robot1", 3, 1.0, 7, 9000.0, START_T, "UTC")
    planned = pub.plan(source, 1000, 60.0, 300.0)
    seq, _, leaf, payload, _ = next(pub.encoded(source, planned, SITE, "robot1", "map", 0))
    assert seq == 0 and leaf == "detections"
    return payload


def _status(session: zenoh.Session, process: str, ident: str) -> dict:
    for reply in session.get(keys.status(SITE, process, ident), timeout=5.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError(f"no status from {process}/{ident}")


def test_fuzzing_over_the_bus(stack):
    stack.router()
    stack.store()
    stack.ingest()
    pub = stack.publisher("robot1", "--speed", "6000")
    bad = bad_messages()
    good = _first_good_message()
    with zenoh.open(stack.client_config()) as session:
        wait_until(
            lambda: (
                " acked 0," not in (pub.log().splitlines() or [" acked 0,"])[-1]
                and "acked" in pub.log()
            ),
            20,
            "robot1 to get acks",
            stack.logs,
        )
        block = zenoh.CongestionControl.BLOCK
        for i, (leaf, payload) in enumerate(bad):
            key = (
                keys.detections(SITE, "robot1")
                if leaf == "detections"
                else keys.coverage(SITE, "robot1")
            )
            session.put(key, payload, congestion_control=block)
            if i % 3 == 0:
                session.put(keys.detections(SITE, "robot1"), good, congestion_control=block)
            time.sleep(0.02)  # interleaved with robot1's own batches
        assert pub.wait(60) == 0, stack.logs()
        ingest = wait_until(
            lambda: (s := _status(session, "ingest", "ingest"))["rejected"] >= len(bad) and s,
            20,
            "ingest to count every bad message",
            stack.logs,
        )
        store = _status(session, "store", "store")
    assert ingest["rejected"] == len(bad), ingest
    assert ingest["duplicates"] >= 1, ingest  # the replayed good batch (same tag) was dropped
    assert ingest["callback_errors"] == 0
    assert store["invalid"] == 0, store
    assert store["duplicates"] >= 1, store  # the first replay of seq 0 reached the store
    assert store["tombstones"] == ingest["tombstones"] > 0, (store, ingest)
    letters = list(read_dead_letters(stack.root / "dead"))
    assert len(letters) == len(bad)
    assert all(letter.reason for letter in letters)
    for name in ("router", "ingest", "store"):
        assert stack.procs[name].alive(), f"{name} died\n{stack.procs[name].log()[-3000:]}"
        assert stack.procs[name].terminate(10) == 0
    assert_exactly_once(expected_detections(["robot1"]), stored_detections(stack.root / "data"))
    log = stack.procs["ingest"].log()
    assert f"robot=robot1 seq={BASE + 1}: x[1] is not finite" in log  # one line per rejection
    oob = [d for d in letters if d.seq == BASE + 3]
    assert len(oob) == 1 and "outside the site bounds" in oob[0].reason
    assert oob[0].robot == "robot1" and oob[0].key == keys.detections(SITE, "robot1")
