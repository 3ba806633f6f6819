"""Integrity, round two, over the bus (issue 18; docs/attacks.md, "Keys and versions").

Real router processes over loopback; the test is the attacker who kept a
retired private key, or an old genuine snapshot with its signature.
"""

from __future__ import annotations

import json

import pytest
import zenoh
from bus_stack import (
    SITE,
    Stack,
    assert_exactly_once,
    expected_detections,
    stored_detections,
    wait_until,
)
from query_helpers import handmade_model

from whyte.core import keys, signing
from whyte.core.signing import Signer
from whyte.formats import wire
from whyte.query import snapshot
from whyte.query.floor import VersionFloor
from whyte.query.peer import QueryPeer

pytestmark = pytest.mark.bus

KEY = keys.model(SITE, "main")


def status(session: zenoh.Session, process: str, ident: str = "*") -> dict:
    for reply in session.get(f"whyte/{SITE}/status/{process}/{ident}", timeout=3.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_string())
    return {}


def put(session: zenoh.Session, payload: bytes, signer: Signer) -> None:
    session.put(
        KEY,
        payload,
        attachment=signer.attachment(KEY, payload),
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


def put_until(session: zenoh.Session, payload: bytes, signer: Signer, done, what: str) -> None:
    """Put `payload` again every half second until `done()` (a key is picked up on a rescan)."""

    def again() -> bool:
        if not done():
            put(session, payload, signer)
        return done()

    wait_until(again, 15, what, interval_s=0.5)


def router_version(session: zenoh.Session) -> int | None:
    """The version the router's cache answers a late joiner with."""
    for reply in session.get(KEY, timeout=3.0):
        if reply.ok is not None:
            return snapshot.snapshot_version(reply.ok.payload.to_bytes())
    return None


def test_a_retired_key_is_refused_at_once_by_a_running_router_and_peer(stack: Stack):
    stack.router()
    model = handmade_model()
    old = stack.signer()  # the trainer key before the rotation
    with (
        zenoh.open(stack.client_config()) as session,
        QueryPeer(session, SITE, trust=stack.trust()) as peer,
    ):
        put(session, snapshot.dumps(model, 1), old)
        wait_until(lambda: peer.version == 1, 15, "v1 at the peer")
        old_id, _ = signing.rotate_key(stack.root / "keys", SITE, "trainer")
        v2 = snapshot.dumps(model, 2)  # signed by the restarted trainer's new key
        put_until(session, v2, stack.signer(), lambda: peer.version == 2, "v2 at the peer")
        put(session, snapshot.dumps(model, 3), old)  # the old key still verifies: not retired
        wait_until(lambda: peer.version == 3, 15, "v3 (old key, before retirement)")
        # v2's puts before a rescan met the new key as unknown: count refusals from here on
        wait_until(lambda: router_version(session) == 3, 15, "v3 at the router")
        peer_forged = peer.stats()["forged"]
        router_status = wait_until(lambda: status(session, "router"), 15, "the router's status")
        router_forged = router_status.get("models_forged", 0)
        (stack.root / "keys" / f"{SITE}.trainer.{old_id.hex()}.pub").unlink()  # retire-key
        put(session, snapshot.dumps(model, 50), old)
        wait_until(lambda: peer.stats()["forged"] == peer_forged + 1, 15, "the peer to refuse v50")
        wait_until(
            lambda: status(session, "router").get("models_forged") == router_forged + 1,
            15,
            "the router to refuse v50",
        )
        assert peer.version == 3 and "unknown key" in peer.stats()["last_refusal"]
        assert router_version(session) == 3
    assert "refused a snapshot" in stack.procs["router"].log()


def test_a_genuine_older_snapshot_is_refused_after_a_router_or_peer_restart(stack: Stack):
    router = stack.router()
    model = handmade_model()
    trainer = stack.signer()
    v1, v2 = snapshot.dumps(model, 1), snapshot.dumps(model, 2)
    floor_file = stack.root / "peer.versions.json"
    with zenoh.open(stack.client_config()) as session:
        with QueryPeer(session, SITE, trust=stack.trust(), floor=VersionFloor(floor_file)) as peer:
            put(session, v1, trainer)
            put(session, v2, trainer)
            wait_until(lambda: peer.version == 2, 15, "v2 at the peer")
        wait_until(lambda: router_version(session) == 2, 15, "v2 in the router's cache")
        router.kill9()  # the trainer is stopped: nobody holds v2 on the bus now
        stack.router()
        wait_until(lambda: status(session, "router") != {}, 20, "the restarted router")
        put_until(  # the genuine archived v000001.whyte with its .sig
            session,
            v1,
            trainer,
            lambda: status(session, "router").get("models_rolled_back", 0) >= 1,
            "the restarted router to refuse v1",
        )
        assert router_version(session) is None
        with QueryPeer(session, SITE, trust=stack.trust(), floor=VersionFloor(floor_file)) as peer:
            put_until(
                session,
                v1,
                trainer,
                lambda: peer.stats()["rolled_back"] >= 1,
                "the restarted peer to refuse v1",
            )
            assert peer.version is None
            put(session, v2, trainer)  # the same version again is taken (a republish)
            wait_until(lambda: peer.version == 2, 15, "v2 again at the restarted peer")
    assert "no rollback" in stack.procs["router"].log()
    info = stack.whyte_query("info", "--timeout", "3")
    assert info.returncode != 0 or "version 1" not in info.stdout, info.stdout


def test_an_ack_signed_by_a_retired_store_key_trims_nothing_at_a_running_robot(stack: Stack):
    stack.router()
    stack.ingest()
    robot = "robot1"
    old = stack.signer("store")  # the store key before the rotation (the store is down)
    proc = stack.publisher(robot, robots=1)
    ack_key = keys.ack(SITE, robot)
    probe = wire.encode(wire.Ack(site=SITE, robot=robot, stored_through=-1, stored=[10**9]))
    forged = wire.encode(wire.Ack(site=SITE, robot=robot, stored_through=10**12, stored=[]))
    with zenoh.open(stack.client_config()) as attacker:

        def robot_status() -> dict:
            return status(attacker, "robot", robot)

        def acked_probe() -> bool:  # a verified ack that trims nothing: the key is cached
            attacker.put(ack_key, probe, attachment=old.attachment(ack_key, probe))
            return robot_status().get("acks_beyond_sent", 0) >= 1

        wait_until(lambda: robot_status().get("published", 0) > 0, 30, "the robot to publish")
        wait_until(acked_probe, 30, "the robot to take the old key's ack", interval_s=0.5)
        old_id, _ = signing.rotate_key(stack.root / "keys", SITE, "store")
        (stack.root / "keys" / f"{SITE}.store.{old_id.hex()}.pub").unlink()  # retire-key

        def attacked() -> bool:
            attacker.put(ack_key, forged, attachment=old.attachment(ack_key, forged))
            return robot_status().get("acks_forged", 0) >= 1

        wait_until(attacked, 30, "the robot to refuse the retired key's ack", interval_s=0.5)
        state = robot_status()
        assert state["acked"] == 0 and state["backlog"] == state["published"] > 0, state
        stack.store()  # the real store, with the new key: everything stored, once
        assert proc.wait(60) == 0, stack.logs()
    expected = expected_detections([robot], n_robots=1)
    assert_exactly_once(expected, stored_detections(stack.root / "data"))
