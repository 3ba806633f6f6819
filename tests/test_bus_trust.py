"""Attacks on the wire, with real processes over loopback (docs/attacks.md, "Wire and models").

Each test plays a stranger who can reach the site's router (the plain bus:
no TLS, no ACL) and asserts the refusal, its counter, and that no data was
lost: forged acks while the store is down, forged model snapshots (unsigned,
wrong key, huge and negative versions), an anonymous DELETE on the model key,
a message just above the bus's size bound, and a router asked to listen
beyond loopback without TLS and authentication.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import zenoh
from bus_stack import (
    REPO,
    SITE,
    Stack,
    assert_exactly_once,
    expected_detections,
    stored_detections,
    wait_until,
)
from query_helpers import handmade_model, with_version

from whyte.core import keys
from whyte.core.signing import Signer, ensure_key
from whyte.formats import wire
from whyte.query import snapshot
from whyte.query.peer import QueryPeer

pytestmark = pytest.mark.bus

MAX_MESSAGE = 1 << 20  # the bus bound of this module's stacks (zenoh drops bigger messages)
INGEST_MAX = 256 << 10  # ingest's own bound, below it
STACK_SETTINGS = {
    "bus": {"max_message_bytes": MAX_MESSAGE},
    "ingest": {"max_bytes": INGEST_MAX},
}


def status(session: zenoh.Session, process: str, ident: str = "*") -> dict:
    """The JSON status of one process of the stack (the first that answers)."""
    for reply in session.get(f"whyte/{SITE}/status/{process}/{ident}", timeout=3.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_string())
    return {}


def stranger(stack: Stack) -> Signer:
    """A trainer or store key that is not the site's (a key made elsewhere)."""
    return Signer(ensure_key(stack.root / "stranger", SITE, "trainer")[0], "trainer")


# -- acks -----------------------------------------------------------------------------------
def test_forged_acks_while_the_store_is_down_trim_nothing_and_lose_nothing(stack):
    stack.router()
    stack.ingest()
    robot = "robot1"
    proc = stack.publisher(robot, robots=1)
    ack_key = keys.ack(SITE, robot)
    forged = wire.encode(wire.Ack(site=SITE, robot=robot, stored_through=10**12, stored=[]))
    wrong = Signer(ensure_key(stack.root / "stranger", SITE, "store")[0], "store")
    with zenoh.open(stack.client_config()) as attacker:

        def robot_status() -> dict:
            return status(attacker, "robot", robot)

        wait_until(lambda: robot_status().get("published", 0) > 0, 30, "the robot to publish")

        def attacked() -> bool:
            attacker.put(ack_key, forged)  # unsigned
            attacker.put(ack_key, forged, attachment=wrong.attachment(ack_key, forged))
            attacker.put(ack_key, forged, attachment=b"\x93garbage")
            return robot_status().get("acks_forged", 0) >= 6

        wait_until(attacked, 30, "the robot to refuse forged acks", stack.logs)
        state = robot_status()
        assert state["acked"] == 0 and state["backlog"] == state["published"] > 0, state
        assert proc.alive(), proc.log()  # it did not trim, log "done" and exit 0
        assert "refused an ack" in proc.log() and "nothing trimmed" in proc.log()
        # the genuine store arrives: everything is stored, once, and the robot finishes
        stack.store()
        assert proc.wait(60) == 0, stack.logs()
    expected = expected_detections([robot], n_robots=1)
    assert_exactly_once(expected, stored_detections(stack.root / "data"))


