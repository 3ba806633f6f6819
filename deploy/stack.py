"""`whyte-stack`: the whole system on one machine.

    whyte-stack up --config whyte.toml     a local zenoh router, store, ingest and trainer
    whyte-stack demo [--days 7.5] [--json] the same on a temporary directory, with simulated
                                           robots replaying a week at high speed

Children are separate processes (``python -m <package> ...``) whose log lines
are prefixed with their name. A child that crashes is started again after a
delay doubling from 1 s to 30 s (systemd's ``Restart=on-failure``); five
crashes of one child within 300 s, or an exit with code 0 or 2 (stopped,
config refused), stop the stack with one line. Ctrl-C (or SIGTERM) stops them
all cleanly, in reverse order of their start, so buffers are flushed and
sessions closed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from whyte.core import helptext
from whyte.core.bus import stop_event_on_signals
from whyte.core.processes import RestartPolicy, Supervisor
from whyte.core.settings import ConfigError, RouterSettings, add_set_argument, load_for
from whyte.deploy.demo import run_demo
from whyte.deploy.launch import start_services


def log(message: str) -> None:
    print(f"[stack] {message}", file=sys.stderr, flush=True)


def router_port(router: RouterSettings) -> int:
    """The TCP port of the first `router.listen` endpoint (tcp/<host>:<port>)."""
    endpoints = router.listen
    if not endpoints:
        raise ConfigError("router.listen is empty: the stack needs a local router endpoint")
    try:
        return int(endpoints[0].rsplit(":", 1)[1].split("#")[0])
    except (IndexError, ValueError):
        raise ConfigError(f"router.listen: cannot read a port from {endpoints[0]!r}") from None


def watch(supervisor: Supervisor, stop: threading.Event) -> int:
    """Wait for Ctrl-C, restarting crashed services; 1 when one keeps crashing."""
    while not stop.wait(0.2):
        reason = supervisor.supervise()
        if reason:
            log(reason)
            return 1
    return 0


def up(args: argparse.Namespace, stop: threading.Event) -> int:
    settings = load_for(args)
    port = router_port(settings.router)
    overrides = [f"--set={item}" for item in args.set or ()]
    with Supervisor(restart=RestartPolicy()) as supervisor:
        start_services(supervisor, Path(args.config), port, *overrides)
        log(f"up: router on port {port}, site {settings.site.id}; Ctrl-C stops everything")
        code = watch(supervisor, stop)
        codes = supervisor.stop_all()
    log("stopped: " + ", ".join(f"{name} {code}" for name, code in codes.items()))
    return code


def demo(args: argparse.Namespace, stop: threading.Event) -> int:
    with tempfile.TemporaryDirectory(prefix="whyte-demo-") as directory:
        return run_demo(Path(args.dir or directory), args, stop)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="whyte-stack",
        description=helptext.summary(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=helptext.body(__doc__),
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("up", help="run router, store, ingest and trainer from one config")
    p.add_argument("--config", required=True, help="whyte TOML config (see deploy/whyte.toml)")
    add_set_argument(p)  # passed on to every service
    p.set_defaults(func=up)
    d = sub.add_parser("demo", help="the stack with simulated robots replaying a week")
    d.add_argument(
        "--days",
        type=float,
        default=7.5,
        help="simulated days, starting on a Monday (default 7.5: Monday to the next "
        "Monday noon, so that every weekday closes)",
    )
    d.add_argument("--robots", type=int, default=3, help="simulated robots (default 3)")
    d.add_argument(
        "--speed",
        type=float,
        default=7200.0,
        help="event time runs SPEED x faster than wall time (default 7200: a day in 12 s)",
    )
    d.add_argument("--seed", type=int, default=7, help="simulator seed")
    d.add_argument(
        "--per-day",
        type=float,
        default=32_000.0,
        help="expected detections on a Wednesday, all robots (default 32000)",
    )
    d.add_argument("--dir", help="keep the demo's data in DIR instead of a temporary directory")
    d.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    d.add_argument("--quiet", action="store_true", help="do not relay the processes' logs")
    d.set_defaults(func=demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop = stop_event_on_signals()
    started = time.monotonic()
    try:
        return args.func(args, stop)
    except (ConfigError, TimeoutError, RuntimeError) as exc:
        log(f"error: {exc}")
        return 2 if isinstance(exc, ConfigError) else 1
    finally:
        log(f"finished in {time.monotonic() - started:.1f} s")


if __name__ == "__main__":
    sys.exit(main())
