"""What the fleet security costs: raw batches through a site router, plain TCP vs TLS + ACL.

    python bench/bench_fleet_tls.py [--count 3000] [--batch 1000]

Generates a one-site fleet (`whyte-fleet generate`) in a temporary
directory, then for each mode starts a router, a subscriber with the ingest
identity on ``whyte/bench/robots/*/detections`` and a publisher with the robot
identity putting `--count` encoded detection batches (BLOCK) on its own key:

- ``tcp``: the router and clients without any security (as deploy/router.json5),
  shared memory off (the generated configs turn it off, and a robot on its own
  machine could not use it anyway),
- ``tls``: the generated router config (TLS with mTLS, user/password, access
  control) and the generated client configs.

Prints batches/s and detections/s received per mode and the ratio. Exits 0.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from whyte.core.processes import free_port, port_open, wait_until  # noqa: E402

SITE = "bench"
KEY = f"whyte/{SITE}/robots/robot1/detections"


def client_config(config: str, endpoint: str):

    from whyte.core.bus import build_config

    conf = build_config(config or "", "client", [], [endpoint])
    conf.insert_json5("transport/shared_memory/enabled", "false")  # measure the link itself
    return conf


def role_sub(config: str, endpoint: str, expect: int, out: str) -> int:
    import threading

    import zenoh

    done, times = threading.Event(), []

    def on_sample(sample: zenoh.Sample) -> None:
        times.append(time.perf_counter())
        if len(times) >= expect:
            done.set()

    with zenoh.open(client_config(config, endpoint)) as session:
        sub = session.declare_subscriber(f"whyte/{SITE}/robots/*/detections", on_sample)
        Path(out + ".ready").touch()
        done.wait(120)
        sub.undeclare()
    Path(out).write_text(
        json.dumps(
            {"n": len(times), "first": times[0] if times else 0, "last": times[-1] if times else 0}
        )
    )
    return 0


def role_pub(config: str, endpoint: str, count: int, size: int) -> int:
    import numpy as np
    import zenoh

    from whyte.formats import wire

    rng = np.random.default_rng(1)
    x, y = rng.uniform(-7, 9, size), rng.uniform(-1.5, 1.5, size)
    t = 1772409600.0 + np.sort(rng.uniform(0, 1.0, size))
    payload = wire.encode(wire.DetectionBatch(SITE, "robot1", "map", 0, t, x, y))
    with zenoh.open(client_config(config, endpoint)) as session:
        pub = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        with contextlib.suppress(TimeoutError):  # unmatched: put anyway, the count will say
            wait_until(lambda: pub.matching_status.matching, 15, "a subscriber", interval_s=0.02)
        for _ in range(count):
            pub.put(payload)
        time.sleep(0.5)
        pub.undeclare()
    return 0


def run_mode(mode: str, port: int, fleet: Path, work: Path, count: int, size: int) -> dict:
    """One measurement; `port` is the inventory's router port in mode tls."""
    me = [sys.executable, __file__]
    if mode == "tls":
        endpoint = f"tls/127.0.0.1:{port}"
        router = [
            sys.executable,
            "-m",
            "whyte.deploy.router",
            "--config",
            str(fleet / SITE / "router" / "whyte.toml"),
        ]
        sub_conf = str(fleet / SITE / "services" / "bench-ingest" / "zenoh.json5")
        pub_conf = str(fleet / SITE / "robots" / "robot1" / "zenoh.json5")
    else:
        endpoint = f"tcp/127.0.0.1:{port}"
        router = [sys.executable, "-m", "whyte.deploy.router", "--listen", endpoint]
        sub_conf = pub_conf = ""
    out = str(work / f"{mode}.json")
    procs = [
        subprocess.Popen(router, cwd=REPO, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    ]
    try:
        wait_until(lambda: port_open(port), 15, f"the router on port {port}")
        procs.append(
            subprocess.Popen(
                [
                    *me,
                    "--role",
                    "sub",
                    "--config",
                    sub_conf,
                    "--endpoint",
                    endpoint,
                    "--count",
                    str(count),
                    "--out",
                    out,
                ],
                cwd=REPO,
            )
        )
        with contextlib.suppress(TimeoutError):  # not ready: run anyway, the count will say
            wait_until(Path(out + ".ready").exists, 20, "the subscriber")
        subprocess.run(
            [
                *me,
                "--role",
                "pub",
                "--config",
                pub_conf,
                "--endpoint",
                endpoint,
                "--count",
                str(count),
                "--batch",
                str(size),
            ],
            cwd=REPO,
            timeout=180,
            check=True,
        )
        procs[1].wait(120)
        got = json.loads(Path(out).read_text())
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
    span = max(got["last"] - got["first"], 1e-9)
    return {
        "mode": mode,
        "received": got["n"],
        "batches_s": got["n"] / span,
        "detections_s": got["n"] * size / span,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--count", type=int, default=3000)
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--role", help=argparse.SUPPRESS)
    parser.add_argument("--config", default="", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "sub":
        return role_sub(args.config, args.endpoint, args.count, args.out)
    if args.role == "pub":
        return role_pub(args.config, args.endpoint, args.count, args.batch)
    from whyte.deploy.fleet.cli import main as fleet_main

    work = Path(tempfile.mkdtemp(prefix="whyte-bench-tls-"))
    try:
        port = free_port()
        (work / "fleet.toml").write_text(
            f'[[site]]\nid = "{SITE}"\nrouter = "127.0.0.1:{port}"\nrobots = ["robot1"]\n'
            'service = [{name = "bench-ingest", role = "ingest"}]\n'
        )
        assert (
            fleet_main(
                ["generate", "--inventory", str(work / "fleet.toml"), "--out", str(work / "fleet")]
            )
            == 0
        )
        results = [
            run_mode(mode, p, work / "fleet", work, args.count, args.batch)
            for mode, p in (("tcp", free_port()), ("tls", port))
        ]
        for r in results:
            print(
                f"{r['mode']}: {r['received']} batches, {r['batches_s']:.0f} batches/s, "
                f"{r['detections_s'] / 1e6:.2f} M detections/s"
            )
        print(f"tls/tcp ratio: {results[1]['detections_s'] / results[0]['detections_s']:.2f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
