"""Load and faults soak of a two-site fleet on loopback: exactly once under kills and cuts.

    python bench/soak_fleet.py [--robots 20] [--seconds 40] [--rate 250000] [--seed 1]
                               [--faults all|none|ingest,store,...] [--unsigned]
                               [--json FILE] [--keep DIR]

Two sites (``north``, ``south``), each with its own Python zenoh router, ingest
and store; the south router links to the north router through a TCP relay owned
by this script (so the link can be cut and restored); one trainer at north.
``--robots`` robot publishers (the real ``whyte-ingest publish``, disk spool,
retransmission) split over the sites replay seeded ``.npy`` detection files,
paced so that together they offer ``--rate`` detections/s for ``--seconds``.

Faults at seeded random moments of the load window (each once): kill -9 of an
ingest, a store, the trainer, a site router and a robot (each restarted after
``--down`` s, like systemd's ``Restart=on-failure``), a cut of the router link
(restored after 3 s) and a full disk under the south store (its data directory
is a tmpfs, filled for 4 s; needs root, else reported as not injected).

Afterwards every site's shards are compared with the robots' files: detections
lost and duplicated (both must be 0). Prints the results table: offered and
stored rates (total, per site, per robot), recovery time of each fault, peak
memory (VmHWM) per process. Exits 0 when nothing was lost or duplicated.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from whyte.core.processes import free_port, start_logged, wait_until  # noqa: E402

SITES = ("north", "south")
DAY_T = 1772409600.0  # 2026-03-02 00:00 UTC: inside the validation window
EVENT_T0 = DAY_T + 9 * 3600.0  # replays start at 09:00
EVENT_SPAN_S = 9 * 3600.0  # and cover 9 hours of event time
STEADY = 4  # spooled messages per robot at the paced rate: 1-3 in steady state (acks every 0.2 s)
FAULTS = ("ingest", "store", "trainer", "router", "robot", "link", "disk")


# -- processes ------------------------------------------------------------------------
class Proc:
    """A child process (``python -m ...``) logging to a file; restartable with its argv."""

    def __init__(self, name: str, argv: list[str], logdir: Path, env: dict[str, str]) -> None:
        self.name, self.argv, self.logdir, self.env = name, argv, logdir, env
        self.starts = 0
        self.popen: subprocess.Popen | None = None
        self.hwm_kb = 0  # peak VmHWM over every incarnation
        self.start()

    def start(self) -> None:
        self.starts += 1
        self.popen = start_logged(
            [sys.executable, *self.argv],
            self.logdir / f"{self.name}.{self.starts}.log",
            self.env,
            REPO,
            new_session=True,  # its own group, like a cgroup
        )

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def kill9(self) -> None:
        """SIGKILL to the process group (the trainer's fit worker too), as systemd would."""
        if self.popen is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGKILL)
            self.popen.wait(10)

    def stop(self, timeout: float = 15.0) -> int | None:
        if not self.alive():
            return self.popen.returncode if self.popen else None
        self.popen.send_signal(signal.SIGINT)
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill9()
            return None
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGKILL)  # leftovers of the group

    def sample_memory(self) -> None:
        if not self.alive():
            return
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{self.popen.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    self.hwm_kb = max(self.hwm_kb, int(line.split()[1]))

    def log_tail(self, n: int = 2000) -> str:
        path = self.logdir / f"{self.name}.{self.starts}.log"
        return path.read_text(errors="replace")[-n:] if path.exists() else ""


class LinkRelay:
    """A TCP relay between two routers: `cut` drops every connection and refuses new ones."""

    def __init__(self, port: int, upstream: int) -> None:
        self.port, self.upstream = port, upstream
        self._lock = threading.Lock()
        self._conns: list[socket.socket] = []
        self._listener: socket.socket | None = None
        self.cuts = 0
        self.restore()

    def restore(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(16)
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def cut(self) -> None:
        self.cuts += 1
        with self._lock:
            listener, self._listener = self._listener, None
            conns, self._conns = self._conns, []
        for sock in [listener, *conns]:
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)
                sock.close()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            try:
                server = socket.create_connection(("127.0.0.1", self.upstream), timeout=5)
                server.settimeout(None)
            except OSError:
                client.close()
                continue
            with self._lock:
                if self._listener is not listener:
                    client.close()
                    server.close()
                    return
                self._conns += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for sock in (src, dst):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self.cut()


# -- data --------------------------------------------------------------------------------
def robot_files(directory: Path, robots: list[str], per_robot: int, seed: int) -> dict[str, Path]:
    """Seeded t, x, y arrays (unique, sorted times over the event span), one file per robot."""
    rng = np.random.default_rng(seed)
    files = {}
    for robot in robots:
        t = np.unique(EVENT_T0 + rng.uniform(0.0, EVENT_SPAN_S, per_robot))
        while t.size < per_robot:  # float collisions are astronomically rare; stay exact
            t = np.unique(np.concatenate([t, EVENT_T0 + rng.uniform(0, EVENT_SPAN_S, 8)]))
        t = t[:per_robot]
        rows = np.column_stack(
            [t, rng.uniform(-7.5, 9.5, per_robot), rng.uniform(-1.5, 14.5, per_robot)]
        )
        path = directory / f"{robot}.npy"
        np.save(path, rows)
        files[robot] = path
    return files


def compare(
    files: dict[str, Path], site_of: dict[str, str], data_dirs: dict[str, Path]
) -> dict[str, dict[str, int]]:
    """Per robot: published, stored, lost, duplicated, altered (compared with the files)."""
    from whyte.store.reader import ShardReader

    stored: dict[str, list[np.ndarray]] = {}
    for site, directory in data_dirs.items():
        reader = ShardReader(directory, site)
        for info in reader.days():
            day = reader.read_day(info.day)
            for code, robot in enumerate(day.robots):
                keep = day.robot == code
                stored.setdefault(robot, []).append(
                    np.column_stack([day.t[keep], day.x[keep], day.y[keep]])
                )
    out = {}
    for robot, path in files.items():
        want = np.load(path)
        have = np.concatenate(stored.get(robot, [np.empty((0, 3))]))
        have = have[np.argsort(have[:, 0], kind="stable")]
        unique_t, first = np.unique(have[:, 0], return_index=True)
        lost = int(np.setdiff1d(want[:, 0], unique_t).size)
        extra = int(np.setdiff1d(unique_t, want[:, 0]).size)
        matched = have[first][np.isin(unique_t, want[:, 0])]
        altered = int((~np.all(matched == want[np.isin(want[:, 0], unique_t)], axis=1)).sum())
        out[robot] = {
            "site": site_of[robot],
            "published": int(want.shape[0]),
            "stored": int(have.shape[0]),
            "lost": lost,
            "duplicated": int(have.shape[0] - unique_t.size),
            "foreign": extra,
            "altered": altered,
        }
    return out


# -- the observer (a zenoh client per site, in this process) ----------------------------------
class Observer:
    """Polls both sites' status queryables; keeps the timeline of stored detections."""

    def __init__(self, endpoints: dict[str, str]) -> None:
        import zenoh

        from whyte.core.bus import build_config

        self.zenoh = zenoh
        self.sessions = {}
        for site, endpoint in endpoints.items():
            self.sessions[site] = zenoh.open(build_config("", "client", [], [endpoint]))
        self.timeline: list[tuple[float, dict[str, int]]] = []  # (t, site -> stored detections)
        self.latest: dict[str, dict[str, dict]] = {s: {} for s in endpoints}

    def status(
        self, via: str, site: str, what: str = "**", timeout: float = 1.0
    ) -> dict[str, dict]:
        replies = {}
        try:
            for reply in self.sessions[via].get(f"whyte/{site}/status/{what}", timeout=timeout):
                if reply.ok is not None:
                    with contextlib.suppress(ValueError):
                        replies[str(reply.ok.key_expr)] = json.loads(reply.ok.payload.to_bytes())
        except Exception:  # a router being killed: no answer this time
            return {}
        return replies

    def poll(self) -> None:
        counts = {}
        for site in self.sessions:
            replies = self.status(site, site)
            if replies:
                self.latest[site] = replies
            stores = [s for s in replies.values() if s.get("process") == "store"]
            counts[site] = stores[0].get("detections", 0) if stores else -1
        self.timeline.append((time.monotonic(), counts))

    def stored(self, site: str) -> int:
        for _, counts in reversed(self.timeline):
            if counts.get(site, -1) >= 0:
                return counts[site]
        return 0

    def close(self) -> None:
        for session in self.sessions.values():
            session.close()


# -- the fleet ------------------------------------------------------------------------------
@dataclass
class Fault:
    kind: str
    target: str
    at: float  # seconds into the load
    injected: float | None = None  # monotonic
    ended: float | None = None  # restart / restore moment (monotonic)
    recovered: float | None = None
    caught_up: float | None = None  # the robots' spool backlog back to the steady level
    backlog0: int | None = None  # their backlog (messages) when the fault was injected
    backlog_peak: int = 0  # the most seen from then until caught up
    detail: str = ""

    def row(self) -> dict[str, Any]:
        def since_end(t: float | None) -> float | None:
            return None if self.ended is None or t is None else round(t - self.ended, 1)

        down = None if self.injected is None or self.ended is None else self.ended - self.injected
        return {
            "fault": self.kind,
            "target": self.target,
            "at_s": round(self.at, 1),
            "down_s": None if down is None else round(down, 1),
            "recover_s": since_end(self.recovered),
            "caught_up_s": since_end(self.caught_up),
            "backlog_before": self.backlog0,
            "backlog_peak": self.backlog_peak,
            "detail": self.detail,
        }


@dataclass
class Fleet:
    root: Path
    robots: int
    seconds: float
    rate: float
    seed: int
    down_s: float
    procs: dict[str, Proc] = field(default_factory=dict)
    faults: list[Fault] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.logs = self.root / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("WHYTE_")}
        self.env.update(PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        self.ports = {site: free_port() for site in SITES}
        self.relay_port = free_port()
        self.names = [f"r{i + 1:02d}" for i in range(self.robots)]
        self.site_of = {r: SITES[i % 2] for i, r in enumerate(self.names)}
        self.data = {site: self.root / site / "data" for site in SITES}
        self.tmpfs: Path | None = None
        self.relay: LinkRelay | None = None
        self.observer: Observer | None = None
        self.restarts: list[dict[str, Any]] = []  # by the supervisor (exit != 0)
        self.cli: dict[str, Any] = {}  # whyte-query fleet/status seen at 90 % of the load
        self._exited: dict[str, float] = {}
        self.signed = True  # acks and models signed and verified (--unsigned: the baseline)

    # -- set-up ---------------------------------------------------------------------------
    def config(self, site: str) -> Path:
        path = self.root / f"{site}.toml"
        if path.exists():
            return path
        base = self.root / site
        path.write_text(f"""[site]
id = "{site}"
tz = "UTC"
keys_dir = "{self.root / "keys"}"
signed = {"true" if self.signed else "false"}
[bus]
connect = ["tcp/127.0.0.1:{self.ports[site]}"]
multicast = false
[router]
listen = ["tcp/127.0.0.1:{self.ports[site]}"]
[ingest]
spool_dir = "{base / "spool"}"
dead_letter_dir = "{base / "dead"}"
batch_size = 1000
batch_age_s = 600.0
spool_fsync = false
ack_timeout_s = 300.0
progress_s = 5.0
[store]
data_dir = "{self.data[site]}"
close_grace_s = 86400.0
progress_s = 5.0
[trainer]
snapshot_dir = "{base / "snapshots"}"
""")
        return path

    def start(self, name: str, *argv: str) -> Proc:
        proc = Proc(name, list(argv), self.logs, self.env)
        self.procs[name] = proc
        return proc

    def wait_log(self, proc: Proc, text: str, timeout: float = 30.0) -> None:
        with contextlib.suppress(TimeoutError):
            wait_until(
                lambda: text in proc.log_tail(100_000) or not proc.alive(),
                timeout,
                f"{proc.name} to say {text!r}",
                interval_s=0.1,
            )
        if text not in proc.log_tail(100_000):
            raise RuntimeError(f"{proc.name} did not say {text!r}:\n{proc.log_tail()}")

    def mount_disk(self, size_mb: int) -> bool:
        """The south store's data directory on a tmpfs (for the disk-full fault)."""
        directory = self.data["south"]
        directory.mkdir(parents=True, exist_ok=True)
        if os.geteuid() != 0 or shutil.which("mount") is None:
            return False
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(directory)],
            capture_output=True,
            timeout=30,
        )
        if done.returncode == 0:
            self.tmpfs = directory
        return self.tmpfs is not None

    def up(self, files: dict[str, Path]) -> None:
        north, south = SITES
        self.relay = LinkRelay(self.relay_port, self.ports[north])
        for site in SITES:
            argv = [
                "-m",
                "whyte.deploy.router",
                "--config",
                str(self.config(site)),
                "--ident",
                "router",
            ]
            if site == south:
                argv += ["--connect", f"tcp/127.0.0.1:{self.relay_port}"]
            self.wait_log(self.start(f"router-{site}", *argv), "listening on")
        for site in SITES:
            self.wait_log(
                self.start(
                    f"store-{site}",
                    "-m",
                    "whyte.store",
                    "serve",
                    "--config",
                    str(self.config(site)),
                    "--set",
                    "store.ident=store",
                ),
                "serving site",
            )
            self.wait_log(
                self.start(
                    f"ingest-{site}",
                    "-m",
                    "whyte.ingest",
                    "serve",
                    "--config",
                    str(self.config(site)),
                    "--set",
                    "ingest.ident=ingest",
                ),
                "serving site",
            )
        self.wait_log(
            self.start(
                "trainer", "-m", "whyte.trainer", "serve", "--config", str(self.config(north))
            ),
            "serving site",
            60,
        )
        self.observer = Observer({s: f"tcp/127.0.0.1:{self.ports[s]}" for s in SITES})
        speed = EVENT_SPAN_S / self.seconds
        for robot in self.names:
            self.start(
                f"robot-{robot}",
                "-m",
                "whyte.ingest",
                "publish",
                "--config",
                str(self.config(self.site_of[robot])),
                "--robot",
                robot,
                "--file",
                str(files[robot]),
                "--start",
                "2026-03-02",
                "--speed",
                f"{speed:.3f}",
            )

    # -- faults -----------------------------------------------------------------------------
    def plan_faults(self, kinds: list[str], rng: random.Random) -> None:
        moments = sorted(rng.uniform(0.15, 0.75) * self.seconds for _ in kinds)
        order = list(kinds)
        rng.shuffle(order)
        for kind, at in zip(order, moments, strict=True):
            if kind in ("ingest", "store", "router"):
                target = f"{kind}-{rng.choice(SITES)}"
            elif kind == "robot":
                target = f"robot-{rng.choice(self.names)}"
            elif kind == "disk":
                target = "store-south"
            elif kind == "link":
                target = "south-north"
            else:
                target = "trainer"
            self.faults.append(Fault(kind, target, at))

    def backlog(self, fault: Fault) -> int | None:
        """Spooled, unacknowledged messages of the robots a data-path fault touches."""
        if fault.kind in ("link", "trainer"):
            return None
        if fault.kind == "robot":
            robot = fault.target.removeprefix("robot-")
            site, robots = self.site_of[robot], {robot}
        else:
            site = "south" if fault.kind == "disk" else fault.target.split("-")[-1]
            robots = {r for r in self.names if self.site_of[r] == site}
        return sum(
            int(s.get("backlog", 0))
            for s in self.observer.latest[site].values()
            if s.get("process") == "robot" and s.get("ident") in robots
        )

    def inject(self, fault: Fault) -> None:
        fault.backlog0 = self.backlog(fault)
        fault.injected = time.monotonic()
        if fault.kind == "link":
            self.relay.cut()
            fault.detail = "relay closed 3 s"
        elif fault.kind == "disk":
            if self.tmpfs is None:
                fault.detail = "not injected: needs root and mount for a tmpfs"
                fault.injected = None
                return
            fault.detail = f"filled {fill(self.tmpfs) / 1e6:.0f} MB for 4 s"
        else:
            self.procs[fault.target].kill9()
            fault.detail = "kill -9"

    def end(self, fault: Fault) -> None:
        """Restart what was killed, restore the link, free the disk."""
        fault.ended = time.monotonic()
        if fault.kind == "link":
            self.relay.restore()
        elif fault.kind == "disk":
            said = [s for s in self.observer.status("south", "south", "store/*").values()]
            (self.tmpfs / "filler").unlink(missing_ok=True)
            if said:
                fault.detail += (
                    f"; status said failing {said[0].get('failing_s')} s, "
                    f"{said[0].get('store_errors')} store errors"
                )
        else:
            self.procs[fault.target].start()

    def supervise(self, at: float, down: set[str]) -> None:
        """systemd's Restart=on-failure, RestartSec=2: restart what exited non-zero.

        (A process restarted while its router is down exits 2 at once: zenoh clients
        fail in open(); the supervisor starts it again.)
        """
        for name, proc in self.procs.items():
            code = proc.popen.poll()
            if name in down or code in (None, 0):
                self._exited.pop(name, None)
                continue
            first = self._exited.setdefault(name, time.monotonic())
            if time.monotonic() - first >= 2.0:
                self.restarts.append({"process": name, "exit": code, "at_s": round(at, 1)})
                self._exited.pop(name)
                proc.start()

    def snapshot_cli(self) -> None:
        """``whyte-query fleet --all`` and ``status --all`` through the north router."""
        for command in ("fleet", "status"):
            done = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "whyte.query.cli",
                    command,
                    "--all",
                    "--json",
                    "--config",
                    str(self.config("north")),
                ],
                cwd=REPO,
                env=self.env,
                capture_output=True,
                text=True,
                timeout=60,
            )
            with contextlib.suppress(ValueError):
                self.cli[command] = json.loads(done.stdout)
            (self.root / f"{command}.txt").write_text(done.stdout + done.stderr)

    def annotate(self, fault: Fault) -> None:
        """What the restarted process said about its recovery."""
        if fault.kind == "robot":
            text = self.procs[fault.target].log_tail(100_000)
            match = re.search(r"resending (\d+) unacknowledged messages", text)
            fault.detail += f"; restart resent {match.group(1) if match else 0} spooled messages"
        elif fault.kind == "store":
            text = self.procs[fault.target].log_tail(100_000)
            match = re.search(r"torn bytes cut (\d+)", text)
            fault.detail += f"; recovery cut {match.group(1) if match else '?'} torn bytes"

    def fault_duration(self, fault: Fault) -> float:
        return {"link": 3.0, "disk": 4.0}.get(fault.kind, self.down_s)

    def recovered(self, fault: Fault, baseline: dict[str, int]) -> bool:
        """The fault's own health check (see the module docstring of the results)."""
        obs = self.observer
        if fault.kind == "link":
            return bool(obs.status("south", "north", "router/*", timeout=0.5))
        if fault.kind == "trainer":
            return bool(obs.status("north", "north", "trainer/*", timeout=0.5))
        site = "south" if fault.kind == "disk" else fault.target.split("-")[-1]
        if fault.kind == "robot":
            robot = fault.target.removeprefix("robot-")
            site = self.site_of[robot]
            replies = obs.status(site, site, f"robot/{robot}", timeout=0.5)
            return any(r.get("acked", 0) > 0 for r in replies.values())
        stores = [s for s in obs.latest[site].values() if s.get("process") == "store"]
        healthy = bool(stores) and stores[0].get("failing_s") is None
        if fault.kind in ("ingest", "router"):
            name = "ingest" if fault.kind == "ingest" else "router"
            healthy = healthy and bool(obs.status(site, site, f"{name}/*", timeout=0.5))
        return healthy and obs.stored(site) > baseline.get(site, 0)

    # -- the run -------------------------------------------------------------------------------
    def run_load(self) -> dict[str, Any]:
        """Drive faults on schedule while robots publish; return when every robot is done."""
        robots = [self.procs[f"robot-{r}"] for r in self.names]
        t0 = time.monotonic()
        pending = list(self.faults)
        active: list[tuple[Fault, dict[str, int]]] = []
        restored: list[tuple[Fault, dict[str, int]]] = []
        done_at: dict[str, float] = {}
        deadline = t0 + self.seconds * 2 + 120
        cli = threading.Thread(target=self.snapshot_cli, daemon=True)
        while True:
            now = time.monotonic()
            self.observer.poll()
            for proc in self.procs.values():
                proc.sample_memory()
            if not cli.is_alive() and not self.cli and now - t0 >= 0.9 * self.seconds:
                cli.start()
            while pending and now - t0 >= pending[0].at:
                fault = pending.pop(0)
                baseline = {s: self.observer.stored(s) for s in SITES}
                self.inject(fault)
                if fault.injected is not None:
                    active.append((fault, baseline))
            for item in list(active):
                fault, baseline = item
                if now - fault.injected >= self.fault_duration(fault):
                    self.end(fault)
                    active.remove(item)
                    restored.append((fault, {s: self.observer.stored(s) for s in SITES}))
            for item in list(restored):
                if self.recovered(item[0], item[1]):
                    item[0].recovered = time.monotonic()
                    restored.remove(item)
                    self.annotate(item[0])
            for fault in self.faults:  # caught up: at most STEADY spooled messages per robot
                if fault.injected is not None and fault.caught_up is None:
                    now_backlog = self.backlog(fault)
                    fault.backlog_peak = max(fault.backlog_peak, now_backlog or 0)
                    n_robots = 1 if fault.kind == "robot" else self.robots // 2
                    if fault.recovered is not None and (
                        now_backlog is None or now_backlog <= STEADY * n_robots
                    ):
                        fault.caught_up = time.monotonic()
            self.supervise(now - t0, {f.target for f, _ in active})
            for robot, proc in zip(self.names, robots, strict=True):
                if robot not in done_at and proc.popen.poll() == 0:
                    done_at[robot] = now - t0
            if len(done_at) == len(robots) and not pending and not active and not restored:
                break
            if now > deadline:
                break
            time.sleep(0.25)
        return {
            "t0": t0,
            "done_at": done_at,
            "elapsed": time.monotonic() - t0,
            "codes": {r: p.popen.returncode for r, p in zip(self.names, robots, strict=True)},
        }

    def close(self) -> dict[str, int | None]:
        codes = {}
        for name in sorted(self.procs, key=lambda n: (n.startswith("router"), n)):
            codes[name] = self.procs[name].stop()
        if self.observer is not None:
            self.observer.close()
            self.observer = None
        if self.relay is not None:
            self.relay.close()
            self.relay = None
        if self.tmpfs is not None:
            (self.tmpfs / "filler").unlink(missing_ok=True)
        return codes

    def unmount(self) -> None:
        if self.tmpfs is not None:
            subprocess.run(["umount", "-l", str(self.tmpfs)], capture_output=True, timeout=30)
            self.tmpfs = None


