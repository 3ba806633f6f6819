"""Launch harness of the data-path bus tests: real processes on a loopback router.

`Stack` writes one whyte.toml for a test (free port, temporary directories,
multicast off), starts the router, ingest, store and robot publishers as
``python -m ...`` subprocesses (stderr to a log file per process), and kills
whatever is left in `close()`. Waiting is always a poll with a deadline.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from whyte.core.processes import free_port, start_logged, stop, wait_until
from whyte.core.settings import dumps as dump_toml
from whyte.deploy.launch import sim_robot

REPO = Path(__file__).resolve().parents[1]
SITE = "site1"
START = "2026-03-02"  # a Monday, in the past (validation rejects the future)
START_T = 1772409600.0


class Proc:
    """One child process with its stderr in a file."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict[str, str]) -> None:
        self.name = name
        self.argv = argv
        self.log_path = log_path
        self.popen = start_logged(argv, log_path, env=env, cwd=REPO)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def kill9(self) -> None:
        if self.alive():
            self.popen.send_signal(signal.SIGKILL)
        self.popen.wait(10)

    def terminate(self, timeout: float = 10.0) -> int:
        """SIGTERM and wait; AssertionError (after a SIGKILL) if it hangs."""
        code, killed = stop(self.popen, timeout, signal.SIGTERM)
        if killed:
            raise AssertionError(
                f"{self.name} did not exit within {timeout} s of SIGTERM\n{self.log()[-3000:]}"
            )
        return code

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{self.name} still running after {timeout} s\n{self.log()[-3000:]}"
            ) from None

    def close(self) -> None:
        if self.alive():
            self.popen.kill()
            self.popen.wait(10)


class Stack:
    """The processes of one test, sharing one config file."""

    def __init__(self, root: Path, **settings: dict[str, Any]) -> None:
        self.root = Path(root)
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        sections: dict[str, dict[str, Any]] = {
            "site": {
                "id": SITE,
                "tz": "UTC",
                "keys_dir": str(self.root / "keys"),
                "state_dir": str(self.root / "state"),
            },
            "bus": {"connect": [self.endpoint], "multicast": False},
            "ingest": {
                "spool_dir": str(self.root / "spool"),
                "dead_letter_dir": str(self.root / "dead"),
                "batch_age_s": 60.0,
                "spool_fsync": False,
                "retransmit_s": 1.0,
                "progress_s": 1.0,
                "ack_timeout_s": 60.0,
            },
            "store": {
                "data_dir": str(self.root / "data"),
                "fsync": False,
                "ack_repeat_s": 0.5,
                "progress_s": 1.0,
                "close_grace_s": 60.0,
                "dead_letter_dir": str(self.root / "store-dead"),
            },
            "trainer": {"snapshot_dir": str(self.root / "snapshots")},
        }
        for section, values in settings.items():
            sections.setdefault(section, {}).update(values)
        self.config = self.root / "whyte.toml"
        self.config.write_text(dump_toml(sections))
        self.env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
        self.env = {k: v for k, v in self.env.items() if not k.startswith("WHYTE_")}
        self.procs: dict[str, Proc] = {}
        self._starts: dict[str, int] = {}

    # -- processes -------------------------------------------------------------------
    def start(self, name: str, *argv: str) -> Proc:
        n = self._starts.get(name, 0) + 1
        self._starts[name] = n
        old = self.procs.get(name)
        if old is not None:
            old.close()
        proc = Proc(name, [sys.executable, *argv], self.root / f"{name}.{n}.log", self.env)
        self.procs[name] = proc
        return proc

    def whyte_query(self, *argv: str) -> subprocess.CompletedProcess:
        """`whyte-query ARGV --config <this stack's config>`, run to completion."""
        return subprocess.run(
            [sys.executable, "-m", "whyte.query.cli", *argv, "--config", str(self.config)],
            cwd=REPO,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=30,
        )

    def router(self) -> Proc:
        proc = self.start(
            "router",
            "-m",
            "whyte.deploy.router",
            "--listen",
            self.endpoint,
            "--config",
            str(self.config),
        )
        wait_until(
            lambda: "listening on" in proc.log() or not proc.alive(),
            20,
            "the router to listen",
            proc.log,
        )
        assert proc.alive(), proc.log()
        return proc

    def ingest(self, name: str = "ingest") -> Proc:
        proc = self.start(
            name,
            "-m",
            "whyte.ingest",
            "serve",
            "--config",
            str(self.config),
            "--set",
            f"ingest.ident={name}",
        )
        wait_until(
            lambda: "serving site" in proc.log() or not proc.alive(),
            20,
            f"{name} to serve",
            proc.log,
        )
        assert proc.alive(), proc.log()
        return proc

    def store(self) -> Proc:
        proc = self.start(
            "store",
            "-m",
            "whyte.store",
            "serve",
            "--config",
            str(self.config),
            "--set",
            "store.ident=store",
        )
        wait_until(
            lambda: "serving site" in proc.log() or not proc.alive(),
            20,
            "the store to serve",
            proc.log,
        )
        assert proc.alive(), proc.log()
        return proc

    def publisher(
        self,
        robot: str,
        *extra: str,
        robots: int = 3,
        per_day: float = 9000.0,
        speed: float = 0.0,
        seed: int = 7,
        days: float = 1.0,
    ) -> Proc:
        argv = sim_robot(
            self.config, robot, robots, days, per_day, START, speed, "--seed", str(seed), *extra
        )
        return self.start(f"pub-{robot}", *argv[1:])  # start adds the interpreter

    def client_config(self):
        """A zenoh client config for the test itself, from the stack's whyte.toml."""
        from whyte.core.bus import zenoh_config
        from whyte.core.settings import load

        return zenoh_config(load(self.config, environ={}).bus)

    def trust(self, role: str = "trainer"):
        """The verifier of the stack's signatures (its keys directory), as processes use it."""
        from whyte.core.settings import load
        from whyte.core.signing import Verifier

        return Verifier.for_site(load(self.config, environ={}).site, role)

    def signer(self, role: str = "trainer"):
        """Signs as the stack's `role` (the key the process makes on first start, made now)."""
        from whyte.core.signing import Signer, ensure_key

        return Signer(ensure_key(self.root / "keys", SITE, role)[0], role)

    def logs(self) -> str:
        return "\n".join(f"--- {p.name} ---\n{p.log()[-2500:]}" for p in self.procs.values())

    def close(self) -> None:
        for proc in self.procs.values():
            proc.close()


