"""The model path end to end: replay → router, ingest, store, trainer → snapshot → query peers.

Real processes over loopback (tests/bus_stack.py). The trainer retrains on
event time, so a fast replay exercises the same path as a week in a building.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import zenoh
from bus_stack import SITE, Stack, wait_until
from query_helpers import corrupt

from whyte.core import keys
from whyte.query import snapshot
from whyte.query.peer import QueryPeer
from whyte.query.snapshot import SNAPSHOT_SCHEMA
from whyte.query.status import by_process
from whyte.trainer.serve import SnapshotArchive

pytestmark = pytest.mark.bus

MODEL = {"clusters": 3, "max_periods": 2, "seed": 0}


STACK_SETTINGS = {"model": MODEL}


def start_trainer(stack: Stack):
    proc = stack.start("trainer", "-m", "whyte.trainer", "serve", "--config", str(stack.config))
    wait_until(
        lambda: "serving site" in proc.log() or not proc.alive(),
        30,
        "the trainer to serve",
        proc.log,
    )
    assert proc.alive(), proc.log()
    return proc


def replay_until_first_model(stack: Stack):
    """Monday to Wednesday noon: Monday and Tuesday close on the watermark, Wednesday once the
    robot has left; the trainer publishes v1 (maybe v2)."""
    stack.router()
    stack.store()
    stack.ingest()
    trainer = start_trainer(stack)
    publisher = stack.publisher("robot1", robots=1, days=2.5)
    assert publisher.wait(120) == 0, stack.logs()
    with zenoh.open(stack.client_config()) as session:

        def retrained_on_wednesday() -> bool:
            status = trainer_status(session)
            return status.get("handled_through") == "2026-03-04" and not status["fitting"]

        wait_until(
            retrained_on_wednesday, 120, "the trainer to retrain after Wednesday closed", stack.logs
        )
    archive = SnapshotArchive(stack.root / "snapshots", "main")
    assert archive.versions(), trainer.log()
    return trainer, archive


def trainer_status(session: zenoh.Session) -> dict:
    return by_process(session, SITE).get("trainer", {})


def test_a_replay_yields_a_snapshot_that_a_separate_peer_evaluates_like_the_trainer(stack):
    _, archive = replay_until_first_model(stack)
    version, data = archive.latest()
    with (
        zenoh.open(stack.client_config()) as session,
        QueryPeer(session, SITE, trust=stack.trust()) as peer,
    ):
        model = peer.wait_for_model(timeout=10.0)
        assert peer.version == version
        history = trainer_status(session)["history"]
    entry = next(h for h in history if h.get("version") == version)
    # the trainer compared its in-memory model with the snapshot before publishing it
    assert entry["snapshot_check_max_diff"] == 0.0
    archived = snapshot.loads(data)
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-8, 10, 500), rng.uniform(-2, 15, 500)
    t = rng.uniform(*archived.metadata["training_span"], 500)
    expected = archived.density(x, y, t)
    assert np.max(expected) > 0
    np.testing.assert_array_equal(model.density(x, y, t), expected)
    # the first closed days; once compared on the newest, refitted with it
    assert entry["train_days"][0] == "2026-03-02"
    assert entry["train_days"] == sorted(set(entry["train_days"]))
    assert entry["train_days"][: len(entry["validated_days"])] == entry["validated_days"]
    assert len(archived.periods_) >= 1
    # and from a terminal: whyte-query against the router
    info = subprocess.run(
        [
            sys.executable,
            "-m",
            "whyte.query",
            "--config",
            str(stack.config),
            "--connect",
            stack.endpoint,
            "--site",
            SITE,
            "info",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env=stack.env,
    )
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["version"] == version


def test_a_late_peer_gets_the_latest_after_the_trainer_exited_and_refuses_corruption(stack):
    trainer, archive = replay_until_first_model(stack)
    version, data = archive.latest()
    assert trainer.terminate(20) == 0, trainer.log()
    with (
        zenoh.open(stack.client_config()) as session,
        QueryPeer(session, SITE, trust=stack.trust()) as peer,
    ):
        peer.wait_for_model(timeout=10.0)  # from the router's cache: the trainer is gone
        assert peer.version == version
        bad = corrupt(snapshot.dumps(snapshot.loads(data), version + 1))
        session.put(
            keys.model(SITE, "main"),
            bad,
            encoding=zenoh.Encoding("application/msgpack").with_schema(SNAPSHOT_SCHEMA),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        wait_until(lambda: peer.stats()["refused"] >= 1, 10, "the peer to refuse the snapshot")
        assert peer.version == version
