"""Time from a day closing to the new snapshot at the query peers.

    python bench/bench_retrain.py [--rounds 3] [--per-day 32000]

Two simulated weeks at the paper's scale (about 32,000 detections a
weekday, watched 09:00-18:00) are written into closed shards; then a local
router, store, ingest and trainer run as processes and a QueryPeer listens
in this process (the trainer publishes every retrain: `publish_if = "always"`).
Each round a robot replays one more day (and the next morning, so the
store closes it): the time from the store's `day_closed` event to the peer
holding the new version is the figure. It includes the trainer fetching 14
days over the bus, the fit in a spawned worker, scoring the new and the
current model on the held-out day, publishing and the peer decoding; the
trainer's own fit time is printed beside it as the baseline.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from whyte.core import keys
from whyte.core.bus import open_session, zenoh_config
from whyte.core.processes import Supervisor, free_port, wait_until
from whyte.core.settings import dumps as dump_toml
from whyte.core.settings import load
from whyte.core.signing import Verifier
from whyte.deploy.launch import sim_robot, start_services
from whyte.formats import wire
from whyte.ingest.sim import BOUNDS, Simulator
from whyte.query.peer import QueryPeer
from whyte.query.status import by_process
from whyte.store.engine import ShardStore

SITE = "bench"
MONDAY = 1_764_547_200.0  # 2025-12-01 00:00 UTC
DAY = 86_400.0


def write_history(data_dir: Path, per_day: float, days: int = 14) -> None:
    """Two weeks of simulated detections, stored and closed as the store would have."""
    sample = Simulator(seed=1, detections_per_day=per_day).sample(MONDAY, days)
    shards = ShardStore(data_dir, SITE, "UTC", grace_s=0.0)
    seq = 0
    for t0, t1 in sample.coverage:
        keep = (sample.t >= t0) & (sample.t < t1)
        for lo in range(0, int(keep.sum()), 1000):
            idx = keep.nonzero()[0][lo : lo + 1000]
            shards.append(
                wire.DetectionBatch(
                    site=SITE,
                    robot="history",
                    frame="map",
                    seq=seq,
                    t=sample.t[idx],
                    x=sample.x[idx],
                    y=sample.y[idx],
                )
            )
            seq += 1
        shards.append(
            wire.CoverageReport(site=SITE, robot="history", seq=seq, t0=t0, t1=t1, area=BOUNDS)
        )
        seq += 1
    shards.flush()
    shards.close_days_before(MONDAY + days * DAY)
    shards.close()


def write_config(root: Path, port: int) -> Path:
    endpoint = f"tcp/127.0.0.1:{port}"
    sections = {
        "site": {"id": SITE, "bounds": list(BOUNDS), "keys_dir": str(root / "keys")},
        "bus": {"connect": [endpoint]},
        "router": {"listen": [endpoint]},
        "store": {"data_dir": str(root / "shards"), "close_grace_s": 0.0},
        "ingest": {
            "spool_dir": str(root / "spool"),
            "dead_letter_dir": str(root / "dead"),
            "batch_age_s": 300.0,
            "spool_fsync": False,
            "max_past_s": 1e8,
        },
        "trainer": {"snapshot_dir": str(root / "snapshots"), "days": 14, "publish_if": "always"},
    }
    path = root / "whyte.toml"
    path.write_text(dump_toml(sections))
    return path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--per-day", type=float, default=32_000.0)
    parser.add_argument("--verbose", action="store_true", help="relay the processes' logs")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="whyte-bench-") as directory:
        root = Path(directory)
        started = time.perf_counter()
        write_history(root / "shards", args.per_day)
        print(f"wrote 14 closed days in {time.perf_counter() - started:.1f} s", file=sys.stderr)
        port = free_port()
        config_path = write_config(root, port)
        settings = load(config_path)
        latencies, fits = [], []
        with Supervisor(quiet=not args.verbose) as supervisor:
            start_services(supervisor, config_path, port)
            with (
                open_session(zenoh_config(settings.bus)) as session,
                QueryPeer(session, SITE, trust=Verifier.for_site(settings.site, "trainer")) as peer,
            ):
                closed: dict[str, float] = {}
                lock = threading.Lock()

                def on_closed(sample: zenoh.Sample) -> None:
                    with lock:
                        closed.setdefault(str(sample.key_expr).split("/")[-2], time.perf_counter())

                sub = session.declare_subscriber(keys.all_days_closed(SITE), on_closed)
                wait_until(
                    lambda: {"store", "ingest", "trainer"} <= set(by_process(session, SITE)),
                    60,
                    "store, ingest and trainer to answer their status queries",
                )
                peer.wait_for_model(timeout=300)  # the trainer catches up on the history first
                for k in range(args.rounds):
                    day = MONDAY + (14 + k) * DAY
                    version = peer.version or 0
                    name = f"robot{k + 1}"  # one robot per round: a fresh spool and seq space
                    start = time.strftime("%Y-%m-%dT%H:%M:%S+00:00", time.gmtime(day))
                    robot = supervisor.start(
                        name,
                        sim_robot(config_path, name, args.rounds, 1.5, args.per_day, start, 0),
                    )
                    label = time.strftime("%Y-%m-%d", time.gmtime(day))
                    wait_until(lambda label=label: label in closed, 120, f"{label} to close")
                    wait_until(
                        lambda v=version: (peer.version or 0) > v,
                        300,
                        "the peer to get the new model",
                    )
                    latency = time.perf_counter() - closed[label]
                    robot.process.wait(60)
                    status = by_process(session, SITE)["trainer"]
                    fit_s = status["history"][-1].get("fit_s", float("nan"))
                    latencies.append(latency)
                    fits.append(fit_s)
                    print(
                        f"round {k + 1}: {label} closed -> v{peer.version} at the peer in "
                        f"{latency:.2f} s (trainer fit {fit_s:.2f} s, "
                        f"{status['history'][-1].get('train_detections')} detections)",
                        file=sys.stderr,
                    )
                sub.undeclare()
    result = {
        "closing_to_peer_s_median": statistics.median(latencies),
        "trainer_fit_s_median": statistics.median(fits),
        "overhead_ratio": statistics.median(latencies) / statistics.median(fits),
        "rounds": len(latencies),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
