"""Validation: every kind of bad input becomes Rejected naming robot and seq; dead letters."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from whyte.formats.dead_letters import DeadLetters, read_dead_letters
from whyte.formats.validation import Limits, Rejected, validate
from whyte.formats.wire import Ack, CoverageReport, DetectionBatch, encode

NOW = 1.8e9
LIMITS = Limits(
    bounds=(-8.0, 10.0, -2.0, 15.0),
    max_future_s=60.0,
    max_past_s=86_400.0,
    max_batch=5000,
    max_bytes=1 << 20,
    max_span_s=3600.0,
)


def batch(n=100, seq=3, robot="robot1", site="site1", **columns) -> DetectionBatch:
    rng = np.random.default_rng(seq)
    values = {
        "t": NOW - rng.uniform(0, 100, n),
        "x": rng.uniform(-8, 10, n),
        "y": rng.uniform(-2, 15, n),
        "confidence": None,
    }
    values.update(columns)
    return DetectionBatch(site, robot, "map", seq, **values)


def coverage(**fields) -> CoverageReport:
    values = {
        "site": "site1",
        "robot": "robot1",
        "seq": 4,
        "t0": NOW - 60,
        "t1": NOW,
        "area": (-8.0, 10.0, -2.0, 15.0),
    }
    values.update(fields)
    return CoverageReport(**values)


def test_good_messages_pass():
    msg = batch()
    assert validate(encode(msg), "site1", LIMITS, NOW, robot="robot1") == msg
    assert validate(encode(coverage()), "site1", LIMITS, NOW) == coverage()
    assert len(validate(encode(batch(0)), "site1", LIMITS, NOW)) == 0


def reject(data: bytes, **kwargs) -> Rejected:
    with pytest.raises(Rejected) as info:
        validate(data, "site1", LIMITS, NOW, **kwargs)
    return info.value


def test_bad_detections_name_robot_and_seq():
    cases = {
        "not finite": batch(x=np.full(100, np.nan)),
        "outside the site": batch(y=np.full(100, 99.0)),
        "future": batch(t=np.full(100, NOW + 3600)),
        "past": batch(t=np.full(100, NOW - 10 * 86_400)),
        "exceeds the limit": batch(6000),
        "not this site": batch(site="elsewhere"),
        "confidence": batch(confidence=np.full(100, 2.0)),
    }
    for words, msg in cases.items():
        error = reject(encode(msg))
        assert words in error.reason, (words, error.reason)
        assert (error.robot, error.seq) == ("robot1", 3)
    inf = reject(encode(batch(t=np.full(100, np.inf))))
    assert "not finite" in inf.reason


def test_bad_identity():
    assert "differs from key robot" in reject(encode(batch()), robot="robot2").reason
    bad_name = reject(encode(batch(robot="a/b")))
    assert "robot must be" in bad_name.reason and bad_name.seq == 3
    assert "ack" in reject(encode(Ack("site1", "robot1", 3))).reason


def test_bad_coverage():
    cases = {
        "not before": coverage(t0=NOW, t1=NOW - 1),
        "exceeds": coverage(t0=NOW - 7200),
        "empty or inverted": coverage(area=(1.0, 0.0, 0.0, 1.0)),
        "does not meet": coverage(area=(50.0, 60.0, 0.0, 1.0)),
        "non-finite": coverage(t1=float("nan")),
        "future": coverage(t0=NOW + 100, t1=NOW + 200),
    }
    for words, msg in cases.items():
        error = reject(encode(msg))
        assert words in error.reason and error.seq == 4, (words, error.reason)


def test_wire_errors_and_size():
    assert reject(b"\xc1garbage").robot is None
    big = reject(encode(batch(5000)), robot="robot7")  # 120 kB > 64 kB limit below
    assert big.robot in ("robot1", "robot7")
    tight = Limits(bounds=LIMITS.bounds, max_bytes=64_000)
    with pytest.raises(Rejected, match="exceeds the limit"):
        validate(encode(batch(5000)), "site1", tight, NOW)
    head = msgpack.unpackb(encode(batch(10)))
    head["schema"] = "whyte/detections/2"
    assert "unsupported version" in reject(msgpack.packb(head)).reason


@settings(max_examples=300)
@given(st.binary(max_size=500))
def test_fuzz_only_rejected(data):
    with pytest.raises(Rejected):
        validate(data, "site1", LIMITS, NOW)


@settings(max_examples=200)
@given(st.lists(st.floats(width=64), min_size=1, max_size=20), st.integers(0, 2))
def test_fuzz_columns_only_rejected_or_valid(values, column):
    n = len(values)
    columns = {"t": np.full(n, NOW), "x": np.zeros(n), "y": np.zeros(n)}
    columns["txy"[column]] = np.array(values)
    try:
        msg = validate(encode(batch(n, **columns)), "site1", LIMITS, NOW)
    except Rejected:
        return
    assert np.isfinite(msg.t).all() and (msg.x >= -8).all() and (msg.x <= 10).all()


def test_dead_letters(tmp_path):
    letters = DeadLetters(tmp_path / "dl", max_raw_bytes=100, max_total_bytes=2000, ident="t")
    error = reject(encode(batch(x=np.full(100, np.nan))))
    raw = encode(batch(x=np.full(100, np.nan)))
    letters.record(raw, error, "whyte/site1/robots/robot1/detections", now=NOW)
    letters.record(b"junk", Rejected("not valid msgpack"), "k", now=NOW)
    for _ in range(20):
        letters.record(b"x" * 500, Rejected("spam"), "k", now=NOW)
    read = list(read_dead_letters(tmp_path / "dl"))
    assert read[0].robot == "robot1" and read[0].seq == 3
    assert read[0].raw_len == len(raw) and read[0].raw == raw[:100]
    assert "not finite" in read[0].reason
    assert read[1].robot is None and read[1].raw == b"junk"
    assert letters.recorded == len(read) and letters.dropped == 22 - len(read) > 0
    assert sum(p.stat().st_size for p in (tmp_path / "dl").iterdir()) <= 2000


def test_limits_from_settings():
    from whyte.core.settings import load

    settings = load(environ={"WHYTE_INGEST_MAX_BATCH": "12"})
    limits = Limits.from_settings(settings)
    assert limits.max_batch == 12 and limits.bounds == settings.site.bounds


def test_times_before_2000_are_refused_whatever_max_past_s_allows():
    """The one plausibility rule (the readers apply it too): ingest.max_past_s cannot let a
    1969 batch through."""
    lenient = Limits(bounds=LIMITS.bounds, max_past_s=1e12)
    for t in (-5.0, 946_684_799.0):
        msg = batch(3, t=np.array([NOW - 10, t, NOW - 5]))
        with pytest.raises(Rejected, match="before 2000-01-01"):
            validate(encode(msg), "site1", lenient, NOW)
    with pytest.raises(Rejected, match="before 2000-01-01"):
        validate(encode(coverage(t0=-5.0, t1=30.0)), "site1", lenient, NOW)
    assert validate(encode(batch(3)), "site1", lenient, NOW)
