"""QueryPeer: holds the latest valid snapshot, from the bus or a file (query/peer.py)."""

from __future__ import annotations

import json
import logging
import random
import threading
import time

import numpy as np
import pytest
import zenoh
from query_helpers import (
    client_config,
    corrupt,
    finish,
    free_port,
    handmade_model,
    incompatible,
    start_publisher,
    start_router,
    stop,
    trust,
    wait_port,
    wait_until,
)

from whyte.core import keys
from whyte.core.settings import load
from whyte.query import snapshot
from whyte.query.model import WhyteModel
from whyte.query.peer import NoModelError, QueryPeer

SITE, AREA = "testsite", "hall"


def other_model() -> WhyteModel:
    base = handmade_model()
    return WhyteModel(
        base.periods_,
        base.means_,
        base.covariances_,
        base.alphas_ * 2.0,
        base.cell_m,
        base.bin_s,
        base.metadata,
    )


@pytest.fixture(scope="module")
def snapshots(tmp_path_factory):
    folder = tmp_path_factory.mktemp("snapshots")
    v1 = snapshot.dumps(handmade_model(), 1)
    v2 = snapshot.dumps(other_model(), 2)
    files = {
        "v1": v1,
        "v2": v2,
        "corrupt": corrupt(snapshot.dumps(handmade_model(), 3)),
        "incompatible": incompatible(snapshot.dumps(handmade_model(), 4)),
    }
    paths = {}
    for name, data in files.items():
        paths[name] = folder / f"{name}.snap"
        paths[name].write_bytes(data)
    return paths


# -- without zenoh ------------------------------------------------------------------
def test_from_file_answers_like_the_model(snapshots):
    peer = QueryPeer.from_file(snapshots["v2"])
    model = other_model()
    assert peer.version == 2
    assert peer.held.size_bytes == snapshots["v2"].stat().st_size
    t0 = 1_765_785_600.0 + 8 * 3600  # a morning
    assert peer.expected_near(-4.5, 0.0, t0, t0 + 3600, 1.0).expected == float(
        model.box_counts(-5.5, -3.5, -1.0, 1.0, t0, t0 + 3600)
    )
    grid = peer.presence_map(t0, 0.5)
    np.testing.assert_array_equal(grid.rate, model.map(grid.x_edges, grid.y_edges, t0))
    assert grid.rate.shape == (36, 34)


def test_from_file_refuses_a_corrupt_file(snapshots):
    with pytest.raises(snapshot.SnapshotError, match="checksum"):
        QueryPeer.from_file(snapshots["corrupt"])


def test_offer_keeps_versions_monotonic_and_refuses_bad_snapshots(snapshots, caplog):
    peer = QueryPeer(None, SITE, AREA)
    with pytest.raises(NoModelError):
        _ = peer.model
    with pytest.raises(NoModelError, match=r"within 0\.05 s"):
        peer.wait_for_model(0.05)
    data = {name: path.read_bytes() for name, path in snapshots.items()}
    assert peer.offer(data["corrupt"]) is False  # nothing held yet: still refused
    assert peer.offer(data["v2"]) is True
    assert peer.offer(data["v1"]) is False
    assert peer.offer(data["v2"]) is False  # equal version: ignored
    with caplog.at_level(logging.WARNING, logger="whyte.query.peer"):
        assert peer.offer(data["incompatible"]) is False
        assert peer.offer(b"\x00garbage") is False
    assert peer.version == 2
    assert peer.stats() == {
        "received": 6,
        "accepted": 1,
        "stale": 2,
        "refused": 3,
        "forged": 0,
        "rolled_back": 0,
        "errors": 0,
        "confirmed": 0,
        "version": 2,
        "last_refusal": peer.last_refusal,
    }
    assert "not valid msgpack" in peer.last_refusal
    messages = [r.getMessage() for r in caplog.records]
    assert any("format version 99" in m and "keeping version 2" in m for m in messages)


def test_concurrent_offers_end_with_the_highest_version():
    base = handmade_model()
    blobs = [snapshot.dumps(base, v) for v in range(1, 41)]
    random.Random(7).shuffle(blobs)
    peer = QueryPeer(None, SITE, AREA)
    seen: list[int] = []
    stop_reading = threading.Event()

    def reader() -> None:  # versions a reader sees never go backwards
        while not stop_reading.is_set():
            if peer.version is not None:
                seen.append(peer.version)

    threads = [
        threading.Thread(target=lambda part=blobs[i::4]: [peer.offer(b) for b in part])
        for i in range(4)
    ]
    watcher = threading.Thread(target=reader)
    watcher.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop_reading.set()
    watcher.join()
    assert peer.version == 40
    assert peer.stats()["accepted"] + peer.stats()["stale"] == 40
    assert seen == sorted(seen)


# -- over zenoh ---------------------------------------------------------------------
@pytest.fixture
def router():
    port = free_port()
    process = start_router(port, "--no-models")  # only the test's publisher answers queries
    try:
        wait_port(port)
        yield port
    finally:
        stop(process)