def fill(directory: Path) -> int:
    """Write a filler file until ENOSPC; returns its size."""
    fd = os.open(directory / "filler", os.O_WRONLY | os.O_CREAT, 0o600)
    chunk, size = b"\0" * (1 << 20), 0
    try:
        while True:
            size += os.write(fd, chunk)
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
    finally:
        os.close(fd)
    return size


# -- the report ---------------------------------------------------------------------------
def rates(timeline: list[tuple[float, dict[str, int]]], t0: float) -> dict[str, Any]:
    """Stored detections/s: over the whole load and the best 5-s window, per site and total."""
    out: dict[str, Any] = {}
    points = [(t - t0, {s: max(c.get(s, -1), 0) for s in SITES}) for t, c in timeline]
    for key in (*SITES, "total"):
        series = [(t, sum(c.values()) if key == "total" else c[key]) for t, c in points]
        series = [
            (t, n)
            for i, (t, n) in enumerate(series)
            if n >= max((m for _, m in series[:i]), default=0)
        ]  # a restarting store
        moving = [(t, n) for t, n in series if n > 0]
        if len(moving) < 2:
            out[key] = {"mean": 0.0, "best_5s": 0.0}
            continue
        first, last = moving[0], max(moving, key=lambda p: p[1])
        best = 0.0
        for i, (t, n) in enumerate(series):
            later = [(u, m) for u, m in series[i:] if u - t >= 5.0]
            if later:
                u, m = later[0]
                best = max(best, (m - n) / (u - t))
        span = max(last[0] - first[0], 1e-9)
        out[key] = {
            "mean": (last[1] - first[1]) / span,
            "best_5s": best,
            "from_s": round(first[0], 1),
            "to_s": round(last[0], 1),
        }
    return out


