"""The process harness (whyte.core.processes) and the package's import graph."""

from __future__ import annotations

import ast
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from whyte.core.processes import (
    RESTARTS_ENV,
    Backoff,
    RestartPolicy,
    Supervisor,
    free_port,
    peak_rss_bytes,
    port_open,
    python_module,
    start_logged,
    stop,
    supervisor_restarts,
    wait_until,
)

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {top: f"whyte.{top}" for top in ("core", "formats", "query", "ingest", "store")}
PACKAGES |= {"whyte": "whyte", "ros": "whyte.ros", "deploy": "whyte.deploy"}
PACKAGES |= {"trainer": "whyte.trainer", "query": "whyte.query"}

# a child that says it is ready, then ignores SIGINT until killed
STUBBORN = (
    "import signal, sys, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
    "print('ready', flush=True); print('to stderr', file=sys.stderr, flush=True); time.sleep(60)"
)


def test_free_port_is_free_and_port_open_sees_a_listener():
    port = free_port()
    assert not port_open(port)
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", port))
        listener.listen()
        assert port_open(port)


def test_wait_until_returns_the_first_true_value_and_names_what_timed_out():
    values = iter([0, None, "", {"done": 1}])
    assert wait_until(lambda: next(values), 5, "a value", interval_s=0.001) == {"done": 1}
    with pytest.raises(TimeoutError, match=r"after 0.05 s waiting for nothing\nthe log tail"):
        wait_until(lambda: False, 0.05, "nothing", lambda: "the log tail", interval_s=0.01)


def test_start_logged_appends_both_streams_and_stop_kills_what_ignores_sigint(tmp_path):
    log = tmp_path / "child.log"
    log.write_text("earlier run\n")
    process = start_logged([sys.executable, "-c", STUBBORN], log, cwd=tmp_path)
    wait_until(lambda: "to stderr" in log.read_text(), 30, "the child's lines")
    assert log.read_text().splitlines() == ["earlier run", "ready", "to stderr"]
    code, killed = stop(process, grace_s=0.3)
    assert killed and code == -signal.SIGKILL
    assert stop(process) == (code, False)  # already gone: nothing sent


def test_stop_asks_first_and_reports_the_exit_code():
    process = subprocess.Popen(python_module("http.server", "--help"), stdout=subprocess.DEVNULL)
    process.wait(30)
    assert stop(process) == (0, False)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    code, killed = stop(sleeper, grace_s=30, sig=signal.SIGTERM)
    assert (code, killed) == (-signal.SIGTERM, False)


def test_supervisor_keeps_stdout_relays_stderr_and_stops_in_reverse_order(tmp_path):
    log_path = tmp_path / "relay.log"
    with log_path.open("w") as log, Supervisor(log=log) as supervisor:
        first = supervisor.start("first", [sys.executable, "-c", STUBBORN])
        supervisor.start("second", [sys.executable, "-c", "import time; time.sleep(60)"])
        wait_until(lambda: first.lines == ["ready"], 30, "first's stdout line")
        wait_until(lambda: "[first] to stderr" in log_path.read_text(), 30, "the relayed line")
        assert supervisor.exited() == []
        started = time.monotonic()
        codes = supervisor.stop_all(grace_s=0.5)
    assert list(codes) == ["second", "first"]
    assert not any(relay.is_alive() for relay in first.relays)  # every line was relayed
    assert codes == {"second": -signal.SIGINT, "first": -signal.SIGKILL}
    assert time.monotonic() - started < 30
    assert "[stack] first did not stop within 0 s: killed" in log_path.read_text()


def test_backoff_doubles_up_to_its_bound_and_starts_over_on_reset():
    backoff = Backoff(first_s=0.5, max_s=3.0)
    assert [backoff.next_delay() for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    backoff.reset()
    assert backoff.next_delay() == 0.5


# a child that says how often it was restarted, then crashes (exit 3)
CRASHING = (
    f"import os; print(os.environ.get('{RESTARTS_ENV}', '0'), flush=True); raise SystemExit(3)"
)


def test_supervisor_restarts_a_crashed_child_with_backoff_then_gives_up(tmp_path):
    log_path = tmp_path / "relay.log"
    policy = RestartPolicy(first_delay_s=0.01, max_delay_s=0.04, burst=4, window_s=60)
    with log_path.open("w") as log, Supervisor(log=log, restart=policy) as supervisor:
        child = supervisor.start("flaky", [sys.executable, "-c", CRASHING])
        reason = wait_until(supervisor.supervise, 60, "the supervisor to give up", interval_s=0.01)
    assert child.restarts == 3 and child.lines == ["0", "1", "2", "3"]
    assert reason == "flaky crashed 4 times within 60 s (last exit code 3): stopping the stack"
    text = log_path.read_text()
    delays = re.findall(r"\[stack\] flaky exited with code 3: restarting in ([\d.]+) s", text)
    assert delays == ["0.01", "0.02", "0.04"]
    assert "[stack] flaky restarted (restart 3, pid " in text


@pytest.mark.parametrize("code", [0, 2])
def test_a_clean_exit_or_a_refused_config_is_not_restarted(code):
    with Supervisor(restart=RestartPolicy(first_delay_s=0.01)) as supervisor:
        child = supervisor.start("once", [sys.executable, "-c", f"raise SystemExit({code})"])
        reason = wait_until(supervisor.supervise, 30, "the exit to be noticed", interval_s=0.01)
    assert reason == f"once exited with code {code}: stopping the stack" and child.restarts == 0


def test_supervisor_restarts_reads_only_a_count():
    assert supervisor_restarts({RESTARTS_ENV: "4"}) == 4
    assert supervisor_restarts({RESTARTS_ENV: "-1; rm"}) == supervisor_restarts({}) == 0


def test_peak_rss_grows_with_what_this_process_touches():
    before = peak_rss_bytes()
    block = bytearray(64 << 20)  # 64 MiB, written so that it is resident
    block[::4096] = b"x" * len(block[::4096])
    assert peak_rss_bytes() >= before and peak_rss_bytes() > 64 << 20


def _module_name(path: Path) -> str:
    top, *rest = path.relative_to(REPO).with_suffix("").parts
    name = ".".join([PACKAGES[top], *rest])
    return name.removesuffix(".__init__")


def _imports(path: Path, modules: set[str]) -> set[str]:
    """whyte modules `path` imports, at the top or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        else:
            continue
        found |= {name for name in names if name in modules}
    return found


def test_no_whyte_module_imports_one_that_imports_it_back():
    sources = [p for top in PACKAGES for p in (REPO / top).rglob("*.py")]
    names = {_module_name(p): p for p in sources}
    graph = {name: _imports(path, set(names)) - {name} for name, path in names.items()}
    done: set[str] = set()

    def visit(name: str, trail: list[str]) -> None:
        if name in trail:
            cycle = [*trail[trail.index(name) :], name]
            raise AssertionError("import cycle: " + " -> ".join(cycle))
        if name in done:
            return
        for other in sorted(graph[name]):
            visit(other, [*trail, name])
        done.add(name)

    for name in sorted(graph):
        visit(name, [])
    assert "whyte.deploy.launch" in graph["whyte.deploy.stack"]
    assert "whyte.deploy.launch" in graph["whyte.deploy.demo"]
