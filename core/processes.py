"""Processes for the stack, the demo, the tests and the benches: start, wait, stop, measure.

One harness instead of a copy per caller. Children are started with
``subprocess`` (never ``fork`` after a zenoh session exists in this process):
either supervised (`Supervisor`: stderr relayed with a name prefix, stdout
lines kept) or with both streams appended to a log file (`start_logged`).
`stop` asks first (SIGINT by default) and kills after a grace period. Waiting
is always a poll with a deadline (`wait_until`), never a fixed sleep. Standard
library only, so every package (a query peer too) may import it.
"""

from __future__ import annotations

import os
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO, TypeVar

T = TypeVar("T")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    """True when something accepts TCP connections on host:port."""
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def wait_until(
    condition: Callable[[], T],
    timeout_s: float,
    what: str,
    detail: Callable[[], str] | None = None,
    interval_s: float = 0.05,
) -> T:
    """Poll `condition` until it returns something true, and return that.

    After `timeout_s` raise TimeoutError naming `what`, followed by `detail()`
    (e.g. the tail of a log) when given.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            extra = f"\n{detail()}" if detail is not None else ""
            raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}{extra}")
        time.sleep(interval_s)


@dataclass
class Backoff:
    """Delays that double from `first_s` up to `max_s` (retries and restarts), reset on success."""

    first_s: float = 0.5
    max_s: float = 10.0
    tries: int = 0

    def next_delay(self) -> float:
        delay = min(self.max_s, self.first_s * 2.0 ** min(self.tries, 30))
        self.tries += 1
        return delay

    def reset(self) -> None:
        self.tries = 0


def python_module(module: str, *args: str) -> list[str]:
    """argv to run `python -m module args...` with this interpreter."""
    return [sys.executable, "-m", module, *args]


def peak_rss_bytes() -> int:
    """This process's peak resident set size in bytes (what status replies report)."""
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # Linux: KiB


def start_logged(
    argv: Sequence[str],
    log_path: Path,
    env: Mapping[str, str] | None = None,
    cwd: Path | None = None,
    new_session: bool = False,
) -> subprocess.Popen:
    """Start `argv` with stdout and stderr appended to `log_path` and no stdin.

    `new_session` puts the child in its own process group (so that a kill of
    the group reaches its own children, as a cgroup would).
    """
    with Path(log_path).open("ab") as log:  # the child holds its own copy of the descriptor
        return subprocess.Popen(
            list(argv),
            cwd=cwd,
            env=None if env is None else dict(env),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=log,
            start_new_session=new_session,
        )


def stop(
    process: subprocess.Popen, grace_s: float = 10.0, sig: int = signal.SIGINT
) -> tuple[int, bool]:
    """Send `sig`, wait `grace_s`, then SIGKILL; return (exit code, whether it was killed)."""
    if process.poll() is not None:
        return process.returncode, False
    process.send_signal(sig)
    try:
        return process.wait(grace_s), False
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait(), True


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    lines: list[str] = field(default_factory=list)  # stdout lines (kept for the caller)
    relays: list[threading.Thread] = field(default_factory=list)  # readers of its pipes
    argv: list[str] = field(default_factory=list)  # how to start it again
    env: dict[str, str] = field(default_factory=dict)
    restarts: int = 0
    crashes: list[float] = field(default_factory=list)  # monotonic times, within the window
    restart_at: float | None = None  # when a crashed child is due to start again


@dataclass(frozen=True)
class RestartPolicy:
    """systemd's ``Restart=on-failure`` with ``StartLimitBurst``/``StartLimitIntervalSec``.

    A child that exits non-zero (or by a signal) is started again after a
    delay doubling from `first_delay_s` to `max_delay_s`; `burst` crashes
    within `window_s` give up (the caller stops everything). A clean exit
    (code 0) is not restarted.
    """

    first_delay_s: float = 1.0
    max_delay_s: float = 30.0
    burst: int = 5
    window_s: float = 300.0
    final_codes: tuple[int, ...] = (0, 2)  # a clean stop; a refused config (a restart won't cure)


RESTARTS_ENV = "WHYTE_RESTARTS"  # how often the supervisor restarted this child (status shows it)


