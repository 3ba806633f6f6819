"""Shard engine throughput: durable appends of 1000-detection batches, reopen, compaction.

    python bench/bench_shard.py [--detections 20000000] [--batch 1000] [--robots 4]
                                [--no-fsync] [--dir DIR] [--json]

Prints appended detections per second (append + flush + fsync by the default
sync policy, acks read after the final flush), shard bytes per million
detections, the time to reopen (recovery scan and index rebuild), the time
to close and compact the day, and peak RSS. No zenoh involved.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from whyte.core.processes import peak_rss_bytes
from whyte.formats.wire import DetectionBatch
from whyte.store.engine import ShardStore
from whyte.store.sync import SyncPolicy

DAY0 = 1_772_582_400.0  # 2026-03-04 00:00 UTC


def make_batches(count: int, size: int, robots: int, seed: int = 0) -> list[DetectionBatch]:
    """`count` distinct templates are reused with fresh (robot, seq) ids by the caller."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        t = DAY0 + 3600.0 + np.sort(rng.uniform(0, 60, size)) + 60.0 * i
        out.append(
            DetectionBatch(
                "bench",
                f"robot{i % robots + 1}",
                "map",
                0,
                t,
                rng.uniform(-8, 10, size),
                rng.uniform(-2, 15, size),
            )
        )
    return out


def peak_rss_mb() -> float:
    return peak_rss_bytes() / 2**20


def run(directory: Path, detections: int, size: int, robots: int, fsync: bool) -> dict:
    templates = make_batches(64, size, robots)
    policy = SyncPolicy(fsync=fsync)
    total_batches = detections // size
    seqs = dict.fromkeys((f"robot{r + 1}" for r in range(robots)), 0)
    rss_before = peak_rss_mb()
    with ShardStore(directory, "bench", "UTC", policy) as store:
        start = time.perf_counter()
        for i in range(total_batches):
            tpl = templates[i % len(templates)]
            seq = seqs[tpl.robot]
            seqs[tpl.robot] = seq + 1
            shift = 0.001 * (i // len(templates))  # distinct times, same local day
            store.append(
                DetectionBatch("bench", tpl.robot, "map", seq, tpl.t + shift, tpl.x, tpl.y)
            )
        store.flush()
        elapsed_s = time.perf_counter() - start
        acks = store.acks()
        counters = dict(store.counters)
        shard_bytes = sum(d.bytes for d in store.days())
    assert all(acks[r].stored_through == seqs[r] - 1 for r in seqs), "acks incomplete"
    start = time.perf_counter()
    with ShardStore(directory, "bench", "UTC", policy) as store:
        reopen_s = time.perf_counter() - start
        assert store.acks()["robot1"].stored_through == seqs["robot1"] - 1
        start = time.perf_counter()
        closed = store.close_days_before(DAY0 + 2 * 86_400)
        compact_s = time.perf_counter() - start
        compacted_bytes = sum(d.bytes for d in store.days())
    stored = total_batches * size
    return {
        "detections": stored,
        "batch": size,
        "robots": robots,
        "fsync": fsync,
        "append_s": round(elapsed_s, 3),
        "detections_per_s": round(stored / elapsed_s),
        "batches_per_s": round(total_batches / elapsed_s),
        "flushes": counters["flushes"],
        "fsyncs": counters["fsyncs"],
        "shard_bytes_per_million": round(shard_bytes / stored * 1e6),
        "compacted_bytes_per_million": round(compacted_bytes / stored * 1e6),
        "reopen_s": round(reopen_s, 3),
        "compact_s": round(compact_s, 3),
        "days_closed": closed,
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "rss_before_mb": round(rss_before, 1),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--detections", type=int, default=20_000_000)
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--no-fsync", action="store_true")
    parser.add_argument("--dir", help="directory for the shards (default: a temporary one)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    directory = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="whyte-bench-"))
    try:
        result = run(directory, args.detections, args.batch, args.robots, not args.no_fsync)
    finally:
        if not args.dir:
            shutil.rmtree(directory, ignore_errors=True)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>28}: {value}")
        print(
            f"{'verdict':>28}: {'OK' if result['detections_per_s'] > 1e6 else 'BELOW'} "
            f"(target > 1 M detections/s durable)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
