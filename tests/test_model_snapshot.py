"""The msgpack snapshot: exact round trip, size, and clear errors on bad bytes."""

import zlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from model_helpers import BOUNDS, random_model, sim_sample

from whyte.query.snapshot import READABLE_VERSIONS, SnapshotError, dumps, loads
from whyte.trainer.domain import Domain
from whyte.trainer.fit import FitOptions, fit


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    clusters=st.integers(1, 5),
    periods=st.integers(0, 3),
    version=st.integers(0, 2**40),
)
def test_a_round_trip_predicts_exactly_the_same(seed, clusters, periods, version):
    rng = np.random.default_rng(seed)
    model = random_model(rng, clusters, periods)
    back = loads(dumps(model, version, note="x"))
    x, y = rng.uniform(-6, 6, 50), rng.uniform(-6, 6, 50)
    t = rng.uniform(1.4e9, 1.8e9, 50)
    assert np.array_equal(model.density(x, y, t), back.density(x, y, t))
    xe, ye, te = np.linspace(-5, 5, 6), np.linspace(-4, 4, 5), 1.6e9 + np.arange(4) * 1800.0
    assert np.array_equal(model.grid_counts(xe, ye, te), back.grid_counts(xe, ye, te))
    assert back.metadata["version"] == version and back.metadata["note"] == "x"
    assert np.array_equal(back.periods_, model.periods_)


@pytest.fixture(scope="module")
def fitted():
    _, det = sim_sample(14)
    domain = Domain.from_coverage(det.coverage, BOUNDS)
    return fit(
        det.t,
        det.x,
        det.y,
        domain=domain,
        options=FitOptions(select=False, periods_s=(86_400.0, 604_800.0)),
    )


def test_three_clusters_two_periods_fit_in_one_kib_with_metadata(fitted):
    data = dumps(fitted, 12, training_span=[1.7e9, 1.71e9])
    assert fitted.n_clusters == 3 and fitted.n_periods == 2
    assert len(data) <= 1024, len(data)
    back = loads(data)
    assert back.metadata["coverage"] == fitted.metadata["coverage"]
    assert back.metadata["rmsd"] == fitted.metadata["rmsd"]


def _tamper(data: bytes, **changes) -> bytes:
    outer = msgpack.unpackb(data, raw=False)
    outer.update(changes)
    return msgpack.packb(outer, use_bin_type=True)


def test_corruption_wrong_version_and_garbage_raise_snapshot_errors(fitted):
    data = dumps(fitted, 1)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0x01
    with pytest.raises(SnapshotError, match=r"checksum|msgpack|malformed"):
        loads(bytes(flipped))
    with pytest.raises(SnapshotError, match="format version"):
        loads(_tamper(data, whyte=max(READABLE_VERSIONS) + 1))
    with pytest.raises(SnapshotError, match="checksum"):
        loads(_tamper(data, crc32=zlib.crc32(b"other")))
    with pytest.raises(SnapshotError, match="msgpack"):
        loads(data[:-7])
    with pytest.raises(SnapshotError, match="not a whyte snapshot"):
        loads(msgpack.packb({"hello": 1}))
    with pytest.raises(SnapshotError, match="bytes"):
        loads("text")


def test_a_body_with_the_right_checksum_but_bad_fields_is_rejected(fitted):
    outer = msgpack.unpackb(dumps(fitted, 1), raw=False)
    body = msgpack.unpackb(outer["body"], raw=False)
    body["mu"] = body["mu"][:-8]
    raw = msgpack.packb(body, use_bin_type=True)
    with pytest.raises(SnapshotError, match="malformed"):
        loads(_tamper(dumps(fitted, 1), body=raw, crc32=zlib.crc32(raw)))


def test_dumps_rejects_bad_versions_and_unpackable_metadata(fitted):
    with pytest.raises(ValueError, match="version"):
        dumps(fitted, -1)
    with pytest.raises(ValueError, match="plain msgpack"):
        dumps(fitted, 1, thing=object())