# -- models ---------------------------------------------------------------------------------
def test_forged_snapshots_and_deletes_are_refused_by_router_and_peer(stack):
    stack.router()
    key = keys.model(SITE, "main")
    trainer, other = stack.signer(), stranger(stack)
    model = handmade_model()
    v1, v2 = snapshot.dumps(model, 1), snapshot.dumps(model, 2)
    huge = with_version(v1, 2**62, scale=1e6)
    biggest = snapshot.dumps(model, snapshot.MAX_VERSION)
    negative = with_version(v1, -5)
    with (
        zenoh.open(stack.client_config()) as session,
        QueryPeer(session, SITE, trust=stack.trust()) as peer,
    ):

        def put(payload: bytes, signer: Signer | None) -> None:
            attachment = None if signer is None else signer.attachment(key, payload)
            session.put(
                key,
                payload,
                attachment=attachment,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )

        put(v1, trainer)
        wait_until(lambda: peer.version == 1, 15, "the genuine v1 at the peer")
        put(huge, None)  # unsigned, version 2^62, weights x 1e6
        put(biggest, other)  # well-formed, signed by a stranger's key
        put(negative, trainer)  # signed, but version -5: not a snapshot
        session.delete(key)  # anonymous DELETE on the model key
        wait_until(lambda: peer.stats()["received"] >= 4, 15, "the forgeries at the peer")
        router = status(session, "router")
        wait_until(
            lambda: status(session, "router").get("model_deletes_refused") == 1,
            15,
            "the router to refuse the DELETE",
        )
        router = status(session, "router")
        assert (router["models_forged"], router["model_deletes_refused"]) == (2, 1), router
        assert router["model_errors"] == 1 and router["models"] == 1, router
        stats = peer.stats()
        assert (stats["version"], stats["forged"], stats["refused"]) == (1, 2, 3), stats
        assert "version must be an integer" in stats["last_refusal"]
        # a late joiner gets the genuine v1 from the router, then the next real version
        with QueryPeer(session, SITE, trust=stack.trust()) as late:
            late.wait_for_model(5.0)
            assert late.version == 1 and late.held.source == "query"
        put(v2, trainer)
        wait_until(lambda: peer.version == 2, 15, "the trainer's next version at the peer")
    log = stack.procs["router"].log()
    assert "refused a snapshot" in log and "unsigned" in log and "unknown key" in log
    assert "refused a DELETE" in log


# -- size -----------------------------------------------------------------------------------
def test_a_message_above_the_bus_bound_is_dropped_by_zenoh_and_data_still_flows(stack):
    stack.router()
    stack.store()
    ingest = stack.ingest()
    robots = ["robot1", "robot2"]
    for robot in robots:
        stack.publisher(robot, robots=2)
    spoofed = keys.detections(SITE, "robot9")
    with zenoh.open(stack.client_config()) as attacker:
        # just above the bound: zenoh refuses to reassemble it (ingest never sees it) ...
        attacker.put(spoofed, b"\x00" * (MAX_MESSAGE + 1), congestion_control=_BLOCK)
        # ... while one between ingest's bound and the bus's arrives and is rejected, counted
        attacker.put(spoofed, b"\x01" * (INGEST_MAX + 1), congestion_control=_BLOCK)
        wait_until(
            lambda: status(attacker, "ingest").get("rejected", 0) >= 1,
            30,
            "ingest to reject the mid-size message",
            stack.logs,
        )
        for robot in robots:
            assert stack.procs[f"pub-{robot}"].wait(60) == 0, stack.logs()
        counters = status(attacker, "ingest")
    assert counters["rejected"] == 1, counters  # the oversized one never reached ingest
    assert ingest.alive() and stack.procs["router"].alive()
    assert "exceeds the limit" in ingest.log()
    assert_exactly_once(
        expected_detections(robots, n_robots=2), stored_detections(stack.root / "data")
    )


_BLOCK = zenoh.CongestionControl.BLOCK


# -- router exposure -------------------------------------------------------------------------
def _router(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "whyte.deploy.router", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )


@pytest.mark.parametrize("endpoint", ["tcp/0.0.0.0:7", "tls/192.0.2.1:7", "tcp/[::]:7"])
def test_a_router_beyond_loopback_without_tls_and_auth_refuses_to_start(endpoint):
    done = _router("--listen", endpoint)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
    assert "refusing to start" in done.stderr and "--insecure" in done.stderr


def test_an_insecure_router_says_so_in_every_line():
    # 192.0.2.1 (TEST-NET) is no local address: the insecure router gets as far as binding
    done = _router("--listen", "tcp/192.0.2.1:7", "--insecure")
    assert done.returncode == 2, done.stderr
    lines = done.stderr.splitlines()
    assert lines and all("INSECURE" in line for line in lines), done.stderr
    assert "cannot open zenoh session" in done.stderr and ".rs:" not in done.stderr
