"""Start one site's services as children (router, store, ingest, trainer) and simulated robots.

Shared by `whyte-stack up`, `whyte-stack demo` and the retrain bench, so that
neither of the two commands imports the other.
"""

from __future__ import annotations

from pathlib import Path

from whyte.core.processes import Supervisor, port_open, python_module, wait_until

SERVICES = (
    ("router", "whyte.deploy.router", ()),
    ("store", "whyte.store", ("serve",)),
    ("ingest", "whyte.ingest", ("serve",)),
    ("trainer", "whyte.trainer", ("serve",)),
)


def start_services(
    supervisor: Supervisor, config_path: Path, port: int, *extra: str, timeout_s: float = 30.0
) -> None:
    """Start router, then store, ingest and trainer (each with `extra` arguments, e.g.
    ``--set=...``); return when the router accepts links."""
    for name, module, args in SERVICES:
        argv = python_module(module, *args, "--config", str(config_path), *extra)
        supervisor.start(name, argv)
        if name == "router":
            wait_until(lambda: port_open(port), timeout_s, f"the router on port {port}")
    crashed = supervisor.exited()
    if crashed:
        raise RuntimeError(f"{crashed[0].name} exited with code {crashed[0].process.returncode}")


def sim_robot(
    config_path: Path,
    robot: str,
    robots: int,
    days: float,
    per_day: float,
    start: str,
    speed: float,
    *extra: str,
) -> list[str]:
    """argv of `whyte-ingest publish --sim` for one of `robots` simulated robots."""
    return python_module(
        "whyte.ingest",
        "publish",
        "--config",
        str(config_path),
        "--robot",
        robot,
        "--sim",
        "--robots",
        str(robots),
        "--days",
        str(days),
        "--per-day",
        str(per_day),
        "--start",
        start,
        "--speed",
        str(speed),
        *extra,
    )
