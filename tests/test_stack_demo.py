"""`whyte-stack`: the demo's summary adds up; `up` starts everything and Ctrl-C stops it."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys

import pytest
import zenoh
from bus_stack import REPO, Stack, wait_until

from whyte.query.status import by_process

pytestmark = pytest.mark.bus


def test_a_shortened_demo_accounts_for_every_published_detection(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "whyte.deploy.stack",
            "demo",
            "--days",
            "2.6",
            "--speed",
            "40000",
            "--robots",
            "2",
            "--json",
            "--dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout)
    assert summary["published"] == summary["stored"] + summary["rejected"] + summary["duplicates"]
    assert summary["adds_up"]
    robots_sent = sum(r["detections_sent"] for r in summary["robots"].values())
    assert summary["stored"] == robots_sent + summary["visitor"]["valid"]
    assert summary["rejected"] >= summary["visitor"]["invalid"]
    assert summary["duplicates"] >= summary["visitor"]["duplicate"]
    versions = [s["version"] for s in summary["snapshots"]]
    assert versions and versions == sorted(versions)
    assert all(s["periods_s"] is not None for s in summary["snapshots"])
    assert set(summary["maps"]) == {"morning", "afternoon"}
    assert summary["maps"]["morning"]["correlation"] > 0.5  # the model knows where people walk
    # the summary waited for the last publication: versions and retrains match the log
    log = done.stderr
    announced = [int(v) for v in re.findall(r"^\[trainer\] \S+: published v(\d+):", log, re.M)]
    refused = re.findall(r"^\[trainer\] \S+: not published", log, re.M)
    assert versions == announced, log[-3000:]
    assert summary["retrains"] == len(announced) + len(refused)
    # progress lines name the replayed local day; the maps share one scale
    assert re.search(r"^\[robot1\] .*; replaying (Mon|Tue|Wed) 20\d\d-\d\d-\d\d ", log, re.M)
    for m in summary["maps"].values():
        assert "both maps on one scale, legend: " in m["text"]
        assert f"(max {m['scale_max']:.3g}: predicted " in m["text"]


def test_up_starts_every_process_and_ctrl_c_stops_them_cleanly(tmp_path):
    stack = Stack(tmp_path)
    with stack.config.open("a") as config:
        config.write(f'[router]\nlisten = ["{stack.endpoint}"]\n')
    up = subprocess.Popen(
        [sys.executable, "-m", "whyte.deploy.stack", "up", "--config", str(stack.config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        conf = stack.client_config()

        def answering() -> set[str]:
            try:
                with zenoh.open(conf) as session:
                    return set(by_process(session, "site1", timeout_s=1.0))
            except zenoh.ZError:
                return set()

        wait_until(
            lambda: {"store", "ingest", "trainer"} <= answering(),
            60,
            "store, ingest and trainer to answer status queries",
        )
        up.send_signal(signal.SIGINT)
        _, err = up.communicate(timeout=60)
        assert up.returncode == 0, err[-3000:]
        assert "stopped: trainer 0, ingest 0, store 0, router 0" in err
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
