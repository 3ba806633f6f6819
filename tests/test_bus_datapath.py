"""End to end over a loopback router: robots -> ingest -> store, exactly once.

Real processes (`python -m whyte.deploy.router`, `whyte-ingest serve`, `whyte-store
serve`, three `whyte-ingest publish --sim`), multicast off, a free port per
test. The shards must hold exactly the simulated detections of each robot,
once each, also when one process is killed with SIGKILL mid-stream and
restarted.
"""

from __future__ import annotations

import time

import pytest
from bus_stack import (
    Stack,
    assert_exactly_once,
    expected_detections,
    stored_detections,
    wait_until,
)

pytestmark = pytest.mark.bus

ROBOTS = ["robot1", "robot2", "robot3"]


def _wait_publishers(stack: Stack, timeout: float = 60.0) -> None:
    for robot in ROBOTS:
        proc = stack.procs[f"pub-{robot}"]
        code = proc.wait(timeout)
        assert code == 0, f"publisher {robot} exited {code}\n{stack.logs()}"


def _stop_all(stack: Stack) -> None:
    """SIGTERM each service: each must exit 0 within the deadline (clean shutdown)."""
    names = [n for n in ("ingest", "ingest-b") if n in stack.procs] + ["store", "router"]
    for name in names:
        proc = stack.procs[name]
        assert proc.alive(), f"{name} died\n{proc.log()[-3000:]}"
        started = time.monotonic()
        code = proc.terminate(timeout=10.0)
        assert code == 0, f"{name} exited {code} on SIGTERM\n{proc.log()[-3000:]}"
        assert time.monotonic() - started < 10.0


def test_three_robots_two_ingests_end_to_end_exactly_once(stack):
    stack.router()
    stack.store()
    stack.ingest()
    stack.ingest("ingest-b")  # any number of ingest processes: the store de-duplicates
    for robot in ROBOTS:
        stack.publisher(robot)
    _wait_publishers(stack)
    _stop_all(stack)
    expected = expected_detections(ROBOTS)
    assert sum(len(v) for v in expected.values()) > 6000
    assert_exactly_once(expected, stored_detections(stack.root / "data"))
    store_log = stack.procs["store"].log()
    assert "stopped" in store_log
    # both ingests forwarded everything; the store kept one copy of each message
    last = [line for line in store_log.splitlines() if "duplicates" in line][-1]
    stored = int(last.split("stored ")[1].split(" ")[0])
    duplicates = int(last.split("duplicates ")[1].split(",")[0])
    assert duplicates >= stored * 0.9, last


@pytest.mark.parametrize("victim", ["publisher", "publisher-sigterm", "ingest", "store", "router"])
def test_kill9_and_restart_mid_stream_keeps_exactly_once(stack, victim):
    stack.router()
    stack.store()
    stack.ingest()
    speed = "6000"  # ~9 h of event time in ~5 s
    for robot in ROBOTS:
        stack.publisher(robot, "--speed", speed)
    victim_name = "pub-robot2" if victim.startswith("publisher") else victim
    proc = stack.procs[victim_name]
    # mid-stream: some messages of robot2 are acknowledged, the stream is not over
    wait_until(
        lambda: (
            "acked" in stack.procs["pub-robot2"].log()
            and " acked 0," not in stack.procs["pub-robot2"].log().splitlines()[-1]
        ),
        20,
        "robot2 to get acks",
        stack.logs,
    )
    time.sleep(0.5)
    assert stack.procs["pub-robot2"].alive(), "the stream ended before the kill"
    if victim == "publisher-sigterm":  # a clean stop: exit 0, the spool keeps the rest
        assert proc.terminate(10) == 0, proc.log()
        assert "stay in the spool" in proc.log()
    else:
        proc.kill9()
    time.sleep(0.5)
    if victim.startswith("publisher"):
        stack.publisher("robot2", "--speed", speed)
    elif victim == "ingest":
        stack.ingest()
    elif victim == "store":
        stack.store()
    else:
        stack.router()
    _wait_publishers(stack)
    if victim.startswith("publisher"):
        assert "unacknowledged" in stack.procs["pub-robot2"].log()
    _stop_all(stack)
    assert_exactly_once(expected_detections(ROBOTS), stored_detections(stack.root / "data"))


def test_bad_configuration_exits_2_with_one_line(stack):
    bad = stack.root / "bad.toml"
    bad.write_text("[site]\nbounds = [1, 0, 0, 1]\n")
    for argv in (
        ["-m", "whyte.ingest", "serve", "--config", str(bad)],
        ["-m", "whyte.store", "serve", "--config", str(bad)],
        ["-m", "whyte.ingest", "publish", "--config", str(bad), "--sim"],
        [
            "-m",
            "whyte.ingest",
            "publish",
            "--config",
            str(stack.config),
            "--sim",
            "--file",
            "x.txt",
        ],
        ["-m", "whyte.deploy.router", "--config", str(stack.root / "missing.toml")],
    ):
        proc = stack.start("bad", *argv)
        assert proc.wait(30) == 2, proc.log()
        lines = [line for line in proc.log().splitlines() if line.strip()]
        assert len(lines) == 1 and "error" in lines[0], lines


def test_publisher_exits_1_when_acks_never_come_and_resends_later(stack):
    stack.router()
    stack.ingest()  # no store: nothing is ever acknowledged
    pub = stack.publisher("robot1", "--ack-timeout", "1.5", robots=1, per_day=500.0)
    assert pub.wait(30) == 1, pub.log()
    errors = [line for line in pub.log().splitlines() if "error:" in line]
    assert len(errors) == 1 and "stay in the spool" in errors[0], pub.log()
    stack.store()
    again = stack.publisher("robot1", robots=1, per_day=500.0)  # the restart delivers them
    assert again.wait(30) == 0, again.log()
    assert "resending" in again.log()
    _stop_all(stack)
    assert_exactly_once(
        expected_detections(["robot1"], n_robots=1, per_day=500.0),
        stored_detections(stack.root / "data"),
    )