def report(
    args: argparse.Namespace,
    fleet: Fleet,
    load: dict[str, Any],
    check: dict[str, dict[str, int]],
    per_robot_n: int,
    timeline: list[tuple[float, dict[str, int]]],
) -> dict[str, Any]:
    stored_rates = rates(timeline, load["t0"])
    total_pub = sum(c["published"] for c in check.values())
    per_robot_rates = {r: per_robot_n / t for r, t in load["done_at"].items() if t > 0}
    memory = {name: round(p.hwm_kb / 1024) for name, p in fleet.procs.items()}
    robot_mem = [v for k, v in memory.items() if k.startswith("robot-")]
    return {
        "robots": args.robots,
        "sites": len(SITES),
        "seconds": args.seconds,
        "seed": args.seed,
        "offered_rate": args.rate,
        "detections": total_pub,
        "lost": sum(c["lost"] for c in check.values()),
        "duplicated": sum(c["duplicated"] for c in check.values()),
        "altered": sum(c["altered"] + c["foreign"] for c in check.values()),
        "stored_rate": stored_rates,
        "per_robot_rate": {
            "min": min(per_robot_rates.values(), default=0.0),
            "median": float(np.median(list(per_robot_rates.values()) or [0])),
            "max": max(per_robot_rates.values(), default=0.0),
        },
        "robot_exit_codes": sorted(set(load["codes"].values()), key=str),
        "elapsed_s": round(load["elapsed"], 1),
        "faults": [f.row() for f in fleet.faults],
        "supervisor_restarts": fleet.restarts,
        "fleet_seen_from_north": fleet.cli.get("fleet", {}).get("sites"),
        "status_seen_from_north": _kinds(fleet.cli.get("status", {})),
        "peak_rss_mb": {k: v for k, v in memory.items() if not k.startswith("robot-")}
        | {
            "robot (max of all)": max(robot_mem, default=0),
            "robot (median)": float(np.median(robot_mem or [0])),
        },
        "per_robot": check,
    }


