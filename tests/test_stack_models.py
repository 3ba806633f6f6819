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

from query import keys, snapshot
from query.ops import by_process
from query.peer import QueryPeer
from trainer.jobs import Job, run
from trainer.serve import SNAPSHOT_SCHEMA, SnapshotArchive
from trainer.settings import fit_options
from trainer.source import LocalSource

pytestmark = pytest.mark.bus

MODEL = {"clusters": 3, "max_periods": 2, "seed": 0}


@pytest.fixture
def stack(tmp_path):
    s = Stack(tmp_path, trainer={"snapshot_dir": str(tmp_path / "snapshots")}, model=MODEL)
    yield s
    s.close()


def start_trainer(stack: Stack):
    proc = stack.start("trainer", "-m", "trainer", "serve", "--config", str(stack.config))
    wait_until(lambda: "serving site" in proc.log() or not proc.alive(), 30,
               "the trainer to serve", proc.log)
    assert proc.alive(), proc.log()
    return proc


def client(stack: Stack) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([stack.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def replay_until_first_model(stack: Stack):
    """Monday to Wednesday noon: Monday and Tuesday close; the trainer publishes v1 (maybe v2)."""
    stack.router()
    stack.store()
    stack.ingest()
    trainer = start_trainer(stack)
    publisher = stack.publisher("robot1", robots=1, days=2.5)
    assert publisher.wait(120) == 0, stack.logs()
    with zenoh.open(client(stack)) as session:
        def retrained_on_tuesday() -> bool:
            status = trainer_status(session)
            return status.get("handled_through") == "2026-03-03" and not status["fitting"]
        wait_until(retrained_on_tuesday, 120, "the trainer to retrain after Tuesday closed",
                   stack.logs)
    archive = SnapshotArchive(stack.root / "snapshots", "main")
    assert archive.versions(), trainer.log()
    return trainer, archive


def trainer_status(session: zenoh.Session) -> dict:
    return by_process(session, SITE).get("trainer", {})


def test_a_replay_yields_a_snapshot_that_a_separate_peer_evaluates_like_the_trainer(stack):
    _, archive = replay_until_first_model(stack)
    version, data = archive.latest()
    held = snapshot.loads(data)
    with zenoh.open(client(stack)) as session, QueryPeer(session, SITE) as peer:
        model = peer.wait_for_model(timeout=10.0)
        assert peer.version == version
        history = trainer_status(session)["history"]
    trained_on = next(h["train_days"] for h in history if h.get("version") == version)
    # the trainer's in-memory model, refitted here from the same shards and settings
    source = LocalSource(stack.root / "data", SITE, "UTC")
    job = Job(train=[source.read(d) for d in trained_on], holdout=None,
              bounds=(-8.0, 10.0, -2.0, 15.0), closed_hours="", tz="UTC",
              options=fit_options(_config(stack)), version=version)
    outcome = run(job)
    memory = outcome.model
    assert memory.periods_s == pytest.approx(held.periods_s)
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-8, 10, 500), rng.uniform(-2, 15, 500)
    watched = job.train[0].coverage
    t = rng.uniform(watched[:, 0].min(), watched[:, 1].max(), 500)
    expected = memory.density(x, y, t)
    assert np.max(expected) > 0
    np.testing.assert_allclose(model.density(x, y, t), expected, rtol=1e-4,
                               atol=1e-6 * np.max(expected))
    # and from a terminal: whyte-query against the router
    info = subprocess.run([sys.executable, "-m", "query", "--connect", stack.endpoint,
                           "--site", SITE, "info", "--json"], capture_output=True, text=True,
                          timeout=60, env=stack.env)
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["version"] == version


def test_a_late_peer_gets_the_latest_after_the_trainer_exited_and_refuses_corruption(stack):
    trainer, archive = replay_until_first_model(stack)
    version, data = archive.latest()
    assert trainer.terminate(20) == 0, trainer.log()
    with zenoh.open(client(stack)) as session, QueryPeer(session, SITE) as peer:
        peer.wait_for_model(timeout=10.0)  # from the router's cache: the trainer is gone
        assert peer.version == version
        bad = corrupt(snapshot.dumps(snapshot.loads(data), version + 1))
        session.put(keys.model(SITE, "main"), bad, encoding=zenoh.Encoding(
            "application/msgpack").with_schema(SNAPSHOT_SCHEMA),
            congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: peer.stats()["refused"] >= 1, 10, "the peer to refuse the snapshot")
        assert peer.version == version


def _config(stack: Stack):
    import trainer.settings  # noqa: F401
    from query.settings import load

    return load(stack.config)