# -- expected and stored contents -------------------------------------------------------


def expected_detections(
    robots: list[str], n_robots: int = 3, per_day: float = 9000.0, seed: int = 7
) -> dict[str, np.ndarray]:
    """Per robot, the (t, x, y) rows the simulator gives it (what the publisher sends)."""
    from whyte.ingest.publisher import sim_source

    out = {}
    for robot in robots:
        source = sim_source(robot, n_robots, 1.0, seed, per_day, START_T, "UTC")
        out[robot] = np.column_stack([source.t, source.x, source.y])
    return out


def stored_detections(data_dir: Path) -> dict[str, np.ndarray]:
    """Per robot, the (t, x, y) rows held by the shards (read-only view)."""
    from whyte.store.reader import ShardReader

    reader = ShardReader(data_dir, SITE)
    rows: dict[str, list[np.ndarray]] = {}
    for info in reader.days():
        day = reader.read_day(info.day)
        for code, robot in enumerate(day.robots):
            keep = day.robot == code
            rows.setdefault(robot, []).append(
                np.column_stack([day.t[keep], day.x[keep], day.y[keep]])
            )
    return {robot: np.concatenate(parts) for robot, parts in rows.items()}


def sorted_rows(rows: np.ndarray) -> np.ndarray:
    return rows[np.lexsort(rows.T[::-1])]


def assert_exactly_once(expected: dict[str, np.ndarray], stored: dict[str, np.ndarray]) -> None:
    for robot, want in expected.items():
        have = stored.get(robot, np.empty((0, 3)))
        assert have.shape == want.shape, (
            f"{robot}: {len(have)} detections stored, {len(want)} published"
        )
        assert np.array_equal(sorted_rows(have), sorted_rows(want)), f"{robot}: contents differ"
