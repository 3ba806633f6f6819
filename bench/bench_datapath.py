"""Benchmark of the data path: robot -> ingest -> store on loopback, 1000-detection batches.

    python bench/bench_datapath.py [--seconds 8] [--robots 2] [--batch 1000]

One run measures, through one Python zenoh router on 127.0.0.1:

1. the reference: raw zenoh publish -> receive of the same encoded batches
   (a plain BLOCK publisher, a plain subscriber that only counts; then one
   that also decodes each batch with `formats.wire.decode`), and
2. the product: `--robots` robot publishers (the real `ingest.publisher`
   library with its disk spool; batches pre-encoded) -> `whyte-ingest serve`
   -> `whyte-store serve` (fsync per its sync policy). Durable throughput is
   the detections the store acknowledged (acks cover only flushed, fsynced
   data) divided by the time from the first send to the last ack.

Prints detections/s of both, their ratio, the store's peak RSS and the shard
bytes per million detections. Exits 0 (it reports; it does not judge).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from whyte.core.processes import free_port, start_logged, stop, wait_until  # noqa: E402

SITE = "bench"
START_T = 1772409600.0  # 2026-03-02 00:00 UTC: inside the validation window


def batches(robot: str, count: int, size: int) -> list[bytes]:
    """`count` encoded batches of `size` detections with increasing event times."""
    import numpy as np

    from whyte.formats import wire

    rng = np.random.default_rng(1)
    x, y = rng.uniform(-7, 9, size), rng.uniform(-1.5, 1.5, size)
    offsets = np.sort(rng.uniform(0, 1.0, size))
    return [
        wire.encode(
            wire.DetectionBatch(SITE, robot, "map", seq, START_T + 3600 * 9 + seq + offsets, x, y)
        )
        for seq in range(count)
    ]


def client_config(endpoint: str):
    from whyte.core.bus import build_config

    return build_config("", "client", [], [endpoint])


# -- roles run as subprocesses ---------------------------------------------------------


def role_raw_sub(endpoint: str, expect: int, out: str, decode: bool) -> int:
    import zenoh

    from whyte.formats import wire

    got = {"n": 0, "bytes": 0, "first": 0.0, "last": 0.0}
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        if not got["n"]:
            got["first"] = now
        got["n"] += 1
        payload = sample.payload.to_bytes()
        got["bytes"] += len(payload)
        if decode:
            wire.decode(payload)
        got["last"] = now
        if got["n"] >= expect:
            done.set()

    with zenoh.open(client_config(endpoint)) as session:
        sub = session.declare_subscriber(f"whyte/{SITE}/raw/**", on_sample)
        Path(out + ".ready").write_text("1")
        done.wait(120)
        sub.undeclare()
    Path(out).write_text(json.dumps(got))
    return 0


def role_raw_pub(endpoint: str, count: int, size: int) -> int:
    import zenoh

    payloads = batches("raw", count, size)
    with zenoh.open(client_config(endpoint)) as session:
        pub = session.declare_publisher(
            f"whyte/{SITE}/raw/batches", congestion_control=zenoh.CongestionControl.BLOCK
        )
        time.sleep(0.5)
        for payload in payloads:
            pub.put(payload)
        time.sleep(0.5)
        pub.undeclare()
    return 0


def role_robot(
    endpoint: str, robot: str, count: int, size: int, spool: str, out: str, spool_fsync: bool
) -> int:
    import zenoh

    from whyte.core.signing import Verifier
    from whyte.ingest.publisher import Publisher, PublisherSettings
    from whyte.ingest.spool import Spool

    payloads = batches(robot, count, size)
    messages = ((seq, 0.0, "detections", payload, size) for seq, payload in enumerate(payloads))
    sp = Spool(Path(spool) / robot, max_bytes=64 << 20, fsync=spool_fsync)
    keys_dir = Path(spool).parent / "keys"  # the store's (site.keys_dir of the bench config)
    settings = PublisherSettings(retransmit_s=10.0, progress_s=1e9)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    with (
        zenoh.open(client_config(endpoint)) as session,
        Publisher(
            session, SITE, robot, sp, settings, lambda m: None, Verifier(keys_dir, "store")
        ) as publisher,
    ):
        Path(out + ".ready").write_text("1")
        wait_until(Path(out + ".go").exists, 600, "the go signal", interval_s=0.01)
        started = time.perf_counter()
        code = publisher.run(messages, 0.0, stop, wait=True, timeout_s=120.0)
        finished = time.perf_counter()
        counters = publisher.counters.as_dict()
    sp.close()
    Path(out).write_text(
        json.dumps({"code": code, "started": started, "finished": finished, **counters})
    )
    return 0


# -- orchestration --------------------------------------------------------------------


class Children:
    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.procs: list[subprocess.Popen] = []
        self.names: dict[int, str] = {}
        self.env = {**os.environ, "PYTHONPATH": str(REPO)}

    def start(self, name: str, *argv: str) -> subprocess.Popen:
        proc = start_logged([sys.executable, *argv], self.workdir / f"{name}.log", self.env, REPO)
        self.procs.append(proc)
        self.names[proc.pid] = name
        return proc

    def cpu(self) -> dict[str, float]:
        """CPU seconds (user + system) used so far by each live child, by name."""
        ticks = os.sysconf("SC_CLK_TCK")
        out = {}
        for proc in self.procs:
            try:
                fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            out[self.names[proc.pid]] = (int(fields[11]) + int(fields[12])) / ticks
        return out

    def close(self) -> None:
        for proc in reversed(self.procs):
            stop(proc, 15, signal.SIGTERM)


def wait_file(path: Path, timeout: float) -> None:
    wait_until(path.exists, timeout, str(path), interval_s=0.02)


def wait_log(path: Path, text: str, timeout: float) -> None:
    def said() -> bool:
        return text in (path.read_text(errors="replace") if path.exists() else "")

    wait_until(said, timeout, f"{text!r} in {path}")


def store_status(endpoint: str) -> dict:
    import zenoh

    from whyte.core import keys

    with zenoh.open(client_config(endpoint)) as session:
        for reply in session.get(keys.status(SITE, "store", "bench"), timeout=5.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
    return {}


def run_raw(children: Children, endpoint: str, count: int, size: int, decode: bool) -> float:
    out = children.workdir / f"raw-{decode}.json"
    children.start(
        "raw-sub",
        __file__,
        "--role",
        "raw-sub",
        "--endpoint",
        endpoint,
        "--count",
        str(count),
        "--out",
        str(out),
        *(["--decode"] if decode else []),
    )
    wait_file(Path(str(out) + ".ready"), 30)
    pub = children.start(
        "raw-pub",
        __file__,
        "--role",
        "raw-pub",
        "--endpoint",
        endpoint,
        "--count",
        str(count),
        "--batch",
        str(size),
    )
    pub.wait(180)
    wait_file(out, 60)
    got = json.loads(out.read_text())
    span = max(got["last"] - got["first"], 1e-9)
    return (got["n"] - 1) * size / span if got["n"] > 1 else 0.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--seconds",
        type=float,
        default=8.0,
        help="approximate length of the product run at 1 M detections/s",
    )
    parser.add_argument("--robots", type=int, default=2)
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument(
        "--fsync",
        choices=("on", "off"),
        default="on",
        help="store fsync after each flush (default on)",
    )
    parser.add_argument(
        "--spool-fsync",
        choices=("on", "off"),
        default="off",
        help="robot spool fsync after each message (default off here; the "
        "product default ingest.spool_fsync is on)",
    )
    parser.add_argument("--keep", action="store_true", help="keep the work directory")
    parser.add_argument("--role", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--count", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--robot", help=argparse.SUPPRESS)
    parser.add_argument("--spool", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--decode", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "raw-sub":
        return role_raw_sub(args.endpoint, args.count, args.out, args.decode)
    if args.role == "raw-pub":
        return role_raw_pub(args.endpoint, args.count, args.batch)
    if args.role == "robot":
        return role_robot(
            args.endpoint,
            args.robot,
            args.count,
            args.batch,
            args.spool,
            args.out,
            args.spool_fsync == "on",
        )
    return orchestrate(args)


def orchestrate(args: argparse.Namespace) -> int:
    workdir = Path(tempfile.mkdtemp(prefix="whyte-bench-"))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    total = int(args.seconds * 1e6)
    per_robot = max(1, total // args.batch // args.robots)
    config = workdir / "whyte.toml"
    config.write_text(f"""[site]