def _kinds(status: dict[str, Any]) -> dict[str, int]:
    """Processes per site and kind in a ``whyte-query status --json`` document."""
    out: dict[str, int] = {}
    for row in status.get("rows", []):
        key = f"{row['site']}/{row['process']}"
        out[key] = out.get(key, 0) + 1
    return out


def print_table(doc: dict[str, Any]) -> None:
    r = doc["stored_rate"]
    print(
        f"\nfleet soak: {doc['robots']} robots over {doc['sites']} sites, seed {doc['seed']}, "
        f"{doc['detections']:,} detections offered at {doc['offered_rate']:,.0f}/s for "
        f"{doc['seconds']:g} s; finished in {doc['elapsed_s']} s"
    )
    print("\n| measure | value |\n|---|---|")
    print(f"| detections published | {doc['detections']:,} |")
    print(f"| detections lost | {doc['lost']} |")
    print(f"| detections duplicated in the shards | {doc['duplicated']} |")
    print(f"| detections altered or foreign | {doc['altered']} |")
    for key in (*SITES, "total"):
        print(
            f"| stored rate {key}: mean / best 5 s | {r[key]['mean']:,.0f} / "
            f"{r[key]['best_5s']:,.0f} detections/s |"
        )
    p = doc["per_robot_rate"]
    print(
        f"| per robot, load start to last ack: min / median / max | {p['min']:,.0f} / "
        f"{p['median']:,.0f} / {p['max']:,.0f} detections/s |"
    )
    print(f"| robot exit codes | {doc['robot_exit_codes']} |")
    print(f"| `whyte-query fleet --all` via north at 90 % | {doc['fleet_seen_from_north']} |")
    print(f"| `whyte-query status --all` via north at 90 % | {doc['status_seen_from_north']} |")
    print(
        "\n| fault | target | at (s) | down (s) | flowing after (s) | caught up after (s) "
        "| detail |"
    )
    print("|---|---|---|---|---|---|---|")
    for f in doc["faults"]:
        caught = (
            "-"
            if f["backlog_before"] is None
            else (f"{f['caught_up_s']} (backlog {f['backlog_before']} → peak {f['backlog_peak']})")
        )
        print(
            f"| {f['fault']} | {f['target']} | {f['at_s']} | {f['down_s']} | "
            f"{f['recover_s']} | {caught} | {f['detail']} |"
        )
    for r in doc["supervisor_restarts"]:
        print(f"supervisor restarted {r['process']} (exit {r['exit']}) at {r['at_s']} s")
    print("\n| process | peak RSS (MB) |\n|---|---|")
    for name, mb in doc["peak_rss_mb"].items():
        print(f"| {name} | {mb} |")


