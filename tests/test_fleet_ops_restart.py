"""A site that survives its operator: services started in any order wait for what they need,
`whyte-stack up` comes back on a site with a week of days and a model on disk, restarts a
child killed with SIGKILL without losing a detection, and status fails while one is down."""

from __future__ import annotations

import re
import subprocess
import time
from pathlib import Path

import pytest
import zenoh
from bus_stack import (
    SITE,
    START_T,
    Stack,
    assert_exactly_once,
    expected_detections,
    stored_detections,
    wait_until,
)

from whyte.core import keys
from whyte.core.settings import load
from whyte.formats.wire import CoverageReport, DetectionBatch
from whyte.ingest.sim import BOUNDS, Simulator
from whyte.query import snapshot
from whyte.query.status import by_process
from whyte.store.engine import ShardStore
from whyte.trainer.cli import main as trainer_main
from whyte.trainer.serve import SnapshotArchive

WEEK_T = START_T - 14 * 86_400.0  # Monday 2026-02-16, two weeks before the robots' day
STACK_SETTINGS = {"model": {"select": False}, "trainer": {"days": 7}}
SERVICES = ("router", "ingest", "store", "trainer")


def write_week(data_dir: Path) -> list[str]:
    """Seven closed days of one robot written straight into shards (as the store would)."""
    sample = Simulator(seed=3, detections_per_day=3000.0, tz="UTC").sample(
        WEEK_T, 7.0, weekdays_only=False
    )
    with ShardStore(data_dir, SITE, "UTC") as shards:
        seq = 0
        for lo in range(0, sample.t.size, 500):
            part = slice(lo, lo + 500)
            shards.append(
                DetectionBatch(
                    SITE, "archive", "map", seq, sample.t[part], sample.x[part], sample.y[part]
                )
            )
            seq += 1
        for a, b in sample.coverage:
            shards.append(CoverageReport(SITE, "archive", seq, float(a), float(b), BOUNDS))
            seq += 1
        closed = shards.close_days_before(WEEK_T + 8 * 86_400.0)
    assert len(closed) == 7, closed
    return closed


def train_offline(stack: Stack, monkeypatch, tmp_path: Path) -> int:
    """v1 trained on the week, archived (signed) where the trainer keeps its snapshots."""
    out = tmp_path / "v1.whyte"
    monkeypatch.setenv("WHYTE_TRAINER_SOURCE", "local")
    assert trainer_main(["run-once", "--config", str(stack.config), "--out", str(out)]) == 0
    monkeypatch.delenv("WHYTE_TRAINER_SOURCE")
    data = out.read_bytes()
    SnapshotArchive.from_settings(load(stack.config, environ={})).save(1, data)
    return snapshot.snapshot_version(data)


def answering(stack: Stack) -> dict[str, dict]:
    try:
        with zenoh.open(stack.client_config()) as session:
            return by_process(session, SITE, timeout_s=1.0)
    except zenoh.ZError:
        return {}


def served_model(stack: Stack) -> int | None:
    with zenoh.open(stack.client_config()) as session:
        for reply in session.get(keys.model(SITE, "main"), timeout=2.0):
            if reply.ok is not None:
                return snapshot.snapshot_version(reply.ok.payload.to_bytes())
    return None


def status_code(stack: Stack) -> tuple[int, str]:
    done = stack.whyte_query("status", "--reply-timeout", "2")
    return done.returncode, done.stdout


def pid_of(status: dict) -> int:
    """The pid in a status ident (`<host>-<pid>`), or the router's own field."""
    return int(status.get("pid") or str(status["ident"]).rsplit("-", 1)[1])


def service(stack: Stack, name: str, *argv: str):
    module = {"store": "whyte.store", "ingest": "whyte.ingest", "trainer": "whyte.trainer"}[name]
    return stack.start(name, "-m", module, "serve", "--config", str(stack.config), *argv)


@pytest.mark.bus
def test_services_start_in_any_order_and_status_fails_while_one_is_down(stack):
    ingest = service(stack, "ingest")
    trainer = service(stack, "trainer")
    for proc in (ingest, trainer):  # no router yet: they wait, saying for what
        wait_until(
            lambda p=proc: f"waiting for the router at {stack.endpoint}" in p.log(),
            30,
            f"{proc.name} to wait for the router",
            proc.log,
        )
    stack.router()
    wait_until(
        lambda: "waiting for the store: no store answered" in trainer.log(),
        30,
        "the trainer to wait for the store",
        trainer.log,
    )
    assert ingest.alive() and trainer.alive()
    code, out = status_code(stack)
    assert code == 1 and f"MISSING {SITE} store" in out
    store = stack.store()
    wait_until(lambda: status_code(stack)[0] == 0, 40, "a healthy status", stack.logs)
    assert "not retraining: no newly closed day yet" in trainer.log()
    store.kill9()
    code, out = status_code(stack)
    assert code == 1 and f"MISSING {SITE} store" in out and "not healthy" in out


@pytest.mark.bus
def test_stack_up_comes_back_on_a_site_with_a_week_and_restarts_what_is_killed(
    stack, monkeypatch, tmp_path
):
    write_week(stack.root / "data")
    version = train_offline(stack, monkeypatch, tmp_path)
    with stack.config.open("a") as config:
        config.write(f'[router]\nlisten = ["{stack.endpoint}"]\n')
    up = stack.start("up", "-m", "whyte.deploy.stack", "up", "--config", str(stack.config))
    started = time.monotonic()
    try:
        wait_until(lambda: set(SERVICES) <= set(answering(stack)), 30, "all four to answer", up.log)
        took = time.monotonic() - started
        assert served_model(stack) == version
        assert status_code(stack)[0] == 0
        print(f"restart of a site with 7 days and v{version}: all four answered in {took:.1f} s")
        for robot in ("robot1", "robot2"):
            stack.publisher(robot, "--speed", "2400", robots=2)  # 9 h watched in ~14 s
        for name in ("store", "ingest", "router", "trainer"):
            kill_and_see_restarted(stack, up, name)
        for robot in ("robot1", "robot2"):
            assert stack.procs[f"pub-{robot}"].wait(120) == 0, stack.logs()
        data_dir = stack.root / "data"
        assert_exactly_once(
            expected_detections(["robot1", "robot2"], n_robots=2), stored_detections(data_dir)
        )
    finally:
        code = up.terminate(60)
    assert code == 0, up.log()[-3000:]
    log = up.log()
    assert "stopped: trainer 0, ingest 0, store 0, router 0" in log, log[-3000:]


def kill_and_see_restarted(stack: Stack, up, name: str) -> None:
    before = wait_until(lambda: answering(stack).get(name), 30, f"{name} to answer", up.log)
    pid = pid_of(before)
    killed = time.monotonic()
    subprocess.run(["kill", "-9", str(pid)], check=True)
    wait_until(
        lambda: (
            (now := answering(stack).get(name))
            and now.get("restarts", 0) > before.get("restarts", 0)
        ),
        60,
        f"{name} to be restarted and answer",
        up.log,
    )
    assert re.search(rf"\[stack\] {name} exited with code -9: restarting in \d+ s", up.log())
    assert f"[stack] {name} restarted (restart 1, pid " in up.log()
    print(f"{name}: killed with SIGKILL, answering again {time.monotonic() - killed:.1f} s later")
