"""`whyte-ingest`: the robot-side publisher and the ingest service.

    whyte-ingest publish --config whyte.toml --robot robot1 --sim --robots 3 --days 1
    whyte-ingest publish --config whyte.toml --robot lincoln1 --file 2017-05-25.txt --speed 60
    whyte-ingest ros2 --config whyte.toml --robot robot1 --topic /people
    whyte-ingest serve --config whyte.toml

Exit codes: 0 done or stopped by SIGINT/SIGTERM (the spool keeps what is
unacknowledged), 1 failure (e.g. acks never came), 2 bad configuration.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from whyte.core import helptext
from whyte.core.bus import open_service_session, stop_event_on_signals
from whyte.core.errors import DataError
from whyte.core.local_days import LocalDays
from whyte.core.settings import ConfigError, IngestSettings, Settings, add_set_argument, load_for
from whyte.core.timeparse import parse_time
from whyte.ingest.spool import Spool, SpoolError
from whyte.ros import bags

DEFAULT_SPEED = 1440.0  # a day of event time in a minute of wall time


def log(message: str) -> None:
    print(f"whyte-ingest: {message}", file=sys.stderr, flush=True)


def parse_start(text: str, tz: str, now: float | None = None) -> float:
    """The local midnight a replay's first day moves to: the day of any time of the one
    grammar (`whyte.core.timeparse`: `now`, `yesterday`, `monday`, an ISO date, ...).

    Replays shift by whole days, so every detection keeps its time of day; a
    time of day given is dropped and its local date used.
    """
    try:
        days = LocalDays(tz)
        moment = parse_time(text, days.zone, now)
    except ValueError as exc:
        raise ConfigError(f"--start: {exc}") from None
    return days.start(days.day_of(moment.timestamp()))


# -- publish -------------------------------------------------------------------------


def publish(args: argparse.Namespace, stop: threading.Event) -> int:
    from whyte.ingest import publisher as pub

    settings = _settings(args)
    site, robot = settings.site.id, settings.ingest.robot
    if args.speed < 0:
        raise ConfigError(f"--speed must be >= 0, got {args.speed}")
    spool = pub.spool_from_settings(settings.ingest, site, robot)
    try:
        return _publish(args, settings, spool, stop)
    finally:
        spool.close()


def _settings(args: argparse.Namespace) -> Settings:
    """The settings with --set and --robot laid over them (checked by the same rules)."""
    return load_for(args, {"ingest.robot": args.robot})


def _publish(
    args: argparse.Namespace, settings: Settings, spool: Spool, stop: threading.Event
) -> int:
    from whyte.ingest import publisher as pub

    site, robot, ingest = settings.site.id, settings.ingest.robot, settings.ingest
    source, first_seq = _source(args, settings, robot, spool)
    planned = pub.plan(source, ingest.batch_size, ingest.batch_age_s, ingest.coverage_interval_s)
    messages = pub.encoded(
        source, planned, site, robot, ingest.frame, first_seq, skip_below=spool.next_seq
    )
    plog = pub.stderr_log(f"whyte-ingest publish {robot}")
    if not len(source) and not source.spans and not spool.pending:
        plog("the source has no detections and no watched spans: nothing to publish")
        return 0
    plog(
        f"{len(source)} detections, {len(source.spans)} watched spans; seq {first_seq}.., "
        f"spool next seq {spool.next_seq}, {len(spool.pending)} unacknowledged"
        + (f", cut a torn tail of {spool.torn_bytes} bytes" if spool.torn_bytes else "")
    )
    session = open_service_session(settings.bus, stop, plog)
    if session is None:  # stopped while waiting for the router: the spool keeps everything
        return 0
    with (
        session,
        pub.publisher_from_settings(
            session, settings, robot, spool, plog, source.spans
        ) as publisher,
    ):
        timeout_s = _ack_timeout(args, settings.ingest)
        code = publisher.run(messages, args.speed, stop, wait=not args.no_wait, timeout_s=timeout_s)
    plog("done" if code == 0 else f"failed (exit {code})")
    if args.json:
        c = publisher.counters
        print(
            json.dumps(
                {
                    "robot": robot,
                    "exit": code,
                    "messages": c.published,
                    "detections_sent": c.detections,
                    "acked": c.acked,
                    "retransmitted": c.retransmitted,
                    "retransmitted_detections": c.retransmitted_detections,
                    "backlog": len(spool.pending),
                    "next_seq": spool.next_seq,
                }
            ),
            flush=True,
        )
    return code


def _ack_timeout(args: argparse.Namespace, ingest: IngestSettings) -> float | None:
    """--ack-timeout, else ingest.ack_timeout_s; negative = wait forever (None)."""
    timeout = ingest.ack_timeout_s if args.timeout is None else args.timeout
    return None if timeout < 0 else float(timeout)


def _source(args: argparse.Namespace, settings: Settings, robot: str, spool: Spool):
    """The replayed source, attached to the spool (a restart reuses the recorded start)."""
    from whyte.ingest import publisher as pub

    tz = settings.site.zone.key
    start = parse_start(args.start, tz)
    ingest = settings.ingest
    batching = (ingest.batch_size, ingest.batch_age_s, ingest.coverage_interval_s)
    if args.sim == bool(args.file):
        raise ConfigError("give exactly one of --sim or --file FILE")
    if args.sim:
        if args.robots < 1 or args.days <= 0:
            raise ConfigError("--robots must be >= 1 and --days > 0")
        signature = _signature(
            "sim", robot, args.robots, args.days, args.seed, args.per_day, tz, args.start, batching
        )
    else:
        path = Path(args.file)
        if not (path.is_file() or bags.is_bag(path)):
            raise ConfigError(f"--file {path}: no such file (or rosbag2 directory)")
        bag = bags.options_from_args(args)
        signature = _signature(
            "lincoln", str(path.resolve()), _size(path), tz, args.start, batching
        ) + (_signature("", bag) if bags.is_bag(path) else "")
    first_seq, start_used = spool.begin_source(signature, start)
    try:
        if args.sim:
            source = pub.sim_source(
                robot, args.robots, args.days, args.seed, args.per_day, start_used, tz
            )
        else:
            source = pub.lincoln_source(
                path, start_used, tz, settings.site.bounds, align_midnight=True, bag=bag
            )
    except (OSError, ValueError) as exc:
        raise ConfigError(str(exc)) from None
    return source, first_seq


def _size(path: Path) -> int:
    """Bytes of a file, or of every file of a bag directory."""
    if path.is_dir():
        return sum(p.stat().st_size for p in path.iterdir() if p.is_file())
    return path.stat().st_size


def _signature(*parts: object) -> str:
    return "|".join(str(p) for p in parts)


# -- serve ---------------------------------------------------------------------------


def serve(args: argparse.Namespace, stop: threading.Event) -> int:
    from whyte.ingest.serve import run

    return run(load_for(args), stop)


# -- ros2 ----------------------------------------------------------------------------


def ros2(args: argparse.Namespace, stop: threading.Event) -> int:
    from whyte.ingest import publisher as pub
    from whyte.ros import rmw_ingest as live

    settings = _settings(args)
    log = pub.stderr_log(f"whyte-ingest ros2 {settings.ingest.robot}")
    return live.run(args, settings, stop, log)


def _add_ros2(sub: Any) -> None:
    r = sub.add_parser(
        "ros2",
        help="live detections of a ROS 2 robot from its rmw_zenoh bus, through a disk spool",
    )
    r.add_argument("--config", help="whyte TOML config")
    add_set_argument(r)
    r.add_argument("--robot", help="robot name (default: setting ingest.robot)")
    r.add_argument("--topic", help="ROS topic, e.g. /people (default: setting ros2.topic)")
    r.add_argument(
        "--type",
        help="message type, e.g. people_msgs/msg/People (default: setting ros2.type)",
    )
    r.add_argument("--domain", type=int, help="ROS domain id (default: setting ros2.domain)")
    r.add_argument("--frame", help="the map frame (default: setting ros2.frame)")
    r.add_argument(
        "--tf",
        nargs=3,
        type=float,
        metavar=("X", "Y", "YAW"),
        help="static transform from the detections' frame to the map frame",
    )
    r.add_argument(
        "--time",
        choices=("header", "receive"),
        help="detection time: header stamp or receive time (default: setting ros2.time)",
    )
    r.add_argument(
        "--msg-def",
        action="append",
        default=[],
        metavar="TYPE=FILE",
        help="a .msg definition for a type rosbags does not know (repeatable)",
    )
    bags.add_positions_argument(r)
    r.set_defaults(func=ros2)


# -- entry point ---------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="whyte-ingest", description=helptext.summary(__doc__))
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("publish", help="replay detections as a robot, through a disk spool")
    p.add_argument("--config", help="whyte TOML config")
    add_set_argument(p)
    p.add_argument("--robot", help="robot name (default: setting ingest.robot)")
    p.add_argument(
        "--file",
        help="Lincoln-format file: t x y ... (optional 3-line header), "
        "a .npy n x 3 array of t, x, y, or a ROS bag (rosbag2 directory, .db3, .mcap, "
        ".bag; needs whyte[ros])",
    )
    bags.add_bag_arguments(p)
    p.add_argument("--sim", action="store_true", help="replay the seeded T-junction simulator")
    p.add_argument("--robots", type=int, default=1, help="simulated robots robot1..N (--sim)")
    p.add_argument("--days", type=float, default=1.0, help="simulated days (--sim)")
    p.add_argument("--seed", type=int, default=0, help="simulator seed (--sim)")
    p.add_argument(
        "--per-day",
        type=float,
        default=32_000.0,
        help="expected detections of all robots on a Wednesday (--sim)",
    )
    p.add_argument(
        "--start",
        default="now",
        help="the day the replay's first day moves to, any time of whyte-query's grammar "
        "(site tz): 'now' (today), 'yesterday', 'now-3d', 'tomorrow 09:00', an ISO date; whole "
        "days, so times of day are kept; ingest refuses detections more than "
        "ingest.max_future_s ahead (default: %(default)s)",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=DEFAULT_SPEED,
        help="event time runs SPEED x faster than wall time; 0 = as fast as possible "
        "(default: %(default)g, a day in a minute; 1 = real time)",
    )
    p.add_argument(
        "--no-wait",
        action="store_true",
        help="exit after the last message without waiting for acks",
    )
    p.add_argument(
        "--json", action="store_true", help="print a summary as one JSON line on stdout at the end"
    )
    p.add_argument(  # named for what it waits for; --timeout is the old spelling, kept
        "--ack-timeout",
        "--timeout",
        dest="timeout",
        type=float,
        default=None,
        metavar="SECONDS",
        help="seconds to wait for acks after the last message (default: setting "
        "ingest.ack_timeout_s; negative = forever)",
    )
    p.set_defaults(func=publish)

    _add_ros2(sub)

    s = sub.add_parser("serve", help="validate every robot's messages and forward them")
    s.add_argument("--config", help="whyte TOML config")
    add_set_argument(s)
    s.set_defaults(func=serve)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop = stop_event_on_signals()
    try:
        return args.func(args, stop)
    except (ConfigError, SpoolError, DataError) as exc:
        log(f"error: {exc}")
        return 2
    except ValueError as exc:  # e.g. a bad site or robot name
        log(f"error: {exc}")
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
