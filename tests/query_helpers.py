"""Shared helpers of the query tests: models, snapshots and zenoh processes."""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path

import msgpack
import numpy as np

from whyte.core.processes import free_port, port_open, wait_until
from whyte.core.processes import stop as stop_process
from whyte.core.signing import ensure_key
from whyte.query.model import WhyteModel

__all__ = ["free_port", "wait_until"]  # the harness's, for the query tests

REPO = Path(__file__).resolve().parents[1]
DAY_S = 86_400.0
# (x, y, sd_x, sd_y, peak local hour, width h, weight) like ingest.sim's three flows
FLOWS = (
    (-4.5, 0.0, 2.0, 0.7, 8.75, 0.9, 8.0),
    (0.0, 8.0, 0.7, 3.0, 12.5, 0.8, 6.0),
    (5.5, 0.0, 2.2, 0.7, 17.0, 1.0, 7.0),
)


def handmade_model(utc_offset_h: float = 0.0, tz: str = "UTC") -> WhyteModel:
    """A daily model with one cluster per simulator flow (peaks 08:45, 12:30, 17:00 local)."""
    means, covs, alpha = [], [], []
    for x, y, sx, sy, hour, width_h, weight in FLOWS:
        phase = 2 * np.pi * ((hour - utc_offset_h) % 24) / 24
        angle_sd = 2 * np.pi * width_h / 24
        means.append([x, y, np.cos(phase), np.sin(phase)])
        covs.append(np.diag([sx**2, sy**2, angle_sd**2, angle_sd**2]))
        alpha.append(weight)
    return WhyteModel(
        [DAY_S],
        means,
        covs,
        alpha,
        cell_m=0.5,
        bin_s=600.0,
        metadata={"tz": tz, "bounds": [-8.0, 10.0, -2.0, 15.0]},
    )


# One signing-key directory for the helpers' routers, publishers and peers (the trainer
# key of every test site is made in it on first use), removed when the tests end.
KEYS = Path(tempfile.mkdtemp(prefix="whyte-test-keys-"))
atexit.register(shutil.rmtree, KEYS, True)
ensure_key(KEYS, "testsite", "trainer")  # before any verifier looks (they rescan once a second)
ENV = {**os.environ, "PYTHONPATH": str(REPO), "WHYTE_SITE_KEYS_DIR": str(KEYS)}


def trust():
    """The verifier the helpers' routers use: trainer keys in KEYS."""
    from whyte.core.signing import Verifier

    return Verifier(KEYS, "trainer")


def start_router(port: int, *extra: str) -> subprocess.Popen:
    """The project's router process on tcp/127.0.0.1:port (multicast off)."""
    return subprocess.Popen(
        [sys.executable, "-m", "whyte.deploy.router", "--listen", f"tcp/127.0.0.1:{port}", *extra],
        cwd=REPO,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def wait_port(port: int, timeout: float = 15.0) -> None:
    wait_until(lambda: port_open(port), timeout, f"something to listen on 127.0.0.1:{port}")


def stop(process: subprocess.Popen, timeout: float = 10.0) -> None:
    """SIGTERM (then SIGKILL after `timeout`), and close the pipes."""
    stop_process(process, timeout, signal.SIGTERM)
    _close_pipes(process)


def finish(process: subprocess.Popen, timeout: float = 10.0) -> tuple[int, str]:
    """Close stdin (the publisher helper then exits); return its exit code and stderr."""
    try:
        _, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        stop(process)
        raise
    _close_pipes(process)
    return process.returncode, err or ""


def _close_pipes(process: subprocess.Popen) -> None:
    for pipe in (process.stdin, process.stdout, process.stderr):
        if pipe is not None and not pipe.closed:
            with contextlib.suppress(BrokenPipeError):
                pipe.close()


def client_config(port: int):
    from whyte.core.bus import build_config

    return build_config("", "client", [], [f"tcp/127.0.0.1:{port}"])


def corrupt(data: bytes) -> bytes:
    """The same snapshot with one byte of its body flipped (the checksum must catch it)."""
    middle = len(data) // 2
    return data[:middle] + bytes([data[middle] ^ 0xFF]) + data[middle + 1 :]


def incompatible(data: bytes) -> bytes:
    """The same snapshot claiming a future format version."""
    import msgpack

    outer = msgpack.unpackb(data, raw=False)
    outer["whyte"] = 99
    return msgpack.packb(outer, use_bin_type=True)


def start_publisher(
    port: int,
    key: str,
    files: list[Path],
    serve: Path | None = None,
    subscribers: int = 1,
    sign: str = "",
) -> subprocess.Popen:
    """tests/query_publisher.py; `sign`: "" = with the trainer key in KEYS, "none" = unsigned,
    else the keys directory to sign with (a wrong key)."""
    command = [
        sys.executable,
        str(REPO / "tests" / "query_publisher.py"),
        "--connect",
        f"tcp/127.0.0.1:{port}",
        "--key",
        key,
        "--subscribers",
        str(subscribers),
    ]
    if serve is not None:
        command += ["--serve", str(serve)]
    command += ["--keys", sign or str(KEYS)]
    return subprocess.Popen(
        command + [str(f) for f in files],
        cwd=REPO,
        env=ENV,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def with_version(data: bytes, version: int, scale: float = 1.0) -> bytes:
    """A well-formed snapshot (valid checksum) of any version, weights scaled."""
    outer = msgpack.unpackb(data, raw=False)
    body = msgpack.unpackb(outer["body"], raw=False)
    body["v"] = version
    if scale != 1.0:
        alpha = np.frombuffer(body["a"], "<f4") * np.float32(scale)
        body["a"] = alpha.astype("<f4").tobytes()
    packed = msgpack.packb(body, use_bin_type=True)
    return msgpack.packb(
        {"whyte": outer["whyte"], "body": packed, "crc32": zlib.crc32(packed)}, use_bin_type=True
    )
