"""``whyte-query``: ask a warped-hypertime model where and when people will be.

The model comes from the bus (the latest snapshot of ``--site``/``--area``,
through ``--connect`` or the ``bus.*`` settings of ``--config``) or from a
snapshot file (``--snapshot FILE``, no zenoh at all). Every subcommand prints
a human summary, or one JSON object with ``--json``.

Exit codes: 0 success; 2 bad arguments or no usable model (one line on
stderr, no traceback); 130 interrupted.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from datetime import datetime, tzinfo
from typing import Any, NoReturn

import numpy as np

from whyte.core import keys
from whyte.core.settings import ConfigError, add_set_argument, load_for
from whyte.core.timeparse import format_duration, parse_duration, parse_time, site_zone
from whyte.query import questions, render, status
from whyte.query.coverage import WeekCoverage
from whyte.query.levels import WEEKDAYS
from whyte.query.peer import HeldSnapshot, NoModelError, QueryPeer
from whyte.query.snapshot import SnapshotError
from whyte.ros import costmap as nav2_live
from whyte.ros import nav2

PROG = "whyte-query"
DESCRIPTION = (
    "Ask a warped-hypertime model where and when people will be: from the latest\n"
    "snapshot on the bus (--connect/--config) or from a snapshot file (--snapshot)."
)
EPILOG = """\
times: ISO 8601 with a zone (2026-12-15T09:00+01:00), or in the site's zone:
  now, now+2h, today 14:00, tomorrow 09:00, monday 08:30 (the next Monday),
  each optionally followed by +/- a duration. durations: 30m, 1h30m, 2h, 1d.

examples:
  whyte-query --snapshot model.snap info
  whyte-query --connect tcp/127.0.0.1:7447 --site lincoln info --json
  whyte-query --snapshot model.snap at -4.5 0 --from "tomorrow 08:00" --to "tomorrow 09:30"
  whyte-query --snapshot model.snap map --at "tomorrow 08:45" --cell 0.5
  whyte-query --snapshot model.snap best-time -4.5 0 --between "tomorrow 06:00" \\
      "tomorrow 20:00" --duration 30m

exit codes: 0 success, 2 bad arguments or no usable model (one line on stderr), 130 Ctrl-C.
"""


class UsageError(Exception):
    """A bad argument or an unusable model source: one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see {self.prog} --help)")