def supervisor_restarts(environ: Mapping[str, str] = os.environ) -> int:
    """How often this process was restarted by its `Supervisor` (0 when not supervised)."""
    text = environ.get(RESTARTS_ENV, "0")
    return int(text) if text.isdigit() else 0


class Supervisor:
    """Starts children, relays their stderr prefixed with their name, stops them all.

    Children stop with SIGINT, then SIGKILL after a grace period, in the
    reverse order of their start. With a `RestartPolicy`, `supervise` starts
    crashed children again.
    """

    def __init__(
        self, log: TextIO = sys.stderr, quiet: bool = False, restart: RestartPolicy | None = None
    ) -> None:
        self.children: list[Child] = []
        self._log = log
        self._quiet = quiet
        self._restart = restart
        self._lock = threading.Lock()

    def start(self, name: str, argv: Sequence[str], env: dict[str, str] | None = None) -> Child:
        child = Child(name, self._spawn(argv, env or {}), argv=list(argv), env=dict(env or {}))
        self.children.append(child)
        self._relay_all(child)
        return child

    @staticmethod
    def _spawn(argv: Sequence[str], env: Mapping[str, str]) -> subprocess.Popen:
        return subprocess.Popen(
            list(argv),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **env},
        )

    def _relay_all(self, child: Child) -> None:
        process = child.process
        child.relays = []
        for stream, is_log in ((process.stderr, True), (process.stdout, False)):
            relay = threading.Thread(target=self._relay, args=(child, stream, is_log), daemon=True)
            relay.start()
            child.relays.append(relay)

    def supervise(self, now: float | None = None) -> str | None:
        """Restart crashed children when due; the reason to stop everything, if one gave up."""
        now = time.monotonic() if now is None else now
        for child in self.exited():
            if child.restart_at is None:
                reason = self._crashed(child, now)
                if reason:
                    return reason
            elif now >= child.restart_at:
                self._restart_now(child)
        return None

    def _crashed(self, child: Child, now: float) -> str | None:
        """Note a child's exit: schedule its restart, or say why the stack must stop."""
        code = child.process.returncode
        policy = self._restart
        if policy is None or code in policy.final_codes:
            return f"{child.name} exited with code {code}: stopping the stack"
        child.crashes = [t for t in child.crashes if now - t < policy.window_s] + [now]
        if len(child.crashes) >= policy.burst:
            return (
                f"{child.name} crashed {len(child.crashes)} times within {policy.window_s:g} s "
                f"(last exit code {code}): stopping the stack"
            )
        delay = min(policy.max_delay_s, policy.first_delay_s * 2 ** (len(child.crashes) - 1))
        child.restart_at = now + delay
        self._say(f"{child.name} exited with code {code}: restarting in {delay:g} s")
        return None

    def _restart_now(self, child: Child) -> None:
        for relay in child.relays:
            relay.join(2.0)  # the dead child's last lines first
        child.restarts += 1
        child.restart_at = None
        env = {**child.env, RESTARTS_ENV: str(child.restarts)}
        child.process = self._spawn(child.argv, env)
        self._relay_all(child)
        self._say(f"{child.name} restarted (restart {child.restarts}, pid {child.process.pid})")

    def _relay(self, child: Child, stream: TextIO, is_log: bool) -> None:
        for line in stream:
            line = line.rstrip("\n")
            if not is_log:
                child.lines.append(line)
            if is_log and not self._quiet:
                with self._lock:
                    print(f"[{child.name}] {line}", file=self._log, flush=True)

    def exited(self) -> list[Child]:
        """Children that have exited (crashed or finished, restarted or not yet)."""
        return [c for c in self.children if c.process.poll() is not None]

    def stop(self, child: Child, grace_s: float = 10.0) -> int:
        """Stop `child`; return once its last lines are relayed (or a pipe stays open 2 s)."""
        code, killed = stop(child.process, grace_s)
        if killed:
            self._say(f"{child.name} did not stop within {grace_s:.0f} s: killed")
        for relay in child.relays:
            relay.join(2.0)  # a grandchild may still hold the pipe open
        return code

    def stop_all(self, grace_s: float = 10.0) -> dict[str, int]:
        codes = {}
        for child in reversed(self.children):
            codes[child.name] = self.stop(child, grace_s)
        return codes

    def _say(self, text: str) -> None:
        with self._lock:
            print(f"[stack] {text}", file=self._log, flush=True)

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
