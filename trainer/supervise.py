"""Run whyte processes as children: prefixed logs, readiness polling, clean stop.

Children are started with ``subprocess`` (never ``fork`` after a zenoh session
exists in this process) and stopped with SIGINT, then SIGKILL after a grace
period, in the reverse order of their start.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TextIO


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_until(
    condition: Callable[[], bool], timeout_s: float, what: str, interval_s: float = 0.05
) -> None:
    """Poll `condition` until true; raise TimeoutError naming `what` after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(interval_s)


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    lines: list[str] = field(default_factory=list)  # stdout lines (kept for the caller)


class Supervisor:
    """Starts children, relays their stderr prefixed with their name, stops them all."""

    def __init__(self, log: TextIO = sys.stderr, quiet: bool = False) -> None:
        self.children: list[Child] = []
        self._log = log
        self._quiet = quiet
        self._lock = threading.Lock()

    def start(self, name: str, argv: Sequence[str], env: dict[str, str] | None = None) -> Child:
        process = subprocess.Popen(
            list(argv),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )
        child = Child(name, process)
        self.children.append(child)
        for stream, is_log in ((process.stderr, True), (process.stdout, False)):
            threading.Thread(target=self._relay, args=(child, stream, is_log), daemon=True).start()
        return child

    def _relay(self, child: Child, stream: TextIO, is_log: bool) -> None:
        for line in stream:
            line = line.rstrip("\n")
            if not is_log:
                child.lines.append(line)
            if is_log and not self._quiet:
                with self._lock:
                    print(f"[{child.name}] {line}", file=self._log, flush=True)

    def exited(self) -> list[Child]:
        """Children that have exited (crashed or finished)."""
        return [c for c in self.children if c.process.poll() is not None]

    def stop(self, child: Child, grace_s: float = 10.0) -> int:
        if child.process.poll() is None:
            child.process.send_signal(signal.SIGINT)
            try:
                child.process.wait(grace_s)
            except subprocess.TimeoutExpired:
                self._say(f"{child.name} did not stop within {grace_s:.0f} s: killed")
                child.process.kill()
                child.process.wait()
        return child.process.returncode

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


def python_module(module: str, *args: str) -> list[str]:
    """argv to run `python -m module args...` with this interpreter."""
    return [sys.executable, "-m", module, *args]
