"""The robot-key messages: schema names, acks, speed, and the reason of each malformed field
(round trips and fuzzing of every format: tests/test_formats_contract.py)."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
from hypothesis import strategies as st

from whyte.formats.wire import (
    ACK_SCHEMA,
    COVERAGE_SCHEMA,
    DETECTIONS_SCHEMA,
    Ack,
    CoverageReport,
    DetectionBatch,
    WireError,
    decode,
    encode,
    schema_of,
)

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
names = st.text(min_size=1, max_size=20)
seqs = st.integers(0, 2**63 - 1)


def batch(n: int = 1000, seed: int = 0, confidence: bool = False) -> DetectionBatch:
    rng = np.random.default_rng(seed)
    return DetectionBatch(
        "site1",
        "robot1",
        "map",
        7,
        1.7e9 + np.sort(rng.uniform(0, 60, n)),
        rng.uniform(-8, 10, n),
        rng.uniform(-2, 15, n),
        rng.uniform(0, 1, n) if confidence else None,
    )


def test_schema_names():
    assert schema_of(batch(3)) == DETECTIONS_SCHEMA == "whyte/detections/1"
    assert schema_of(CoverageReport("s", "r", 0, 0, 1, (0, 1, 0, 1))) == COVERAGE_SCHEMA
    assert schema_of(Ack("s", "r", -1)) == ACK_SCHEMA == "whyte/ack/1"
    assert msgpack.unpackb(encode(batch(3)))["schema"] == DETECTIONS_SCHEMA


def test_ack_covers():
    ack = Ack("s", "r", 4, [6, 9])
    assert [s for s in range(11) if ack.covers(s)] == [0, 1, 2, 3, 4, 6, 9]


def test_thousand_detections_well_under_a_millisecond():
    msg = batch(1000, confidence=True)
    data = encode(msg)
    assert len(data) < 1000 * 33 + 200
    rounds = 300
    start = time.perf_counter()
    for _ in range(rounds):
        decode(encode(msg))
    per_round_s = (time.perf_counter() - start) / rounds
    assert per_round_s < 0.5e-3, per_round_s


def mutate(msg_bytes: bytes, **changes) -> bytes:
    head = msgpack.unpackb(msg_bytes)
    head.update(changes)
    return msgpack.packb({k: v for k, v in head.items() if v is not ...}, use_bin_type=True)


@pytest.mark.parametrize(
    "changes, words",
    [
        ({"schema": "whyte/detections/2"}, "unsupported version"),
        ({"schema": "whyte/other/1"}, "unknown schema"),
        ({"schema": ...}, "missing schema"),
        ({"n": 999}, "expected"),
        ({"t": [1.0, 2.0]}, "must be bin"),
        ({"seq": -1}, "seq"),
        ({"seq": True}, "seq"),
        ({"seq": 1.5}, "seq"),
        ({"robot": 5}, "robot"),
        ({"site": ""}, "site"),
        ({"extra": 1}, "unexpected fields"),
    ],
)
def test_malformed_detections(changes, words):
    with pytest.raises(WireError, match=words) as info:
        decode(mutate(encode(batch(10)), **changes))
    if "seq" not in changes:
        assert info.value.seq == 7  # the id is reported whenever it could be read


def test_limits_and_types():
    with pytest.raises(WireError, match="exceeds"):
        decode(encode(batch(1000)), max_bytes=1000)
    with pytest.raises(WireError, match="expected bytes"):
        decode("not bytes")  # type: ignore[arg-type]
    with pytest.raises(WireError, match="map"):
        decode(msgpack.packb([1, 2, 3]))
    with pytest.raises(WireError):
        decode(msgpack.packb({1: 2}))  # non-string key: strict_map_key
    with pytest.raises(WireError):
        decode(encode(batch(5)) + b"\x00")  # trailing bytes
    huge = msgpack.packb({"schema": DETECTIONS_SCHEMA, "n": 10**9, "t": b""})
    with pytest.raises(WireError):
        decode(huge)


def test_encode_rejects_ragged_columns():
    with pytest.raises(WireError, match="shape"):
        encode(DetectionBatch("s", "r", "map", 0, np.zeros(3), np.zeros(2), np.zeros(3)))
    with pytest.raises(WireError, match="version"):
        encode(DetectionBatch("s", "r", "map", 0, [], [], [], version=9))