# -- entry point ---------------------------------------------------------------------------
def parse_faults(text: str) -> list[str]:
    if text == "all":
        return list(FAULTS)
    if text == "none":
        return []
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in FAULTS]
    if bad:
        raise ValueError(f"--faults: unknown {', '.join(bad)}; known: {', '.join(FAULTS)}")
    return kinds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="soak_fleet.py", description=__doc__.split("\n")[0])
    parser.add_argument("--robots", type=int, default=20)
    parser.add_argument("--seconds", type=float, default=40.0, help="load window, s")
    parser.add_argument(
        "--rate", type=float, default=250_000.0, help="detections/s offered by all robots together"
    )
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--faults", default="all", help=f"all, none or some of {FAULTS}")
    parser.add_argument(
        "--down", type=float, default=1.0, help="seconds a killed process stays down"
    )
    parser.add_argument(
        "--unsigned",
        action="store_true",
        help="site.signed = false: acks and models unsigned (the baseline of the signing cost)",
    )
    parser.add_argument("--json", help="also write the results as JSON to this file")
    parser.add_argument("--keep", help="keep data and logs in this directory")
    args = parser.parse_args(argv)
    try:
        kinds = parse_faults(args.faults)
        if args.robots < 2 or args.seconds <= 0 or args.rate <= 0:
            raise ValueError("--robots must be >= 2, --seconds and --rate > 0")
    except ValueError as exc:
        print(f"soak_fleet.py: error: {exc}", file=sys.stderr)
        return 2
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="whyte-soak-"))
    root.mkdir(parents=True, exist_ok=True)
    per_robot = round(args.rate * args.seconds / args.robots)
    fleet = Fleet(root, args.robots, args.seconds, args.rate, args.seed, args.down)
    fleet.signed = not args.unsigned
    try:
        files = robot_files(root, fleet.names, per_robot, args.seed)
        south_mb = int(per_robot * (args.robots // 2) * 26 / 1e6 * 2) + 64
        if "disk" in kinds:
            fleet.mount_disk(south_mb)
        fleet.plan_faults(kinds, random.Random(args.seed))
        print(
            f"soak: {args.robots} robots x {per_robot:,} detections, {args.seconds:g} s at "
            f"{args.rate:,.0f}/s offered; faults {kinds}; data in {root}",
            file=sys.stderr,
        )
        fleet.up(files)
        load = fleet.run_load()
        timeline = fleet.observer.timeline
        codes = fleet.close()
        check = compare(files, fleet.site_of, fleet.data)
        doc = report(args, fleet, load, check, per_robot, timeline)
        doc["exit_codes"] = codes
    finally:
        fleet.close()
        fleet.unmount()
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    print_table(doc)
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1))
    return 0 if doc["lost"] == 0 and doc["duplicated"] == 0 and doc["altered"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