@pytest.mark.bus
def test_peer_follows_the_bus_and_a_late_peer_gets_the_latest_at_once(router, snapshots):
    key = keys.model(SITE, AREA)
    order = ["v1", "v2", "corrupt", "incompatible", "v1"]
    with (
        QueryPeer(client_config(router), SITE, AREA, status_id="robot7", trust=trust()) as peer,
        zenoh.open(client_config(router)) as status_session,
    ):
        publisher = start_publisher(
            router, key, [snapshots[n] for n in order], serve=snapshots["v2"]
        )
        try:
            assert publisher.stdout.readline().strip() == "published 5"
            wait_until(lambda: peer.stats()["received"] == 5, 15, "5 snapshots at the peer")
            stats = peer.stats()
            assert (stats["version"], stats["accepted"], stats["refused"], stats["stale"]) == (
                2,
                2,
                2,
                1,
            )
            assert "format version 99" in stats["last_refusal"]
            # predictions equal the in-memory model's
            model, t = other_model(), np.linspace(1.7e9, 1.7e9 + 86400, 50)
            np.testing.assert_array_equal(
                peer.model.density(-4.5, 0.0, t), model.density(-4.5, 0.0, t)
            )

            # the peer's status queryable says what it holds
            replies = [
                r.ok
                for r in status_session.get(keys.all_status(SITE), timeout=5.0)
                if r.ok is not None
            ]
            assert [str(r.key_expr) for r in replies] == [keys.status(SITE, "query", "robot7")]
            status = json.loads(replies[0].payload.to_string())
            assert (status["version"], status["refused"], status["key"]) == (2, 2, key)

            # the publisher has stopped publishing: a new peer gets v2 from its queryable
            started = time.monotonic()
            with QueryPeer(client_config(router), SITE, AREA, trust=trust()) as late:
                late.wait_for_model(5.0)
                waited = time.monotonic() - started
                assert late.version == 2
                assert late.stats()["refused"] == 0
                assert late.held.source == "query"
            assert waited < 2.0, f"late peer waited {waited:.2f} s"
        finally:
            code, err = finish(publisher)
    assert code == 0, err


@pytest.mark.bus
def test_late_peer_gets_the_snapshot_from_the_router_after_the_trainer_exited(snapshots):
    port = free_port()
    router = start_router(port)  # keeps the latest model sample per key
    try:
        wait_port(port)
        key = keys.model(SITE, AREA)
        publisher = start_publisher(port, key, [snapshots["v1"], snapshots["v2"]])
        assert publisher.stdout.readline().strip() == "published 2"
        assert finish(publisher)[0] == 0
        with QueryPeer(client_config(port), SITE, AREA, trust=trust()) as late:
            late.wait_for_model(5.0)
            assert late.version == 2
    finally:
        stop(router)


@pytest.mark.bus
def test_a_peer_started_before_the_keeper_asks_again(router, snapshots):
    """The keeper starts after the peer's first question and publishes nothing: only asking
    again fetches its snapshot (a peer that asked once would wait for the next retraining)."""
    with QueryPeer(client_config(router), SITE, AREA, trust=trust()) as peer:
        key = keys.model(SITE, AREA)
        publisher = start_publisher(router, key, [], serve=snapshots["v1"], subscribers=0)
        try:
            assert publisher.stdout.readline().strip() == "published 0"
            peer.wait_for_model(10.0)
            assert (peer.version, peer.held.source) == (1, "query")
        finally:
            assert finish(publisher)[0] == 0
    assert not [t for t in threading.enumerate() if t.name.startswith("whyte-query-ask")]


@pytest.mark.bus
def test_a_holding_peer_refreshes_and_finds_a_snapshot_it_was_not_sent(router, snapshots):
    """The v2 keeper never publishes to this peer (as if v2 went out while it was cut off)."""
    key = keys.model(SITE, AREA)
    with QueryPeer(client_config(router), SITE, AREA, refresh_s=0.2, trust=trust()) as peer:
        first = start_publisher(router, key, [], serve=snapshots["v1"], subscribers=0)
        try:
            assert first.stdout.readline().strip() == "published 0"
            peer.wait_for_model(10.0)
            wait_until(lambda: peer.stats()["confirmed"] >= 2, 10.0, "two confirmations of v1")
            before = peer.stats()
            wait_until(
                lambda: peer.stats()["confirmed"] >= before["confirmed"] + 2, 10.0, "two more"
            )
            after = peer.stats()
            assert (after["received"], after["stale"]) == (before["received"], before["stale"])
        finally:
            assert finish(first)[0] == 0
        second = start_publisher(router, key, [], serve=snapshots["v2"], subscribers=0)
        try:
            assert second.stdout.readline().strip() == "published 0"
            peer.wait_for_model(10.0, newer_than=1)
            assert (peer.version, peer.held.source) == (2, "refresh")
        finally:
            assert finish(second)[0] == 0


@pytest.mark.bus
def test_no_model_on_the_bus_times_out(router):
    settings = load(environ={}, overrides={"bus.connect": [f"tcp/127.0.0.1:{router}"]})
    with (
        QueryPeer(settings, SITE, "empty") as peer,  # whyte settings: the peer's own session
        pytest.raises(NoModelError, match="whyte/testsite/models/empty"),
    ):
        peer.wait_for_model(0.3)
    assert peer.stats()["received"] == 0
