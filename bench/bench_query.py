"""Query peer answer latency, in-process and over zenoh.

    python bench/bench_query.py [--snapshot FILE] [--repeat 200] [--json]

In-process (a QueryPeer holding a snapshot, numpy only): median and 90th
percentile of ``at`` (expected detections in a 2 m square over one hour),
a 200 x 200 presence map, ``best-time`` (55 half-hour windows) and snapshot
decoding. Over zenoh (a local ``deploy.router`` process keeping the latest
model, loopback TCP): the ``get`` round trip that fetches the latest
snapshot, the same plus decoding (what a late-joining peer pays), and the time
from a trainer's ``put`` of a new version to the peer holding it.

Without ``--snapshot`` a model is fitted by the trainer on two simulated
weeks in Europe/London (3 clusters, periods 1 d and 7 d: the paper's size),
so every answer goes through the site's wall clock.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import zenoh

from whyte.core import keys
from whyte.core.bus import build_config
from whyte.core.processes import free_port, stop, wait_until
from whyte.core.signing import Signer, Verifier, ensure_key
from whyte.query import snapshot
from whyte.query.peer import QueryPeer

REPO = Path(__file__).resolve().parents[1]
T_MORNING = 1_765_785_600.0 + 8 * 3600  # Tuesday 2025-12-16 08:00 UTC
SITE, AREA = "bench", "main"
TZ = "Europe/London"


def fitted_snapshot() -> bytes:
    from whyte.ingest.sim import BOUNDS, Simulator
    from whyte.trainer.domain import Domain
    from whyte.trainer.fit import FitOptions, fit

    start = T_MORNING - 8 * 3600 - 15 * 86400.0
    sim = Simulator(seed=0, detections_per_day=32_000.0, tz=TZ)
    data = sim.sample(start, 14, watch=(6.0, 21.0))
    model = fit(
        data.t,
        data.x,
        data.y,
        domain=Domain.from_coverage(data.coverage, BOUNDS, tz=TZ),  # answers on the site's clock
        options=FitOptions(clusters=3, periods_s=(86_400.0, 604_800.0)),
    )
    return snapshot.dumps(model, 1)


def timed(fn: Callable[[], object], repeat: int) -> dict[str, float]:
    fn()  # warm-up
    samples = []
    for _ in range(repeat):
        started = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - started)
    samples.sort()
    return {
        "median_ms": 1e3 * statistics.median(samples),
        "p90_ms": 1e3 * samples[int(0.9 * (len(samples) - 1))],
        "n": repeat,
    }


def in_process(data: bytes, repeat: int) -> dict[str, dict[str, float]]:
    peer = QueryPeer(None, SITE, AREA)
    peer.offer(data)
    bounds = (-10.0, 10.0, -5.0, 15.0)
    grid = peer.presence_map(T_MORNING, 0.1, bounds)
    assert grid.rate.shape == (200, 200), grid.rate.shape
    return {
        "at_1h_2m_square": timed(
            lambda: peer.expected_near(-4.5, 0.0, T_MORNING, T_MORNING + 3600, 1.0), repeat
        ),
        "map_200x200": timed(lambda: peer.presence_map(T_MORNING, 0.1, bounds), repeat),
        "map_36x34_terminal": timed(
            lambda: peer.presence_map(T_MORNING, 0.5, (-8.0, 10.0, -2.0, 15.0)), repeat
        ),
        "best_time_55_windows": timed(
            lambda: peer.best_times(
                -4.5, 0.0, T_MORNING - 2 * 3600, T_MORNING + 12 * 3600, 1800, 900
            ),
            repeat,
        ),
        "decode_snapshot": timed(lambda: snapshot.loads(data), repeat),
    }


def _client(port: int) -> zenoh.Config:
    return build_config("", "client", [], [f"tcp/127.0.0.1:{port}"])


def _open(port: int) -> zenoh.Session | None:
    """A client session, or None while the router is not up yet."""
    try:
        return zenoh.open(_client(port))
    except zenoh.ZError:
        return None


def over_zenoh(data: bytes, repeat: int) -> dict[str, dict[str, float]]:
    with tempfile.TemporaryDirectory(prefix="whyte-bench-keys-") as keys_dir:
        signer = Signer(ensure_key(Path(keys_dir), SITE, "trainer")[0], "trainer")
        return _over_zenoh(data, repeat, Path(keys_dir), signer)


def _over_zenoh(
    data: bytes, repeat: int, keys_dir: Path, signer: Signer
) -> dict[str, dict[str, float]]:
    """Snapshots signed as the trainer would; the router and the peer verify them."""
    port = free_port()
    router = subprocess.Popen(
        [sys.executable, "-m", "whyte.deploy.router", "--listen", f"tcp/127.0.0.1:{port}"],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO), "WHYTE_SITE_KEYS_DIR": str(keys_dir)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    key = keys.model(SITE, AREA)
    try:
        trainer = wait_until(lambda: _open(port), 20, "a session with the router")
        with trainer, zenoh.open(_client(port)) as reader:

            def cached() -> bool:  # re-put until the router's subscription reached us
                trainer.put(key, data, attachment=signer.attachment(key, data))
                time.sleep(0.01)
                return any(r.ok is not None for r in reader.get(key, timeout=1.0))

            wait_until(cached, 10, "the router to cache the snapshot", interval_s=0.001)

            def get_bytes() -> bytes:
                replies = [r.ok for r in reader.get(key, timeout=2.0) if r.ok is not None]
                return replies[0].payload.to_bytes()

            xe = np.linspace(-8.0, 10.0, 201)
            ye = np.linspace(-2.0, 15.0, 201)

            def fresh_at() -> float:  # a client with no model yet: fetch, decode, answer
                return float(
                    snapshot.loads(get_bytes()).box_counts(
                        -5.5, -3.5, -1.0, 1.0, T_MORNING, T_MORNING + 3600.0
                    )
                )

            results = {
                "get_latest_round_trip": timed(get_bytes, repeat),
                "get_latest_and_decode": timed(lambda: snapshot.loads(get_bytes()), repeat),
                "at_fetched_over_zenoh": timed(fresh_at, repeat),
                "map_200x200_fetched_over_zenoh": timed(
                    lambda: snapshot.loads(get_bytes()).map(xe, ye, T_MORNING), repeat
                ),
            }
            results["put_to_peer_holding"] = _put_to_peer(
                trainer, reader, key, data, max(20, repeat // 4), signer, keys_dir
            )
            return results
    finally:
        stop(router, 10, signal.SIGTERM)


def _put_to_peer(
    trainer: zenoh.Session,
    reader: zenoh.Session,
    key: str,
    data: bytes,
    repeat: int,
    signer: Signer,
    keys_dir: Path,
) -> dict[str, float]:
    """From a trainer's put of version v to the QueryPeer holding version v."""
    model = snapshot.loads(data)
    blobs = [snapshot.dumps(model, v) for v in range(2, repeat + 3)]
    samples = []
    with QueryPeer(reader, SITE, AREA, trust=Verifier(keys_dir, "trainer")) as peer:
        peer.wait_for_model(5.0)
        for version, blob in enumerate(blobs, start=2):
            started = time.perf_counter()  # signing is part of what a trainer pays
            trainer.put(key, blob, attachment=signer.attachment(key, blob))
            peer.wait_for_model(5.0, newer_than=version - 1)
            samples.append(time.perf_counter() - started)
    samples = sorted(samples[1:])  # the first one warms up the route
    return {
        "median_ms": 1e3 * statistics.median(samples),
        "p90_ms": 1e3 * samples[int(0.9 * (len(samples) - 1))],
        "n": len(samples),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--snapshot", help="benchmark this snapshot file instead of fitting one")
    parser.add_argument("--repeat", type=int, default=200, help="timed calls per measure")
    parser.add_argument("--no-zenoh", action="store_true", help="in-process figures only")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    data = Path(args.snapshot).read_bytes() if args.snapshot else fitted_snapshot()
    model = snapshot.loads(data)
    result = {
        "snapshot_bytes": len(data),
        "clusters": model.n_clusters,
        "periods_h": [p / 3600 for p in model.periods_],
        "in_process": in_process(data, args.repeat),
    }
    if not args.no_zenoh:
        result["over_zenoh"] = over_zenoh(data, args.repeat)
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"snapshot {result['snapshot_bytes']} bytes, {result['clusters']} clusters, "
        f"periods {', '.join(f'{p:g} h' for p in result['periods_h'])}"
    )
    for section in ("in_process", "over_zenoh"):
        for name, figures in result.get(section, {}).items():
            print(
                f"{section:11s} {name:24s} median {figures['median_ms']:8.3f} ms   "
                f"p90 {figures['p90_ms']:8.3f} ms   (n={figures['n']})"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
