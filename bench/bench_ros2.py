"""Benchmark of the ROS 2 paths: reading a bag, and live rmw_zenoh decoding into the spool.

    python bench/bench_ros2.py [--messages 1000000] [--live 200000]

1. **Bag reading.** Generates an MCAP rosbag2 of `--messages`
   ``people_msgs/msg/People`` messages (0..5 people each, 2.5 on average; the
   payloads are 1000 rosbags-serialised templates with the header stamp
   rewritten per message, written with rosbags' MCAP writer), then measures,
   in the same run (median of `--repeat`):
   - the reference: rosbags' raw reading (``AnyReader.messages``, no decoding);
   - rosbags' own decoding (``deserialize`` + field access) on a slice;
   - whyte: ``read_detections(bag)`` — rows (t, x, y) with frames and coverage.
   Prints positions/s and the ratios.
2. **Live decoding.** One Python zenoh router, a ``whyte-ingest ros2`` process,
   and this process putting `--live` positions as rosbags-encoded CDR People
   messages (4 people each) on the rmw_zenoh key with the rmw_zenoh attachment
   (BLOCK). The ingest decodes, batches and spools them (fsync per its
   default policy) and puts the batches on the bus; its status queryable says
   how many detections it published. Rate = positions / (last counted - first
   put). No store runs: the spool holds everything (it is sized for it).

Exits 0 (it reports; it does not judge).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

PEOPLE = "people_msgs/msg/People"
T0 = 1_780_000_000


def generate(path: Path, messages: int, store) -> tuple[int, float]:
    """The MCAP bag; returns (positions, seconds to generate)."""
    import ros2_helpers as rh
    from rosbags.rosbag2 import StoragePlugin, Writer

    rng = np.random.default_rng(5)
    templates = []
    for i in range(1000):
        xy = [tuple(rng.uniform(-8, 8, 2)) for _ in range(i % 6)]
        templates.append((bytes(store.serialize_cdr(rh.people(store, T0, xy), PEOPLE)), len(xy)))
    start = time.perf_counter()
    positions = 0
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/people", PEOPLE, typestore=store)
        for i in range(messages):
            raw, n = templates[i % 1000]
            buf = bytearray(raw)
            struct.pack_into("<iI", buf, 4, T0 + i // 10, (i % 10) * 100_000_000)
            writer.write(conn, (T0 + i // 10) * 1_000_000_000 + (i % 10) * 100_000_000, buf)
            positions += n
    return positions, time.perf_counter() - start


def raw_read(path: Path) -> tuple[float, float]:
    """(wall s, CPU s) of rosbags reading every message without decoding it."""
    from rosbags.highlevel import AnyReader

    start, cpu = time.perf_counter(), time.process_time()
    with AnyReader([path]) as reader:
        for _ in reader.messages():
            pass
    return time.perf_counter() - start, time.process_time() - cpu


def rosbags_decode(path: Path, limit: int, store) -> tuple[int, float]:
    """rosbags' generic path on the first `limit` messages: (positions, seconds)."""
    from rosbags.highlevel import AnyReader

    from whyte.ros.bags import EXTRACT

    extract = EXTRACT[PEOPLE]
    positions = 0
    start = time.perf_counter()
    with AnyReader([path], default_typestore=store) as reader:
        for k, (conn, _, raw) in enumerate(reader.messages()):
            if k >= limit:
                break
            positions += len(extract(reader.deserialize(raw, conn.msgtype))[2])
    return positions, time.perf_counter() - start


def whyte_read(path: Path) -> tuple[int, float, float]:
    """(rows, wall s, CPU s) of whyte reading the bag into detections."""
    from whyte.formats.files import read_detections
    from whyte.ros.bags import BagOptions

    start, cpu = time.perf_counter(), time.process_time()
    data = read_detections(path, bag=BagOptions(topic="/people"))
    return len(data), time.perf_counter() - start, time.process_time() - cpu