# -- arguments ----------------------------------------------------------------
def _common(parser: argparse.ArgumentParser, model: bool = True) -> None:
    """Options accepted before or after the subcommand (absent unless given).

    `model` False (status, fleet: they read the bus, not a model) leaves out
    ``--snapshot``.
    """
    s = argparse.SUPPRESS
    group = parser.add_argument_group("model source" if model else "bus")
    if model:
        group.add_argument(
            "--snapshot",
            metavar="FILE",
            default=s,
            help="read the model from a snapshot file (offline, no zenoh)",
        )
    group.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=s,
        help="zenoh endpoint of a router, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--config", metavar="FILE", default=s, help="whyte TOML config (site.*, bus.*, query.*)"
    )
    add_set_argument(group, default=s)
    group.add_argument("--site", default=s, help="site name (default: setting site.id)")
    group.add_argument("--area", default=s, help="area of the site (default: query.area)")
    group.add_argument(  # named for what it waits for; --timeout is the old spelling, kept
        "--model-timeout" if model else "--reply-timeout",
        "--timeout",
        dest="timeout",
        type=float,
        metavar="SECONDS",
        default=s,
        help="how long to wait for a model snapshot (default: query.timeout)"
        if model
        else "how long to collect status replies (default 3 s)",
    )
    group.add_argument(
        "--tz",
        default=s,
        help="IANA zone for relative times and output (default: the model's "
        "zone if it records one, else setting site.tz)",
    )
    parser.add_argument(
        "--json", action="store_true", default=s, help="print one JSON object instead of text"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _common(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, (add, run, help_text) in COMMANDS.items():
        child = sub.add_parser(
            name,
            help=help_text,
            description=help_text,
            epilog=EPILOG,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        add(child)
        _common(child)
        child.set_defaults(run=run)
    for name, (add, run, help_text) in OPS_COMMANDS.items():  # no model fetched first
        child = sub.add_parser(name, help=help_text, description=help_text)
        add(child)
        _common(child, model=False)
        child.set_defaults(run=run, ops=True)
    return parser


def _add_info(p: argparse.ArgumentParser) -> None:
    del p  # no own arguments


def _add_at(p: argparse.ArgumentParser) -> None:
    p.add_argument("x", type=float, help="x of the place, metres")
    p.add_argument("y", type=float, help="y of the place, metres")
    p.add_argument("--from", dest="t_from", required=True, metavar="T1", help="interval start")
    p.add_argument("--to", dest="t_to", required=True, metavar="T2", help="interval end (> T1)")
    p.add_argument(
        "--radius",
        type=float,
        metavar="R",
        help="half-side of the square around (X, Y), metres (default query.radius_m)",
    )


def _add_map(p: argparse.ArgumentParser) -> None:
    p.add_argument("--at", dest="t_at", required=True, metavar="TIME", help="time of the map")
    p.add_argument(
        "--cell", type=float, metavar="M", help="cell size, metres (default query.cell_m)"
    )
    p.add_argument(
        "--quantity",
        choices=questions.QUANTITIES,
        default="rate",
        help="rate: detections per m² per hour (default); count: expected detections "
        "per cell in one hour; p-any: probability of at least one detection per cell "
        "in one hour",
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument("--csv", metavar="FILE", help="write the grid as CSV (x_m, y_m, rates)")
    out.add_argument("--png", metavar="FILE", help="write a PNG image (needs whyte[png])")
    p.add_argument(
        "--format",
        choices=("heat", "nav2"),
        default="heat",
        help="nav2: write PREFIX.pgm + PREFIX.yaml (map_server, mode raw) with the cost "
        "P(a detection in the cell during --for) in percent, for a costmap filter mask",
    )
    p.add_argument("--out", metavar="PREFIX", help="output prefix of --format nav2")
    p.add_argument(
        "--for",
        dest="span",
        default="1h",
        metavar="D",
        help="--format nav2: the interval [--at, --at + D) the cost covers (default 1h)",
    )
    nav2.add_unobserved_argument(p)


def _add_best_time(p: argparse.ArgumentParser) -> None:
    p.add_argument("x", type=float, help="x of the service, metres")
    p.add_argument("y", type=float, help="y of the service, metres")
    p.add_argument(
        "--between",
        nargs=2,
        required=True,
        metavar=("T1", "T2"),
        help="the window the service must fit in",
    )
    p.add_argument("--duration", required=True, metavar="D", help="service duration, e.g. 30m")
    p.add_argument("--least", action="store_true", help="find when the FEWEST people are met")
    p.add_argument("--step", metavar="S", help="step between candidate starts (default query.step)")
    p.add_argument(
        "--radius",
        type=float,
        metavar="R",
        help="half-side of the square around (X, Y), metres (default query.radius_m)",
    )
    p.add_argument("--top", type=int, default=3, metavar="N", help="print the N best starts")


# -- the model source -----------------------------------------------------------
def _place_overrides(args: argparse.Namespace) -> dict[str, str]:
    """--site and --area as the settings they stand for (checked by their rules)."""
    flags = {"site.id": getattr(args, "site", None), "query.area": getattr(args, "area", None)}
    return {name: value for name, value in flags.items() if value}


class Context:
    """Resolved settings, the held snapshot and the zone answers are read in."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.now = time.time()  # one "now" for every time of the question
        self.json = bool(getattr(args, "json", False))
        try:
            self.settings = load_for(args, _place_overrides(args))
        except ConfigError as exc:
            raise UsageError(str(exc)) from None
        self.site, self.area = self.settings.site.id, self.settings.query.area
        self.held = self._held()
        self.model = self.held.model
        meta = self.model.metadata
        if getattr(args, "snapshot", None) is not None:  # offline: the model says where it is
            self.site = getattr(args, "site", None) or meta.get("site") or self.site
            self.area = getattr(args, "area", None) or meta.get("area") or self.area
        zone_name = getattr(args, "tz", None) or meta.get("tz") or self.settings.site.zone.key
        try:
            self.zone: tzinfo = site_zone(zone_name)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        self.zone_name = str(zone_name)

    def _held(self) -> HeldSnapshot:
        path = getattr(self.args, "snapshot", None)
        if path is not None:
            return _from_file(path)
        timeout = getattr(self.args, "timeout", None)
        timeout = float(self.settings.query.timeout if timeout is None else timeout)
        if not (timeout > 0 and math.isfinite(timeout)):
            raise UsageError(
                f"--model-timeout must be a positive number of seconds, got {timeout:g}"
            )
        connect = getattr(self.args, "connect", None)
        from whyte.core.bus import zenoh_config
        from whyte.core.signing import Verifier
        from whyte.query.floor import VersionFloor

        try:
            conf = zenoh_config(self.settings.bus, connect=connect)
            trust = Verifier.for_site(self.settings.site, "trainer")
            floor = VersionFloor.for_site(self.settings.site, "query")
            with QueryPeer(
                conf, self.site, self.area, query_timeout_s=timeout, trust=trust, floor=floor
            ) as peer:
                peer.wait_for_model(timeout)
                return peer.held  # type: ignore[return-value]
        except ConfigError as exc:
            raise UsageError(str(exc)) from None
        except NoModelError as exc:
            raise UsageError(
                f"{exc}; is a trainer or router with the model reachable "
                f"(--connect, --site, --area)?"
            ) from None

    def time(self, text: str, what: str) -> float:
        try:
            return parse_time(text, self.zone, now=self.now).timestamp()
        except ValueError as exc:
            raise UsageError(f"{what}: {exc}") from None

    def show(self, t: float) -> str:
        return datetime.fromtimestamp(t, self.zone).strftime("%a %Y-%m-%d %H:%M")

    def iso(self, t: float) -> str:
        return datetime.fromtimestamp(t, self.zone).isoformat(timespec="seconds")


def _from_file(path: str) -> HeldSnapshot:
    try:
        peer = QueryPeer.from_file(path)
    except FileNotFoundError:
        raise UsageError(f"snapshot file not found: {path}") from None
    except IsADirectoryError:
        raise UsageError(f"snapshot path is a directory: {path}") from None
    except OSError as exc:
        raise UsageError(f"cannot read snapshot {path}: {exc.strerror or exc}") from None
    except SnapshotError as exc:
        raise UsageError(f"unusable snapshot {path}: {exc}") from None
    return peer.held  # type: ignore[return-value]


# -- subcommands ------------------------------------------------------------------
def run_info(ctx: Context) -> dict[str, Any]:
    model, meta = ctx.model, dict(ctx.model.metadata)
    clusters = []
    for j in range(model.n_clusters):
        sd = np.sqrt(np.diag(model.covariances_[j])[:2])
        clusters.append(
            {
                "x_m": float(model.means_[j, 0]),
                "y_m": float(model.means_[j, 1]),
                "sd_x_m": float(sd[0]),
                "sd_y_m": float(sd[1]),
                "weight": float(model.alphas_[j]),
            }
        )
    span = _training_span(meta)
    recorded = meta.get("week")  # as trained, not folded onto days
    coverage = None if recorded is None else WeekCoverage.from_plain(recorded)
    result = {
        "key": keys.model(ctx.site, ctx.area),
        "site": meta.get("site"),
        "area": meta.get("area"),
        "model_tz": meta.get("tz"),
        "model_clock": model.clock_tz,
        "week_coverage_h": None if coverage is None else coverage.hours(),
        "answer_coverage_h": None if coverage is None else questions.coverage_of(model).hours(),
        "source": ctx.held.source,
        "version": ctx.held.version,
        "size_bytes": ctx.held.size_bytes,
        "training_span": None
        if span is None
        else {
            "start": ctx.iso(span[0]),
            "end": ctx.iso(span[1]),
            "days": (span[1] - span[0]) / 86400.0,
        },
        "periods_s": [float(p) for p in model.periods_],
        "weekday_levels": None
        if model.levels is None
        else dict(zip(WEEKDAYS, model.levels.to_plain(), strict=True)),
        "clusters": clusters,
        "cell_m": model.cell_m,
        "bin_s": model.bin_s,
        "tz": ctx.zone_name,
        "fit": _jsonable(_fit_metrics(meta)),
        "selection": _jsonable(meta.get("selection")),
        "metadata": _jsonable({k: v for k, v in meta.items() if k not in ("version", "week")}),
    }
    if not ctx.json:
        print(render.info_text(result))
    return result


FIT_KEYS = (
    "rmsd",
    "holdout",
    "holdout_rmsd",
    "current_holdout_rmsd",
    "score",
    "loglik",
    "n",
    "train_detections",
    "coverage_s",
    "dropped",
    "fit_s",
    "clusters",
    "tried_s",
)


def _fit_metrics(meta: dict[str, Any]) -> dict[str, Any]:
    """The fit metrics a snapshot records (the trainer's, and a ``metrics`` dict if any)."""
    metrics = {k: meta[k] for k in FIT_KEYS if k in meta}
    if isinstance(meta.get("metrics"), dict):
        metrics.update(meta["metrics"])
    return metrics


def _training_span(meta: dict[str, Any]) -> tuple[float, float] | None:
    """[t0, t1] of the training data: explicit fields, else the trainer's coverage summary."""
    for name in ("training_span", "train_span", "span"):
        value = meta.get(name)
        if isinstance(value, list | tuple) and len(value) == 2:
            return float(value[0]), float(value[1])
    coverage = meta.get("coverage") if isinstance(meta.get("coverage"), dict) else {}
    for source in (meta, coverage):
        for lo, hi in (("train_start", "train_end"), ("t0", "t1")):
            if isinstance(source.get(lo), int | float) and isinstance(source.get(hi), int | float):
                return float(source[lo]), float(source[hi])
    return None


def _radius(ctx: Context) -> float:
    radius = ctx.args.radius if ctx.args.radius is not None else ctx.settings.query.radius_m
    if not (math.isfinite(radius) and radius > 0):
        raise UsageError(f"--radius must be a positive number of metres, got {radius:g}")
    return float(radius)


def run_at(ctx: Context) -> dict[str, Any]:
    t0, t1 = ctx.time(ctx.args.t_from, "--from"), ctx.time(ctx.args.t_to, "--to")
    if t1 <= t0:
        raise UsageError(f"--to ({ctx.show(t1)}) must be after --from ({ctx.show(t0)})")
    radius = _radius(ctx)
    x, y = _point(ctx)
    answer = questions.expected_near(ctx.model, x, y, t0, t1, radius)
    expected = answer.expected
    result = {
        "x_m": x,
        "y_m": y,
        "region": "square",
        "radius_m": radius,
        "side_m": 2 * radius,
        "from": ctx.iso(t0),
        "to": ctx.iso(t1),
        "duration_s": t1 - t0,
        **answer.as_dict(),
        "version": ctx.held.version,
    }
    if not ctx.json:
        print(
            f"expected {_count(expected)} people detections in the {2 * radius:g} m x "
            f"{2 * radius:g} m square centred on ({x:g}, {y:g})"
        )
        print(f"  {_uncertainty(answer)}")
        print(
            f"from {ctx.show(t0)} to {ctx.show(t1)} {ctx.zone_name} "
            f"({format_duration(t1 - t0)}); model version {ctx.held.version}"
        )
        warning = _coverage_warning(answer.exposure)
        if warning:
            print(warning)
    return result


def _uncertainty(answer: questions.Count) -> str:
    spread = (
        f"negative binomial, dispersion {answer.dispersion:.3g}"
        if answer.dispersion > 0
        else "Poisson"
    )
    return (
        f"{answer.level:.0%} interval {answer.low}–{answer.high} ({spread}); "
        f"P(at least one) {_percent(answer.p_any)}"
    )


def _percent(p: float) -> str:
    """62%, and "< 1%" / "> 99%" rather than a rounded 0% or 100%."""
    if 0 < p < 0.01:
        return "< 1%"
    if 0.99 < p < 1:
        return "> 99%"
    return f"{p:.0%}"


def _coverage_warning(exposure: questions.Exposure | None) -> str | None:
    """One line when the time asked about was (partly) never observed, or coverage is unknown."""
    if exposure is None:
        return "note: this snapshot records no coverage: it cannot say which hours were observed"
    if not exposure.any_unobserved:
        return None
    return (
        f"WARNING: {exposure.unobserved:.0%} of this time falls in hours the model never "
        f"observed: the prediction there is an extrapolation, not a measurement"
    )


def _point(ctx: Context) -> tuple[float, float]:
    x, y = float(ctx.args.x), float(ctx.args.y)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise UsageError(f"X and Y must be finite numbers of metres, got {x:g}, {y:g}")
    return x, y


def run_map(ctx: Context) -> dict[str, Any]:
    if ctx.args.format == "nav2":
        return run_nav2_map(ctx)
    if ctx.args.out:
        raise UsageError("--out is the prefix of --format nav2")
    t = ctx.time(ctx.args.t_at, "--at")
    cell = ctx.args.cell if ctx.args.cell is not None else ctx.settings.query.cell_m
    if not (math.isfinite(cell) and cell > 0):
        raise UsageError(f"--cell must be a positive number of metres, got {cell:g}")
    bounds = questions.model_bounds(ctx.model, ctx.settings.site.bounds)
    terminal = not (ctx.json or ctx.args.csv or ctx.args.png)
    if terminal and ctx.args.cell is None:
        cell = _cell_fitting_terminal(cell, bounds[1] - bounds[0])
    try:
        grid = questions.presence_map(ctx.model, t, cell, bounds)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    values = grid.quantity(ctx.args.quantity)
    written = None
    if ctx.args.csv:
        written = _write(ctx.args.csv, lambda f: _write_csv(grid, ctx.args.quantity, f), "CSV")
    elif ctx.args.png:
        written = _write_png(ctx, grid, values, ctx.args.png)
    result = {
        "at": ctx.iso(t),
        "cell_m": float(cell),
        "bounds_m": list(bounds),
        "shape": [int(grid.rate.shape[0]), int(grid.rate.shape[1])],
        "x_edges": grid.x_edges.tolist(),
        "y_edges": grid.y_edges.tolist(),
        "max_rate_per_m2_h": float(grid.rate.max()),
        "quantity": ctx.args.quantity,
        "unit": QUANTITY_UNITS[ctx.args.quantity],
        "max": float(values.max()),
        "coverage": None if grid.exposure is None else grid.exposure.as_dict(),
        "unobserved": None if grid.exposure is None else grid.exposure.any_unobserved,
        "version": ctx.held.version,
        "file": written,
    }
    warning = _coverage_warning(grid.exposure)
    if warning and not ctx.json:  # before the map: its legend stays the last line
        print(warning)
    if ctx.json:
        result["rate_per_m2_h"] = grid.rate.tolist()
        result["values"] = values.tolist()
    elif written:
        print(
            f"wrote {written}: {grid.rate.shape[0]} x {grid.rate.shape[1]} cells of {cell:g} m "
            f"at {ctx.show(t)} {ctx.zone_name} ({QUANTITY_UNITS[ctx.args.quantity]})"
        )
    else:
        title = (
            f"predicted {QUANTITY_UNITS[ctx.args.quantity]} at {ctx.show(t)} {ctx.zone_name} "
            f"(model version {ctx.held.version}, {cell:g} m cells)"
        )
        print(render.heat_map(grid, title, values, QUANTITY_UNITS[ctx.args.quantity]))
    return result


def run_nav2_map(ctx: Context) -> dict[str, Any]:
    """PREFIX.pgm + PREFIX.yaml as nav2's map_server loads them (see ros/nav2.py)."""
    if not ctx.args.out or ctx.args.csv or ctx.args.png:
        raise UsageError("--format nav2 needs --out PREFIX (and no --csv/--png)")
    t0 = ctx.time(ctx.args.t_at, "--at")
    t1 = t0 + _duration(ctx.args.span, "--for")
    cell = ctx.args.cell if ctx.args.cell is not None else ctx.settings.query.cell_m
    if not (math.isfinite(cell) and cell > 0):
        raise UsageError(f"--cell must be a positive number of metres, got {cell:g}")
    bounds = questions.model_bounds(ctx.model, ctx.settings.site.bounds)
    exposure = questions.exposure_of(ctx.model, t0, t1)
    try:
        fill = nav2.parse_unobserved(ctx.args.unobserved)
        xe, ye, counts = questions.presence_counts(ctx.model, t0, t1, cell, bounds)
        mask, warning = nav2.covered_mask(nav2.mask_from_counts(counts, xe, ye), exposure, fill)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    try:
        pgm, yml = nav2.write_map(ctx.args.out, mask)
    except OSError as exc:
        raise UsageError(f"cannot write {ctx.args.out}.pgm/.yaml: {exc.strerror or exc}") from None
    if not ctx.json:
        if warning:
            print(warning)
        print(
            f"wrote {pgm} + {yml}: {mask.width} x {mask.height} cells of {cell:g} m, "
            f"{ctx.show(t0)}..{ctx.show(t1)} {ctx.zone_name}, {mask.summary()}"
        )
    return {
        "from": ctx.iso(t0),
        "to": ctx.iso(t1),
        "cell_m": float(cell),
        "origin": [mask.origin_x, mask.origin_y, 0.0],
        "width": mask.width,
        "height": mask.height,
        "max_cost": mask.max_known_cost(),
        "unknown_cells": mask.unknown_cells(),
        "coverage": None if exposure is None else exposure.as_dict(),
        "unobserved": None if exposure is None else exposure.any_unobserved,
        "warning": warning,
        "pgm": str(pgm),
        "yaml": str(yml),
        "version": ctx.held.version,
    }


QUANTITY_UNITS = {
    "rate": "detections per m² per hour",
    "count": "expected detections per cell in one hour",
    "p-any": "probability of at least one detection per cell in one hour",
}


NICE_CELLS_M = (0.1, 0.2, 0.25, 0.5, 1.0, 2.0, 2.5, 5.0, 10.0, 20.0, 25.0, 50.0, 100.0)


def _cell_fitting_terminal(cell: float, width_m: float) -> float:
    """The default cell, or the next round size whose heat map fits the terminal width."""
    columns = shutil.get_terminal_size((100, 40)).columns
    max_cells = max(10, (columns - 10) // 2)  # 2 characters per cell, 10 for the y labels
    if width_m / cell <= max_cells:
        return cell
    return next(
        (c for c in NICE_CELLS_M if c >= cell and width_m / c <= max_cells), width_m / max_cells
    )


def _write(path: str, write: Callable[[Any], None], what: str) -> str:
    try:
        with open(path, "w", newline="") as handle:
            write(handle)
    except OSError as exc:
        raise UsageError(f"cannot write {what} {path}: {exc.strerror or exc}") from None
    return path


def _write_csv(grid: questions.PresenceMap, quantity: str, handle: Any) -> None:
    """Every quantity per cell; the one asked for is also the last column, `value`."""
    xc, yc = grid.centres()
    per_cell, chance, chosen = grid.per_cell_hour, grid.quantity("p-any"), grid.quantity(quantity)
    writer = csv.writer(handle)
    writer.writerow(
        ["x_m", "y_m", "rate_per_m2_h", "expected_per_cell_h", "p_any_per_cell_h", "value"]
    )
    for i, x in enumerate(xc):
        for j, y in enumerate(yc):
            writer.writerow(
                [
                    f"{x:.6g}",
                    f"{y:.6g}",
                    f"{grid.rate[i, j]:.6g}",
                    f"{per_cell[i, j]:.6g}",
                    f"{chance[i, j]:.6g}",
                    f"{chosen[i, j]:.6g}",
                ]
            )


def _write_png(ctx: Context, grid: questions.PresenceMap, values: np.ndarray, path: str) -> str:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UsageError(
            "--png needs matplotlib: pip install 'whyte[png]' (or use --csv)"
        ) from None
    fig, ax = plt.subplots(figsize=(7, 6.5))
    extent = (grid.x_edges[0], grid.x_edges[-1], grid.y_edges[0], grid.y_edges[-1])
    image = ax.imshow(values.T, origin="lower", extent=extent, cmap="magma", aspect="equal")
    fig.colorbar(image, ax=ax, label=QUANTITY_UNITS[ctx.args.quantity])
    ax.set(
        xlabel="x (m)",
        ylabel="y (m)",
        title=f"{ctx.show(grid.t)} {ctx.zone_name} — model v{ctx.held.version}",
    )
    try:
        fig.savefig(path, dpi=100)
    except OSError as exc:
        raise UsageError(f"cannot write PNG {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return path


def run_best_time(ctx: Context) -> dict[str, Any]:
    start, end = (ctx.time(text, "--between") for text in ctx.args.between)
    if end <= start:
        raise UsageError(f"--between: T2 ({ctx.show(end)}) must be after T1 ({ctx.show(start)})")
    duration = _duration(ctx.args.duration, "--duration")
    step = _duration(ctx.args.step or ctx.settings.query.step, "--step")
    if ctx.args.top < 1:
        raise UsageError(f"--top must be at least 1, got {ctx.args.top}")
    radius = _radius(ctx)
    x, y = _point(ctx)
    try:
        ranking = questions.best_times(
            ctx.model, x, y, start, end, duration, step, radius, ctx.args.least
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    ranked = ranking.ranked(ctx.args.top)
    best = [
        {
            "start": ctx.iso(s),
            "end": ctx.iso(s + duration),
            "start_unix": s,
            **ranking.count(s).as_dict(),
        }
        for s, _ in ranked
    ]
    left_out = int(ranking.starts.size - np.count_nonzero(ranking.eligible))
    result = {
        "x_m": x,
        "y_m": y,
        "region": "square",
        "radius_m": radius,
        "duration_s": duration,
        "step_s": step,
        "least": bool(ctx.args.least),
        "between": [ctx.iso(start), ctx.iso(end)],
        "candidates": int(ranking.starts.size),
        "coverage_known": ranking.coverage_known,
        "unobserved_candidates": left_out,
        "best": best,
        "version": ctx.held.version,
    }
    if not ctx.json:
        which = "fewest" if ctx.args.least else "most"
        print(
            f"a {format_duration(duration)} service at ({x:g}, {y:g}) "
            f"({2 * radius:g} m square) meets the {which} people starting at:"
        )
        for rank, (s, e) in enumerate(ranked, start=1):
            print(
                f"  {rank}. {ctx.show(s)} → {ctx.show(s + duration)[-5:]}  "
                f"expected {_count(e)} detections ({_uncertainty(ranking.count(s))})"
            )
        if not ranked:
            print("  none: every start in the window overlaps hours the model never observed")
        print(
            f"({ranking.starts.size} starts every {format_duration(step)} between "
            f"{ctx.show(start)} and {ctx.show(end)} {ctx.zone_name}; "
            f"model version {ctx.held.version})"
        )
        if not ranking.coverage_known:
            print(_coverage_warning(None))
        elif left_out:
            print(
                f"left out {left_out} of {ranking.starts.size} starts: their service would "
                f"overlap hours the model never observed (no data, not no people)"
            )
    return result


def _count(value: float) -> str:
    """1 decimal from 10 on, 3 significant digits below (0.412), then "< 0.01"."""
    if abs(value) >= 10:
        return f"{value:.1f}"
    return f"{value:.3g}" if abs(value) >= 0.01 else "< 0.01"


def _duration(text: str, what: str) -> float:
    if str(text).strip().startswith("-"):
        raise UsageError(f"{what}: a duration cannot be negative, got {text!r}")
    try:
        return parse_duration(text)
    except ValueError as exc:
        raise UsageError(f"{what}: {exc}") from None


COMMANDS: dict[
    str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[Context], dict[str, Any]], str]
] = {
    "info": (
        _add_info,
        run_info,
        "the model: version, training span, periods, clusters, size, fit metrics",
    ),
    "at": (_add_at, run_at, "expected people detections near (X, Y) between two times"),
    "map": (
        _add_map,
        run_map,
        "predicted presence over the area at one time: terminal heat map, CSV or PNG",
    ),
    "best-time": (
        _add_best_time,
        run_best_time,
        "when a service of given duration at (X, Y) meets the most (or fewest) people",
    ),
}


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


OPS_COMMANDS = {
    **status.COMMANDS,
    "costmap": (
        nav2_live.add_arguments,
        nav2_live.run,
        "publish the nav2 mask live as a ROS 2 nav_msgs/OccupancyGrid on rmw_zenoh keys",
    ),
}


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if getattr(args, "ops", False):  # status, fleet: the bus, not a model
            if getattr(args, "snapshot", None) is not None and not getattr(
                args, "snapshot_ok", False
            ):
                raise UsageError(f"{args.command} reads the bus: --snapshot does not apply")
            return args.run(args)
        ctx = Context(args)
        result = args.run(ctx)
        if ctx.json:
            print(json.dumps(_jsonable(result), ensure_ascii=False))
        return 0
    except UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
