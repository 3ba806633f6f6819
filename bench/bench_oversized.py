"""Memory of the router and of ingest under hostile oversized puts (docs/attacks.md).

    python bench/bench_oversized.py [--puts 20] [--mb 900] [--bound-mb 32] [--unbounded 0]

Starts `python -m whyte.deploy.router` and `whyte-ingest serve` on a free
loopback port with ``bus.max_message_bytes = --bound-mb`` and puts `--puts`
messages of `--mb` MB on a robot's detection key from a plain client (what a
stranger, or a robot within its ACL grant, can do). zenoh must drop each of
them before it is reassembled. Reported, per process: RSS before (the
baseline of the same run), peak RSS during (VmHWM), RSS 5 s after, the ratio
peak / before; whether a normal message still gets through afterwards, and
ingest's received/rejected counters (the oversized puts must never reach it).
``--unbounded N`` repeats the run with zenoh's default bound (1 GiB) and N
puts, for comparison (needs several GB of free memory). Exits 0: it reports.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SITE = "bench"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.1)


def ingest_status(session) -> dict:
    for reply in session.get(f"whyte/{SITE}/status/ingest/*", timeout=3.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_string())
    return {}


def run(puts: int, mb: int, bound: int, root: Path) -> dict:
    import zenoh

    from whyte.core.bus import build_config
    from whyte.core.settings import dumps
    from whyte.formats import wire

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = root / f"whyte-{bound}.toml"
    config.write_text(
        dumps(
            {
                "site": {"id": SITE, "keys_dir": str(root / "keys")},
                "bus": {"connect": [endpoint], "max_message_bytes": bound},
                "router": {"listen": [endpoint]},
                "ingest": {
                    "dead_letter_dir": str(root / "dead"),
                    "max_bytes": min(4 << 20, bound),
                    "ident": "bench",
                },
            }
        )
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    logs = [open(root / f"{name}-{bound}.log", "w") for name in ("router", "ingest")]  # noqa: SIM115
    router = subprocess.Popen(
        [sys.executable, "-m", "whyte.deploy.router", "--config", str(config)],
        env=env,
        stderr=logs[0],
    )
    ingest = None
    try:
        time.sleep(0.1)
        wait_for(lambda: socket.socket().connect_ex(("127.0.0.1", port)) == 0, 20, "the router")
        ingest = subprocess.Popen(
            [sys.executable, "-m", "whyte.ingest", "serve", "--config", str(config)],
            env=env,
            stderr=logs[1],
        )
        wait_for(lambda: "serving site" in (root / f"ingest-{bound}.log").read_text(), 30, "ingest")
        conf = build_config("", "client", [], [endpoint], False, max(bound, 1 << 30))
        pids = {"router": router.pid, "ingest": ingest.pid}
        before = {n: proc_kib(p, "VmRSS") for n, p in pids.items()}
        payload = b"\0" * (mb * 1_000_000)
        key = f"whyte/{SITE}/robots/robot1/detections"
        with zenoh.open(conf) as session:
            wait_for(lambda: ingest_status(session), 20, "ingest's status")
            started = time.monotonic()
            for _ in range(puts):
                session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            del payload
            sent_s = time.monotonic() - started
            # afterwards a normal (if invalid) message still arrives and is counted
            session.put(key, wire.encode(wire.Ack(SITE, "robot1", 0, [])))
            wait_for(lambda: ingest_status(session).get("received", 0) >= 1, 30, "a small put")
            time.sleep(5.0)
            after = {n: proc_kib(p, "VmRSS") for n, p in pids.items()}
            peak = {n: proc_kib(p, "VmHWM") for n, p in pids.items()}
            counters = ingest_status(session)
        return {
            "bound_mb": bound / (1 << 20),
            "puts": puts,
            "put_mb": mb,
            "sent_s": round(sent_s, 1),
            "before_mb": {n: round(v / 1024) for n, v in before.items()},
            "peak_mb": {n: round(v / 1024) for n, v in peak.items()},
            "after_mb": {n: round(v / 1024) for n, v in after.items()},
            "peak_over_before": {n: round(peak[n] / before[n], 2) for n in pids},
            "ingest_received": counters.get("received"),
            "ingest_rejected": counters.get("rejected"),
            "alive": router.poll() is None and ingest.poll() is None,
        }
    finally:
        for proc in (ingest, router):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(20)
        for handle in logs:
            handle.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--puts", type=int, default=20)
    parser.add_argument("--mb", type=int, default=900, help="size of each put, MB")
    parser.add_argument("--bound-mb", type=int, default=32, help="bus.max_message_bytes, MiB")
    parser.add_argument("--unbounded", type=int, default=0, help="puts with zenoh's default bound")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="whyte-oversized-") as tmp:
        results = [run(args.puts, args.mb, args.bound_mb << 20, Path(tmp))]
        if args.unbounded:
            results.append(run(args.unbounded, args.mb, 1 << 30, Path(tmp)))
    for r in results:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