id = "{SITE}"
tz = "UTC"
keys_dir = "{workdir / "keys"}"
[bus]
connect = ["{endpoint}"]
[ingest]
dead_letter_dir = "{workdir / "dead"}"
ident = "bench"
queue = 1024
progress_s = 1000.0
[store]
data_dir = "{workdir / "data"}"
ident = "bench"
fsync = {"true" if args.fsync == "on" else "false"}
queue = 1024
progress_s = 1000.0
""")
    children = Children(workdir)
    try:
        children.start("router", "-m", "whyte.deploy.router", "--listen", endpoint, "--no-models")
        wait_log(workdir / "router.log", "listening", 30)
        raw = run_raw(children, endpoint, per_robot * args.robots, args.batch, decode=False)
        print(
            f"raw zenoh publish->receive (via the router, BLOCK): {raw:,.0f} detections/s "
            f"({raw / args.batch:,.0f} batches/s of {args.batch})",
            flush=True,
        )
        raw_decoded = run_raw(children, endpoint, per_robot * args.robots, args.batch, decode=True)
        print(
            f"raw zenoh publish->receive + wire.decode: {raw_decoded:,.0f} detections/s", flush=True
        )
        children.start("store", "-m", "whyte.store", "serve", "--config", str(config))
        children.start("ingest", "-m", "whyte.ingest", "serve", "--config", str(config))
        wait_log(workdir / "store.log", "serving site", 30)
        wait_log(workdir / "ingest.log", "serving site", 30)
        outs = []
        for i in range(args.robots):
            out = workdir / f"robot{i + 1}.json"
            children.start(
                f"robot{i + 1}",
                __file__,
                "--role",
                "robot",
                "--endpoint",
                endpoint,
                "--robot",
                f"robot{i + 1}",
                "--count",
                str(per_robot),
                "--batch",
                str(args.batch),
                "--spool",
                str(workdir / "spool"),
                "--out",
                str(out),
                "--spool-fsync",
                args.spool_fsync,
            )
            outs.append(out)
        for out in outs:
            wait_file(Path(str(out) + ".ready"), 120)
        time.sleep(1.0)  # let ingest's subscriptions see the publishers
        cpu_before = children.cpu()
        for out in outs:
            Path(str(out) + ".go").write_text("1")
        for out in outs:
            wait_file(out, 300)
        cpu_after = children.cpu()
        results = [json.loads(out.read_text()) for out in outs]
        status = store_status(endpoint)
    finally:
        children.close()
    first = min(r["started"] for r in results)
    last = max(r["finished"] for r in results)
    acked = sum(r["acked"] for r in results) * args.batch
    durable = acked / (last - first)
    shard_bytes = sum(p.stat().st_size for p in (workdir / "data" / SITE).glob("*.shard"))
    stored = status.get("stored_detections", 0)
    print(
        f"robot -> ingest -> store, durable: {durable:,.0f} detections/s "
        f"({acked:,} detections acked in {last - first:.2f} s, {args.robots} robots, "
        f"store fsync {args.fsync}, robot spool fsync {args.spool_fsync})"
    )
    print(
        f"ratio durable / raw: {durable / raw:.2f}; durable / raw+decode: "
        f"{durable / raw_decoded:.2f}"
        if raw and raw_decoded
        else "ratio: n/a"
    )
    print(
        f"store: stored {stored:,} detections, duplicates {status.get('duplicates')}, "
        f"peak RSS {status.get('peak_rss', 0) / 1e6:.0f} MB"
    )
    print(f"shards: {shard_bytes / max(stored, 1) * 1e6 / 1e6:.1f} MB per million detections")
    print(
        f"robots: retransmitted {sum(r['retransmitted'] for r in results)}, "
        f"spool-full waits {sum(r['spool_full_waits'] for r in results)}, exit codes "
        f"{[r['code'] for r in results]}"
    )
    millions = max(acked, 1) / 1e6
    used = {
        name: cpu_after.get(name, 0.0) - cpu_before.get(name, 0.0)
        for name in cpu_after
        if name in cpu_before
    }
    print(
        "CPU seconds per million durable detections: "
        + ", ".join(f"{name} {seconds / millions:.2f}" for name, seconds in sorted(used.items()))
    )
    if args.keep:
        print(f"work directory: {workdir}")
    else:
        shutil.rmtree(workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
