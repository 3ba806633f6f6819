"""One contract, every wire and file format (modelled on river's ``checks``).

`FORMATS` registers each format once: how to draw valid values, encode,
decode within a bound, the one error its decoder may raise, and how to make
bytes claim another version. Every test below runs over all of them:

- a round trip gives back the same value;
- the size bound is respected (one byte over it is refused before parsing);
- an unknown version is refused, with an error that says so;
- truncated, random and mutated bytes, and a valid map with one field
  replaced by an arbitrary msgpack value, raise the format's error or decode,
  never another exception.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from model_helpers import random_model

from whyte.core import signature
from whyte.core.errors import DataError, WireError
from whyte.core.signature import SignatureAttachment, SignatureError
from whyte.formats import ack, coverage, day, day_list, dead_letters, detections, tombstone, wire
from whyte.formats.day import CoverageSpans, DayData
from whyte.formats.day_list import DayInfo
from whyte.query import snapshot
from whyte.query.snapshot import SnapshotError
from whyte.store import shard_file
from whyte.store.errors import CorruptShard
from whyte.store.framing import pack_record

MAX_SEQ = 2**63 - 1
LARGEST_BOUND_BUILT = 64 * 1024 * 1024  # larger bounds are checked through `max_bytes` only
FUZZ = settings(
    max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)

names = st.text(min_size=1, max_size=12)
seqs = st.integers(0, MAX_SEQ)
floats = st.floats(width=64)
days = st.dates().map(lambda d: d.isoformat())


def float_column(n: int) -> st.SearchStrategy[np.ndarray]:
    return st.lists(floats, min_size=n, max_size=n).map(lambda v: np.array(v, dtype=float))


@dataclass(frozen=True)
class Format:
    """One registered format: what the contract needs to know about it."""

    name: str
    values: st.SearchStrategy[Any]  # valid values
    encode: Callable[[Any], bytes]
    decode: Callable[[bytes, int], Any]  # (data, max_bytes)
    error: type[Exception]  # the only exception `decode` may raise
    bound: int  # the default max_bytes of `decode`
    claim: Callable[[bytes, int | str], bytes]  # the same bytes, claiming another version

    def __str__(self) -> str:
        return self.name


def schema_claim(name: str) -> Callable[[bytes, int | str], bytes]:
    def claim(data: bytes, version: int | str) -> bytes:
        doc = msgpack.unpackb(data, raw=False)
        return msgpack.packb({**doc, "schema": f"{name}/{version}"}, use_bin_type=True)

    return claim


def field_claim(key: str) -> Callable[[bytes, int | str], bytes]:
    def claim(data: bytes, version: int | str) -> bytes:
        doc = msgpack.unpackb(data, raw=False)
        return msgpack.packb({**doc, key: version}, use_bin_type=True)

    return claim


def header_claim(data: bytes, version: int | str) -> bytes:
    """A shard record as the header of a file of another format version (data records
    have none of their own: the header's version is the file's)."""
    doc = msgpack.unpackb(data, raw=False)
    return msgpack.packb({**doc, "k": "h", "v": version}, use_bin_type=True)


# -- valid values of every format ---------------------------------------------------------


@st.composite
def detection_batches(draw: st.DrawFn) -> detections.DetectionBatch:
    n = draw(st.integers(0, 30))
    confidence = draw(st.none() | float_column(n))
    columns = [draw(float_column(n)) for _ in range(3)]
    return detections.DetectionBatch(
        draw(names), draw(names), draw(names), draw(seqs), *columns, confidence
    )


coverage_reports = st.builds(
    coverage.CoverageReport, names, names, seqs, floats, floats, st.tuples(*[floats] * 4)
)
acks = st.builds(
    ack.Ack,
    names,
    names,
    st.integers(-1, MAX_SEQ),
    st.lists(seqs, max_size=ack.MAX_ACK_EXTRA // 64),
)
tombstones = st.builds(tombstone.Tombstone, names, seqs, st.text(max_size=tombstone.MAX_REASON))


@st.composite
def letters(draw: st.DrawFn) -> dead_letters.DeadLetter:
    raw = draw(st.binary(max_size=200))
    return dead_letters.DeadLetter(
        time=draw(floats),
        key=draw(st.text(max_size=40)),
        reason=draw(st.text(max_size=80)),
        robot=draw(st.none() | names),
        seq=draw(st.none() | seqs),
        raw_len=len(raw) + draw(st.integers(0, 1000)),
        raw=raw,
    )


@st.composite
def day_data(draw: st.DrawFn) -> DayData:
    robots = tuple(draw(st.lists(names, min_size=1, max_size=3)))
    codes = st.integers(0, len(robots) - 1)
    n, spans = draw(st.integers(0, 20)), draw(st.integers(0, 5))
    area = draw(float_column(4 * spans)).reshape(-1, 4)
    return DayData(
        day=draw(days),
        t=draw(float_column(n)),
        x=draw(float_column(n)),
        y=draw(float_column(n)),
        confidence=draw(float_column(n)),
        robot=np.array(draw(st.lists(codes, min_size=n, max_size=n)), dtype=np.int32),
        robots=robots,
        coverage=CoverageSpans(
            np.array(draw(st.lists(codes, min_size=spans, max_size=spans)), dtype=np.int32),
            draw(float_column(spans)),
            draw(float_column(spans)),
            area,
        ),
        rejected=draw(st.integers(0, MAX_SEQ)),
    )


counts = st.integers(0, MAX_SEQ)
day_infos = st.builds(
    DayInfo,
    day=days,
    detections=counts,
    records=counts,
    coverage_spans=counts,
    coverage_s=floats,
    robots=st.lists(names, max_size=3).map(tuple),
    closed=st.booleans(),
    bytes=counts,
    late_records=counts,
    rejected=counts,
    t_min=st.none() | floats,
    t_max=st.none() | floats,
    path=st.text(min_size=1, max_size=60),
)
signatures = st.builds(
    SignatureAttachment,
    st.binary(min_size=signature.KEY_ID_BYTES, max_size=signature.KEY_ID_BYTES),
    st.binary(min_size=signature.SIGNATURE_BYTES, max_size=signature.SIGNATURE_BYTES),
)
header_records = st.fixed_dictionaries(
    {"k": st.just("h"), "v": st.just(shard_file.FORMAT_VERSION), "site": names, "day": days},
    optional={"tz": names, "closed": st.booleans(), "compacted": st.integers(-1, 10**6)},
)
part = {"w": st.binary(max_size=64), "p": st.integers(0, 3), "np": st.integers(1, 4)}
data_records = st.fixed_dictionaries(
    {"k": st.sampled_from("dc"), "robot": names, "seq": seqs, **part, "t0": floats, "t1": floats},
    optional={"n": st.integers(0, 10**6)},
).filter(lambda r: r["k"] == "c" or "n" in r)
rejection_records = st.fixed_dictionaries(
    {"k": st.just("r"), "robot": names, "seq": seqs, "why": st.text(max_size=40)}
)
shard_records = header_records | data_records | rejection_records


@st.composite
def models(draw: st.DrawFn) -> tuple[Any, int]:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    model = random_model(rng, draw(st.integers(1, 3)), draw(st.integers(1, 2)))
    return model, draw(st.integers(0, snapshot.MAX_VERSION))


def model_bytes(value: tuple[Any, int]) -> bytes:
    model, version = value
    return snapshot.dumps(model, version)


def snapshot_value(data: bytes, max_bytes: int) -> tuple[Any, int]:
    model = snapshot.loads(data, max_bytes)
    return model, int(model.metadata["version"])


# -- the registry -------------------------------------------------------------------------


def wire_format(module: Any, values: st.SearchStrategy[Any]) -> Format:
    return Format(
        module.NAME,
        values,
        module.encode,
        module.decode,
        WireError,
        module.MAX_BYTES,
        schema_claim(module.NAME),
    )


FORMATS = [
    wire_format(detections, detection_batches()),
    wire_format(coverage, coverage_reports),
    wire_format(ack, acks),
    Format(
        "wire (any message of a robot's sequence space)",
        detection_batches() | coverage_reports | acks,
        wire.encode,
        wire.decode,
        WireError,
        wire.DEFAULT_MAX_BYTES,
        lambda data, version: schema_claim(msgpack.unpackb(data)["schema"].rpartition("/")[0])(
            data, version
        ),
    ),
    wire_format(tombstone, tombstones),
    Format(
        dead_letters.NAME,
        letters(),
        dead_letters.encode,
        dead_letters.decode,
        DataError,
        dead_letters.MAX_BYTES,
        schema_claim(dead_letters.NAME),
    ),
    wire_format(day, day_data()),
    Format(
        day_list.NAME,
        st.lists(day_infos, max_size=4),
        day_list.encode,
        day_list.decode,
        WireError,
        day_list.MAX_BYTES,
        schema_claim(day_list.NAME),
    ),
    Format(
        signature.NAME,
        signatures,
        signature.encode,
        signature.decode,
        SignatureError,
        signature.MAX_BYTES,
        schema_claim(signature.NAME),
    ),
    Format(
        "shard record",
        shard_records,
        pack_record,
        shard_file.read_record,
        CorruptShard,
        shard_file.MAX_RECORD_BYTES,
        header_claim,
    ),
    Format(
        "snapshot",
        models(),
        model_bytes,
        snapshot_value,
        SnapshotError,
        snapshot.MAX_SNAPSHOT_BYTES,
        field_claim("whyte"),
    ),
]
formats = pytest.mark.parametrize("fmt", FORMATS, ids=str)
msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | floats
    | st.text(max_size=20)
    | st.binary(max_size=40),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


def same(fmt: Format, a: Any, b: Any) -> bool:
    if fmt.name == "snapshot":
        (model_a, version_a), (model_b, version_b) = a, b
        arrays = ("periods_", "means_", "covariances_", "alphas_")
        return version_a == version_b and all(
            np.array_equal(
                getattr(model_a, k).astype(np.float32), getattr(model_b, k).astype(np.float32)
            )
            for k in arrays
        )
    return fmt.encode(a) == fmt.encode(b)


@formats
@FUZZ
@given(data=st.data())
def test_a_round_trip_gives_the_value_back(fmt: Format, data: st.DataObject) -> None:
    value = data.draw(fmt.values)
    assert same(fmt, fmt.decode(fmt.encode(value), fmt.bound), value)


@formats
@FUZZ
@given(data=st.data())
def test_the_size_bound_is_respected(fmt: Format, data: st.DataObject) -> None:
    encoded = fmt.encode(data.draw(fmt.values))
    assert len(encoded) <= fmt.bound
    fmt.decode(encoded, len(encoded))
    with pytest.raises(fmt.error, match=r"exceeds|bytes"):
        fmt.decode(encoded, len(encoded) - 1)


@formats
def test_bytes_over_the_default_bound_are_refused_unread(fmt: Format) -> None:
    if fmt.bound > LARGEST_BOUND_BUILT:
        pytest.skip(f"a {fmt.bound}-byte buffer is too big to build; the bound is tested above")
    with pytest.raises(fmt.error, match=r"exceeds|bytes"):
        fmt.decode(bytes(fmt.bound + 1), fmt.bound)


@formats
@FUZZ
@given(data=st.data(), version=st.sampled_from([0, 7, 99, 2**31]))  # 7: past every version
def test_an_unknown_version_is_refused_and_named(
    fmt: Format, data: st.DataObject, version: int | str
) -> None:
    encoded = fmt.claim(fmt.encode(data.draw(fmt.values)), version)
    with pytest.raises(fmt.error, match="version"):
        fmt.decode(encoded, fmt.bound)


@formats
@FUZZ
@given(data=st.data())
def test_a_version_of_thousands_of_digits_is_refused(fmt: Format, data: st.DataObject) -> None:
    encoded = fmt.claim(fmt.encode(data.draw(fmt.values)), "9" * 5000)  # past int()'s digit limit
    with pytest.raises(fmt.error):
        fmt.decode(encoded, max(fmt.bound, 2 * len(encoded)))


@formats
@FUZZ
@given(data=st.data())
def test_truncated_bytes_are_refused_with_the_formats_error(
    fmt: Format, data: st.DataObject
) -> None:
    encoded = fmt.encode(data.draw(fmt.values))
    cut = data.draw(st.integers(0, len(encoded) - 1))
    with pytest.raises(fmt.error):
        fmt.decode(encoded[:cut], fmt.bound)


@formats
@FUZZ
@given(raw=st.binary(max_size=300))
def test_random_bytes_raise_only_the_formats_error(fmt: Format, raw: bytes) -> None:
    with contextlib.suppress(fmt.error):
        fmt.decode(raw, fmt.bound)


@formats
@FUZZ
@given(data=st.data())
def test_mutated_bytes_raise_only_the_formats_error(fmt: Format, data: st.DataObject) -> None:
    encoded = bytearray(fmt.encode(data.draw(fmt.values)))
    for _ in range(data.draw(st.integers(1, 4))):
        encoded[data.draw(st.integers(0, len(encoded) - 1))] = data.draw(st.integers(0, 255))
    with contextlib.suppress(fmt.error):
        fmt.decode(bytes(encoded), fmt.bound)


@formats
@FUZZ
@given(data=st.data())
def test_fields_of_any_type_raise_only_the_formats_error(fmt: Format, data: st.DataObject) -> None:
    doc = msgpack.unpackb(fmt.encode(data.draw(fmt.values)), raw=False)
    for _ in range(data.draw(st.integers(1, 3))):
        key = data.draw(st.sampled_from(sorted(doc)) | st.text(max_size=6))
        doc[key] = data.draw(msgpack_values)
    with contextlib.suppress(fmt.error):
        fmt.decode(msgpack.packb(doc, use_bin_type=True), fmt.bound)