def bag_bench(args: argparse.Namespace, workdir: Path) -> None:
    import ros2_helpers as rh

    store = rh.typestore()
    path = workdir / "people"
    positions, gen_s = generate(path, args.messages, store)
    size = sum(p.stat().st_size for p in path.iterdir())
    print(
        f"generated {args.messages:,} People messages ({positions:,} positions, "
        f"{size / 1e6:.0f} MB MCAP) in {gen_s:.1f} s"
    )
    raws = [raw_read(path) for _ in range(args.repeat)]
    raw = statistics.median(w for w, _ in raws)
    raw_cpu = statistics.median(c for _, c in raws)
    runs = [whyte_read(path) for _ in range(args.repeat)]
    assert all(n == positions for n, _, _ in runs), "whyte read a different number of rows"
    ours = statistics.median(w for _, w, _ in runs)
    ours_cpu = statistics.median(c for _, _, c in runs)
    limit = min(args.messages, 100_000)
    dec_n, dec_s = rosbags_decode(path, limit, store)
    raw_rate, our_rate, dec_rate = positions / raw, positions / ours, dec_n / dec_s
    print(
        f"rosbags raw reading (no decoding): {args.messages / raw:,.0f} messages/s = "
        f"{raw_rate:,.0f} positions/s (median of {args.repeat})"
    )
    print(f"rosbags deserialize + fields ({limit:,} messages): {dec_rate:,.0f} positions/s")
    print(
        f"whyte read_detections: {our_rate:,.0f} positions/s (median of {args.repeat}); "
        f"{our_rate / raw_rate:.2f} x rosbags' raw reading, {our_rate / dec_rate:.1f} x "
        "rosbags' decoding"
    )
    print(
        f"per CPU second (less sensitive to other load): whyte {positions / ours_cpu:,.0f} "
        f"positions, rosbags' raw reading {positions / raw_cpu:,.0f}; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    )


# -- live ------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_log(path: Path, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return
        time.sleep(0.05)
    raise SystemExit(f"timed out waiting for {text!r} in {path}:\n{path.read_text()[-2000:]}")


def live_bench(args: argparse.Namespace, workdir: Path) -> None:
    import ros2_helpers as rh
    import zenoh

    from whyte.core import keys
    from whyte.core.settings import dumps
    from whyte.ros import rmw

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = workdir / "whyte.toml"
    n_msgs = args.live // 4
    config.write_text(
        dumps(
            {
                "site": {"id": "bench", "tz": "UTC", "bounds": [-10.0, 10.0, -10.0, 10.0]},
                "bus": {"connect": [endpoint], "multicast": False},
                "ingest": {
                    "spool_dir": str(workdir / "spool"),
                    "dead_letter_dir": str(workdir / "dead"),
                    "spool_max_bytes": 1 << 30,
                    "window_bytes": 1 << 30,
                    "progress_s": 5.0,
                },
                "ros2": {"queue": n_msgs + 1000},
            }
        )
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env = {k: v for k, v in env.items() if not k.startswith("WHYTE_")}
    procs = []
    try:
        for name, argv in (
            ("router", ["-m", "whyte.deploy.router", "--listen", endpoint, "--no-models"]),
            (
                "ros2",
                ["-m", "whyte.ingest", "ros2", "--config", str(config), "--robot", "rosbot"],
            ),
        ):
            log = open(workdir / f"{name}.log", "w")  # noqa: SIM115 (closed with the process)
            procs.append((subprocess.Popen([sys.executable, *argv], env=env, stderr=log), log))
            wait_log(workdir / f"{name}.log", "listening" if name == "router" else "subscribed", 60)
        store = rh.typestore()
        rng = np.random.default_rng(9)
        now = time.time()
        payloads = [
            bytes(
                store.serialize_cdr(
                    rh.people(
                        store, now + i * 1e-3, [tuple(rng.uniform(-8, 8, 2)) for _ in "abcd"]
                    ),
                    PEOPLE,
                )
            )
            for i in range(n_msgs)
        ]
        key = f"0/people/people_msgs::msg::dds_::People_/RIHS01_{'0' * 64}"
        gid = os.urandom(16)
        status_key = keys.status("bench", "robot", "rosbot")
        ingest_pid = procs[-1][0].pid
        with zenoh.open(_client(endpoint)) as session:
            pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            cpu0 = _cpu_s(ingest_pid)
            start = time.perf_counter()
            for i, raw in enumerate(payloads, start=1):
                att = rmw.encode_attachment(rmw.Attachment(i, time.time_ns(), gid))
                pub.put(raw, attachment=att)
            put_s = time.perf_counter() - start
            done = None
            deadline = time.monotonic() + 300
            while time.monotonic() < deadline:
                counted = _published(session, status_key)
                if counted >= args.live - 1000:  # the last partial batch leaves on its age
                    done = time.perf_counter()
                    cpu = _cpu_s(ingest_pid) - cpu0
                    break
                time.sleep(0.02)
            pub.undeclare()
        if done is None:
            raise SystemExit("the ros2 ingest did not publish every batch in time")
        rate = counted / (done - start)
        print(
            f"live: {n_msgs:,} CDR messages ({args.live:,} positions) put in {put_s:.2f} s "
            f"({args.live / put_s:,.0f} positions/s offered)"
        )
        print(
            f"live rmw_zenoh decoding into the spool (and onto the bus): {rate:,.0f} positions/s "
            f"({counted:,} positions in {done - start:.2f} s)"
        )
        print(
            f"live, per CPU second of the ingest process: {counted / cpu:,.0f} positions "
            f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)"
        )
    finally:
        for proc, log in reversed(procs):
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.close()


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _client(endpoint: str):
    from whyte.core.bus import build_config

    return build_config("", "client", [], [endpoint])


def _published(session, key: str) -> int:
    for reply in session.get(key, timeout=2.0):
        if reply.ok is not None:
            return int(json.loads(reply.ok.payload.to_bytes())["detections"])
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--messages", type=int, default=1_000_000, help="People messages in the bag"
    )
    parser.add_argument("--repeat", type=int, default=3, help="runs per measurement (median)")
    parser.add_argument("--live", type=int, default=200_000, help="positions sent live")
    parser.add_argument("--skip-bag", action="store_true")
    parser.add_argument("--skip-live", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-ros2-") as tmp:
        # live first: the bag's hundreds of MB of fresh dirty pages would slow the spool's fsyncs
        if not args.skip_live:
            live_bench(args, Path(tmp))
        if not args.skip_bag:
            bag_bench(args, Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
