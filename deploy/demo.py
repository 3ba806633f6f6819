"""`whyte-stack demo`: the whole stack on simulated robots, then a summary that adds up.

A temporary site ("demo") gets a local router, store, ingest and trainer; N
simulated robots replay `--days` days from a Monday two weeks ago at
`--speed`; a visitor injects a few invalid and duplicated batches so the
summary shows rejection and de-duplication at work. The trainer retrains
after each simulated day closes. At the end the summary accounts for every
detection put on the bus (stored + rejected + duplicates), lists the model
versions with their periods, and shows the latest model's predicted map for
the coming morning and afternoon beside the simulator's truth.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from datetime import datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import zenoh

from whyte.core import keys
from whyte.core.bus import encoding, open_session, zenoh_config
from whyte.core.local_days import LocalDays
from whyte.core.processes import Supervisor, free_port, wait_until
from whyte.core.settings import Site, load
from whyte.core.settings import dumps as dump_toml
from whyte.core.signing import Verifier
from whyte.deploy.launch import sim_robot, start_services
from whyte.formats import wire
from whyte.ingest import sim
from whyte.query.peer import QueryPeer
from whyte.query.questions import PresenceMap, presence_map
from whyte.query.render import heat_map, legend
from whyte.query.status import by_process

SITE = "demo"
TZ = "Europe/London"
MAP_CELL_M = 1.0


def log(message: str) -> None:
    print(f"[demo] {message}", file=sys.stderr, flush=True)


def replay_start(now: float, tz: str = TZ) -> float:
    """Monday 00:00 (local) of the week two weeks before `now`: the replay stays in the past."""
    days = LocalDays(tz)
    day = days.day_of(now) - timedelta(days=14)
    return days.start(day - timedelta(days=day.weekday()))


def write_config(directory: Path, port: int) -> Path:
    endpoint = f"tcp/127.0.0.1:{port}"
    sections = {
        "site": {
            "id": SITE,
            "tz": TZ,
            "bounds": list(sim.BOUNDS),
            "keys_dir": str(directory / "keys"),
        },
        "bus": {"mode": "client", "connect": [endpoint]},
        "router": {"listen": [endpoint]},
        "store": {"data_dir": str(directory / "shards")},
        "ingest": {
            "spool_dir": str(directory / "spool"),
            "dead_letter_dir": str(directory / "dead-letters"),
            "retransmit_s": 30.0,
            "batch_age_s": 60.0,
        },
        "trainer": {"snapshot_dir": str(directory / "snapshots"), "days": 14},
    }
    path = directory / "whyte.toml"
    path.write_text(dump_toml(sections, "whyte-stack demo: a temporary site on one machine"))
    return path


def statuses(session: zenoh.Session) -> dict[str, dict]:
    return by_process(session, SITE)


def inject_visitor(session: zenoh.Session, start: float, seed: int) -> dict[str, int]:
    """A visiting robot: valid batches, two re-sent duplicates and three invalid messages."""
    rng = np.random.default_rng(seed)
    robot, t0 = "visitor", start + 10.5 * 3600.0
    key = keys.detections(SITE, robot)

    def batch(seq: int, n: int, x_shift: float = 0.0, nan: bool = False) -> bytes:
        t = np.sort(t0 + seq * 60.0 + rng.uniform(0, 60.0, n))
        x = rng.normal(-4.5, 1.0, n) + x_shift
        y = rng.normal(0.0, 0.5, n).clip(-1.9, 1.9)
        if nan:
            x[0] = np.nan
        return wire.encode(
            wire.DetectionBatch(site=SITE, robot=robot, frame="map", seq=seq, t=t, x=x, y=y)
        )

    good = [batch(seq, 100) for seq in range(4)]
    bad = [batch(4, 100, nan=True), batch(5, 100, x_shift=500.0)]
    sent = {"detections": 0, "valid": 0, "duplicate": 0, "invalid": 0}
    for payload in [*good, good[1], good[3], *bad]:
        session.put(
            key,
            payload,
            encoding=encoding(wire.DETECTIONS_SCHEMA),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        sent["detections"] += 100
    sent.update(valid=400, duplicate=200, invalid=200)
    session.put(key, rng.bytes(64), congestion_control=zenoh.CongestionControl.BLOCK)
    sent["garbage_messages"] = 1
    return sent


def run_demo(directory: Path, args: argparse.Namespace, stop: threading.Event) -> int:
    started = time.monotonic()
    directory.mkdir(parents=True, exist_ok=True)
    port = free_port()
    config_path = write_config(directory, port)
    settings = load(config_path)
    start = replay_start(time.time())
    log(
        f"site {SITE} in {directory}; replaying {args.days:g} days from "
        f"{datetime.fromtimestamp(start, ZoneInfo(TZ)):%a %Y-%m-%d} at {args.speed:g}x "
        f"with {args.robots} robots"
    )
    with Supervisor(quiet=args.quiet) as supervisor:
        start_services(supervisor, config_path, port)
        with open_session(zenoh_config(settings.bus)) as session:
            wait_until(
                lambda: {"store", "ingest", "trainer"} <= set(statuses(session)),
                60.0,
                "store, ingest and trainer to answer their status queries",
            )
            robots = _start_robots(supervisor, config_path, args, start)
            visitor = inject_visitor(session, start, args.seed)
            _wait_for_robots(supervisor, robots, stop)
            status = _wait_for_training(session, stop)
            summary = _summary(session, robots, visitor, status, args, start, settings.site)
        supervisor.stop_all()
    summary["wall_s"] = round(time.monotonic() - started, 1)
    if args.json:
        print(json.dumps(summary, indent=None))
    else:
        print(_report(summary))
    return 0 if summary["adds_up"] and summary["snapshots"] else 1


def _start_robots(supervisor: Supervisor, config_path: Path, args, start: float) -> list:
    iso = datetime.fromtimestamp(start, ZoneInfo(TZ)).isoformat()
    robots = []
    for i in range(args.robots):
        name = f"robot{i + 1}"
        argv = sim_robot(
            config_path,
            name,
            args.robots,
            args.days,
            args.per_day,
            iso,
            args.speed,
            *("--seed", str(args.seed), "--json"),
        )
        robots.append(supervisor.start(name, argv))
    return robots


def _wait_for_robots(supervisor: Supervisor, robots: list, stop: threading.Event) -> None:
    while not stop.is_set() and any(r.process.poll() is None for r in robots):
        for child in supervisor.exited():
            if child not in robots:
                raise RuntimeError(f"{child.name} exited with code {child.process.returncode}")
        time.sleep(0.2)
    failed = [r.name for r in robots if r.process.returncode not in (0, None)]
    if stop.is_set():
        raise RuntimeError("interrupted")
    if failed:
        raise RuntimeError(f"robot publisher(s) failed: {', '.join(failed)}")


def _wait_for_training(
    session: zenoh.Session, stop: threading.Event, timeout_s: float = 120.0
) -> dict[str, dict]:
    """The statuses once the trainer has handled the last closed day and is not fitting.

    The trainer reports a fit as running until its publication is recorded,
    so the history then holds every version the log announced.
    """

    def trained() -> dict[str, dict] | None:
        if stop.is_set():
            raise RuntimeError("interrupted")
        status = statuses(session)
        store, trainer = status.get("store", {}), status.get("trainer", {})
        closed = sorted(store.get("closed_days", []))
        done = closed and trainer.get("handled_through") == closed[-1]
        return status if done and not trainer.get("fitting") else None

    return wait_until(
        trained, timeout_s, "the trainer to retrain on the last closed day", None, 0.3
    )


def _robot_counts(robots: list) -> dict[str, dict]:
    counts = {}
    for robot in robots:
        for line in reversed(robot.lines):
            if line.startswith("{"):
                counts[robot.name] = json.loads(line)
                break
        else:
            raise RuntimeError(f"{robot.name} printed no summary")
    return counts


def _summary(session, robots, visitor, status, args, start, site: Site) -> dict:
    per_robot = _robot_counts(robots)
    ingest, store, trainer = status["ingest"], status["store"], status["trainer"]
    published = visitor["detections"] + sum(  # every detection put on the bus, resends too
        c["detections_sent"] + c["retransmitted_detections"] for c in per_robot.values()
    )
    stored = int(store["stored_detections"])
    rejected = int(ingest["rejected_detections"])
    duplicates = int(ingest["duplicate_detections"]) + int(store["duplicate_detections"])
    snapshots = [
        {
            k: h[k]
            for k in ("version", "periods_s", "clusters", "bytes", "train_days", "holdout_rmsd")
            if k in h
        }
        for h in trainer["history"]
        if h.get("published")
    ]
    maps = _maps(session, args, start, trainer.get("latest_version") or 1, site)
    return {
        "published": published,
        "stored": stored,
        "rejected": rejected,
        "duplicates": duplicates,
        "adds_up": stored + rejected + duplicates == published,
        "robots": per_robot,
        "visitor": visitor,
        "retrains": trainer["fits"],
        "snapshots": snapshots,
        "maps": maps,
    }


def _maps(session: zenoh.Session, args, start: float, version: int, site: Site) -> dict:
    """Predicted (by model `version`) and true presence for the coming Tuesday."""
    with QueryPeer(session, SITE, trust=Verifier.for_site(site, "trainer")) as peer:
        model = peer.wait_for_model(timeout=10.0, newer_than=version - 1)
    simulator = sim.Simulator(seed=args.seed, detections_per_day=args.per_day, tz=TZ)
    day = datetime.fromtimestamp(start, ZoneInfo(TZ)) + timedelta(days=8)  # Tuesday, week 2
    out = {}
    # inside the robots' watch (09:00-18:00): never-watched hours are not extrapolated
    for label, hour, minute in (("morning", 9, 30), ("afternoon", 17, 0)):
        t = day.replace(hour=hour, minute=minute).timestamp()
        predicted = presence_map(model, t, MAP_CELL_M, bounds=sim.BOUNDS)
        xc, yc = predicted.centres()
        gx, gy = np.meshgrid(xc, yc, indexing="ij")
        truth = PresenceMap(
            t,
            predicted.x_edges,
            predicted.y_edges,
            simulator.intensity(gx, gy, np.full(gx.shape, t)),
        )
        out[label] = {
            "time": datetime.fromtimestamp(t, ZoneInfo(TZ)).isoformat(),
            "predicted_per_hour": float(predicted.per_cell_hour.sum()),
            "true_per_hour": float(truth.per_cell_hour.sum()),
            "correlation": float(np.corrcoef(predicted.rate.ravel(), truth.rate.ravel())[0, 1]),
            **_one_scale(predicted, truth),
        }
    return out


def _one_scale(predicted: PresenceMap, truth: PresenceMap) -> dict:
    """Both maps drawn side by side on one scale (the larger maximum), so a shade is a value."""
    highs = float(predicted.rate.max()), float(truth.rate.max())
    peak = max(highs)
    left = heat_map(predicted, "predicted (whyte)", peak=peak).splitlines()[:-1]  # without legends
    right = heat_map(truth, "simulator truth", peak=peak).splitlines()[:-1]
    note = f"{peak:.3g}: predicted {highs[0]:.3g}, truth {highs[1]:.3g}"
    return {
        "scale_max": peak,
        "text": _side_by_side(left, right) + "\nboth maps on one scale, " + legend(peak, note=note),
    }


def _side_by_side(left: list[str], right: list[str], gap: int = 4) -> str:
    width = max(len(line) for line in left)
    rows = []
    for i in range(max(len(left), len(right))):
        la = left[i] if i < len(left) else ""
        lb = right[i] if i < len(right) else ""
        rows.append(la.ljust(width + gap) + lb)
    return "\n".join(rows)


def _report(summary: dict) -> str:
    lines = ["", "whyte demo summary", "=================="]
    lines.append(
        f"detections published {summary['published']:,}: stored {summary['stored']:,}"
        f" + rejected {summary['rejected']:,} + duplicates {summary['duplicates']:,}"
        f" -> {'adds up' if summary['adds_up'] else 'DOES NOT ADD UP'}"
    )
    for name, c in summary["robots"].items():
        lines.append(
            f"  {name}: {c['detections_sent']:,} detections in {c['messages']:,} "
            f"messages, {c.get('retransmitted', 0)} retransmitted"
        )
    v = summary["visitor"]
    lines.append(
        f"  visitor: {v['valid']} valid, {v['duplicate']} re-sent, {v['invalid']} "
        f"invalid detections, {v['garbage_messages']} garbage message"
    )
    lines.append(f"retrains: {summary['retrains']}; model versions published:")
    for s in summary["snapshots"]:
        periods = ", ".join(_period(p) for p in s.get("periods_s", [])) or "none"
        days = s.get("train_days", [])
        span = f"{days[0]}..{days[-1]}" if days else "?"
        lines.append(
            f"  v{s['version']}: periods {periods}; {s.get('clusters')} clusters; "
            f"{s.get('bytes')} B; trained on {span}"
        )
    for label, m in summary["maps"].items():
        lines += [
            "",
            f"{label}: {m['time']}  predicted {m['predicted_per_hour']:.0f} vs true "
            f"{m['true_per_hour']:.0f} detections/hour over the site, spatial "
            f"correlation {m['correlation']:.2f}",
            m["text"],
        ]
    lines.append(f"\nwall time {summary.get('wall_s', 0):.0f} s")
    return "\n".join(lines)


def _period(seconds: float) -> str:
    return f"{seconds / 86400:.2f} d" if seconds >= 86400 else f"{seconds / 3600:.2f} h"
