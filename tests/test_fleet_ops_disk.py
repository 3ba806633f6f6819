"""Disk faults, end to end, with the store's data directory on a small tmpfs.

Needs root and ``mount`` (skipped otherwise, with the reason). A full disk: the store
refuses loudly (a log line, ``store_errors``, ``last_error`` and ``failing_s`` in its
status, ``whyte-query status`` exits 1) and acknowledges nothing; the robots keep
spooling; after ``store.error_exit_s`` the store exits 1 (the supervisor restarts it);
when space returns everything spooled is stored, exactly once. A read-only data
directory at start: the store exits 2 with one error line.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
from bus_stack import (
    SITE,
    Stack,
    assert_exactly_once,
    expected_detections,
    stored_detections,
    wait_until,
)

pytestmark = pytest.mark.bus
ROBOTS = ["robot1", "robot2"]


def _mount(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(["mount", *argv], capture_output=True, text=True, timeout=30)


@contextlib.contextmanager
def tmpfs(path: Path, size: str = "8m"):
    """A tmpfs of `size` at `path` (skips the test when it cannot be mounted)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root and mount(8) for a small tmpfs data directory")
    path.mkdir(parents=True, exist_ok=True)
    done = _mount("-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path))
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.strip()}")
    try:
        yield path
    finally:
        _mount("-o", "remount,rw", str(path))
        subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=30)


def fill(directory: Path) -> Path:
    """Write a filler file until the file system is full (ENOSPC)."""
    path = directory / "filler"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    chunk = b"\0" * 65536
    try:
        while True:
            os.write(fd, chunk)
    except OSError as exc:
        assert exc.errno == errno.ENOSPC, exc
    finally:
        os.close(fd)
    return path


def status(stack: Stack, *argv: str) -> tuple[int, dict]:
    done = stack.whyte_query("status", "--json", "--reply-timeout", "3", *argv)
    return done.returncode, json.loads(done.stdout)


def of(doc: dict, process: str, ident: str | None = None) -> dict:
    return next(
        s
        for s in doc["status"].values()
        if s.get("process") == process and ident in (None, s.get("ident"))
    )


STACK_SETTINGS = {"store": {"error_exit_s": 6.0, "fsync": True}}


def test_full_disk_refuses_loudly_gives_up_then_a_restart_stores_everything_once(stack):
    with tmpfs(stack.root / "data") as data:
        stack.router()
        stack.store()
        stack.ingest()
        for robot in ROBOTS:  # ~9 h of watched event time in ~14 s
            stack.publisher(robot, "--speed", "2400", robots=2)
        wait_until(
            lambda: of(status(stack)[1], "store")["stored"] > 4,
            20,
            "the store to store",
            stack.logs,
        )

        filler = fill(data)  # the disk is full
        code, doc = wait_until(
            lambda: (r := status(stack))[0] == 1 and r,
            15,
            "status to report the failing store",
            stack.logs,
        )
        store = of(doc, "store")
        assert store["store_errors"] > 0 and "No space left" in store["last_error"]
        text = stack.whyte_query("status").stdout
        assert "not healthy: store writes failing" in text and "FAILING" in text
        assert "the store refuses data, writes fail" in stack.procs["store"].log()
        wait_until(
            lambda: sum(of(status(stack)[1], "robot", r)["backlog"] for r in ROBOTS) > 4,
            15,
            "robots to keep spooling",
            stack.logs,
        )
        acked = {r: of(status(stack)[1], "robot", r)["acked"] for r in ROBOTS}

        # after store.error_exit_s of failing writes the store exits 1 (systemd restarts it)
        assert stack.procs["store"].wait(20) == 1
        assert "exiting so that a restart recovers the shards" in stack.procs["store"].log()
        doc = status(stack)[1]
        assert {r: of(doc, "robot", r)["acked"] for r in ROBOTS} == acked  # nothing acked
        assert all(of(doc, "robot", r)["backlog"] for r in ROBOTS)

        filler.unlink()  # space returns; the supervisor's restart
        stack.store()
        for robot in ROBOTS:
            assert stack.procs[f"pub-{robot}"].wait(90) == 0, stack.logs()
        code, doc = status(stack, "--expect", "router,ingest,store")  # no trainer here
        assert of(doc, "store")["failing_s"] is None and "failing" not in doc["reason"]
        # healthy but for the robots: heard within the day, and gone now that they finished
        assert code == 1 and [m.split(" (")[0] for m in doc["missing"]] == [
            f"{SITE} robot {r}" for r in ROBOTS
        ]
        assert stack.procs["store"].terminate(20) == 0
        assert_exactly_once(expected_detections(ROBOTS, n_robots=2), stored_detections(data))


def test_an_unwritable_data_directory_stops_the_store_with_one_line(stack):
    with tmpfs(stack.root / "data", size="1m") as data:
        assert _mount("-o", "remount,ro", str(data)).returncode == 0
        stack.router()
        proc = stack.start("store", "-m", "whyte.store", "serve", "--config", str(stack.config))
        assert proc.wait(30) == 2
        lines = [line for line in proc.log().splitlines() if "error" in line]
        assert len(lines) == 1 and "Read-only file system" in lines[0], proc.log()
