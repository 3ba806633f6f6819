"""Chaos: one stream, every process killed with SIGKILL once, in turn; still exactly once.

Opt-in (about 20 s): ``WHYTE_CHAOS=1 pytest tests/test_bus_chaos.py``. The default
suite proves each kill separately (test_bus_datapath.py).
"""

from __future__ import annotations

import os
import time

import pytest
from bus_stack import assert_exactly_once, expected_detections, stored_detections

pytestmark = [
    pytest.mark.bus,
    pytest.mark.skipif(
        not os.environ.get("WHYTE_CHAOS"), reason="opt-in: set WHYTE_CHAOS=1 (about 20 s)"
    ),
]

ROBOTS = ["robot1", "robot2", "robot3"]


def test_kill_everything_in_turn(stack):
    stack.router()
    stack.store()
    stack.ingest()
    speed = "2500"  # ~9 h of event time in ~13 s
    for robot in ROBOTS:
        stack.publisher(robot, "--speed", speed)
    for victim in ("ingest", "store", "router", "pub-robot1", "store", "pub-robot3"):
        time.sleep(1.5)
        assert stack.procs[victim].alive(), f"{victim} ended before its kill\n{stack.logs()}"
        stack.procs[victim].kill9()
        time.sleep(0.3)
        if victim == "router":
            stack.router()
        elif victim == "store":
            stack.store()
        elif victim == "ingest":
            stack.ingest()
        else:
            stack.publisher(victim.removeprefix("pub-"), "--speed", speed)
    for robot in ROBOTS:
        assert stack.procs[f"pub-{robot}"].wait(90) == 0, stack.logs()
    for name in ("ingest", "store", "router"):
        assert stack.procs[name].terminate(10) == 0
    assert_exactly_once(expected_detections(ROBOTS), stored_detections(stack.root / "data"))
