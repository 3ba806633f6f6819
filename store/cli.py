"""`whyte-store`: inspect, check and export the daily shards; run the store service.

    whyte-store ls --config whyte.toml [--json]
    whyte-store verify --data-dir data --site lincoln [--json]
    whyte-store export 2026-03-04 --config whyte.toml [--format txt|csv] [--expand 0.5]
    whyte-store import 2017-05-25.txt --config whyte.toml
    whyte-store repair --config whyte.toml [--day 2026-03-04] [--json]
    whyte-store serve --config whyte.toml

Exit codes: 0 fine, 1 damage: `verify` found corruption or a torn tail, `ls`
or `verify` found a damaged shard or a quarantined one not yet repaired; 2 bad
input (configuration, missing data directory, bad or unknown day, a store
holds the directory), 130 interrupted.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from whyte.core import helptext
from whyte.core.errors import DataError
from whyte.core.local_days import LocalDays
from whyte.core.settings import ConfigError, Settings, add_set_argument, load, parse_overrides
from whyte.formats.day import DayData
from whyte.formats.day_list import DayInfo
from whyte.ros import bags
from whyte.store.errors import StoreError
from whyte.store.quarantine import QuarantinedShard
from whyte.store.reader import ShardReader
from whyte.store.repair import repair
from whyte.store.shard_file import parse_day


def log(message: str) -> None:
    print(f"whyte-store: {message}", file=sys.stderr, flush=True)


def resolve(args: argparse.Namespace) -> Settings:
    """Settings from --config, the environment, --set, then --data-dir/--site."""
    overrides: dict[str, Any] = parse_overrides(getattr(args, "set", None))
    if getattr(args, "data_dir", None):
        overrides["store.data_dir"] = args.data_dir
    if getattr(args, "site", None):
        overrides["site.id"] = args.site
    return load(args.config, overrides=overrides)


def data_dir(settings: Settings) -> Path:
    """`store.data_dir`, which must exist."""
    directory = Path(settings.store.data_dir)
    if not directory.is_dir():
        raise StoreError(f"data directory {directory} does not exist")
    return directory


def reader(settings: Settings) -> ShardReader:
    return ShardReader(data_dir(settings), settings.site.id, settings.site.zone.key)


# -- ls ----------------------------------------------------------------------------------


def cmd_ls(args: argparse.Namespace, out: TextIO) -> int:
    view = reader(resolve(args))
    days, damage = view.survey()
    quarantined = view.quarantined()
    if args.json:
        json.dump([asdict(d) for d in days], out, indent=1)
        out.write("\n")
    elif not days:
        out.write("no shards\n")
    else:
        _ls_table(days, out)
    return _report_damage(damage, quarantined)


def _report_damage(damage: dict[str, list[str]], quarantined: list[QuarantinedShard]) -> int:
    """One stderr line per damaged or quarantined shard; 1 if there is any (operator: repair)."""
    for day, findings in damage.items():
        log(f"DAMAGED {day}: {'; '.join(findings)[:400]} (the store quarantines it on start)")
    for entry in quarantined:
        log(
            f"QUARANTINED {entry.day}: {entry.path}: {'; '.join(entry.findings)[:400]} "
            "(run `whyte-store repair`)"
        )
    return 1 if damage or quarantined else 0


def _ls_table(days: list[DayInfo], out: TextIO) -> None:
    out.write(
        f"{'day':<10}  {'detections':>10}  {'robots':>6}  {'coverage h':>10}  "
        f"{'closed':<6}  {'late':>4}  {'size MB':>8}\n"
    )
    for d in days:
        out.write(
            f"{d.day:<10}  {d.detections:>10}  {len(d.robots):>6}  "
            f"{d.coverage_s / 3600:>10.2f}  {'yes' if d.closed else 'no':<6}  "
            f"{d.late_records:>4}  {d.bytes / 1e6:>8.2f}\n"
        )


# -- verify --------------------------------------------------------------------------------


def cmd_verify(args: argparse.Namespace, out: TextIO) -> int:
    view = reader(resolve(args))
    reports = view.verify()
    quarantined = view.quarantined()
    bad = [r for r in reports if not r.ok]
    if args.json:
        json.dump(
            {
                "ok": not (bad or quarantined),
                "shards": [{**asdict(r), "ok": r.ok} for r in reports],
                "quarantined": [q.as_dict() for q in quarantined],
            },
            out,
            indent=1,
        )
        out.write("\n")
        return 1 if bad or quarantined else 0
    for r in reports:
        if r.ok:
            out.write(f"{r.day}: ok, {r.records} records\n")
            continue
        out.write(f"{r.day}: BAD, {r.records} readable records\n")
        if r.torn_bytes:
            out.write(f"  torn tail: {r.torn_bytes} bytes after the last whole record\n")
        for line in [*r.bad_regions, *r.problems]:
            out.write(f"  {line}\n")
    for q in quarantined:
        out.write(f"{q.day}: QUARANTINED, {q.path} (run `whyte-store repair`)\n")
        for line in q.findings:
            out.write(f"  {line}\n")
    out.write(f"{len(reports)} shards, {len(bad)} with problems, {len(quarantined)} quarantined\n")
    return 1 if bad or quarantined else 0


# -- repair -----------------------------------------------------------------------------------


def cmd_repair(args: argparse.Namespace, out: TextIO) -> int:
    settings = resolve(args)
    site = settings.site
    reports = repair(
        Path(settings.store.data_dir), site.id, site.zone.key, time.time(), day=args.day
    )
    if args.json:
        json.dump([r.as_dict() for r in reports], out, indent=1)
        out.write("\n")
        return 0
    if not reports:
        out.write("nothing in quarantine\n")
    for r in reports:
        out.write(
            f"{r.day}: rebuilt {r.shard}: kept {r.kept_records} records "
            f"({r.kept_detections} detections) of the quarantined copy, merged "
            f"{r.live_records} of the live shard ({r.duplicates} in both, kept once); "
            f"copy kept as {r.copy}\n"
        )
        for line in r.unreadable:
            out.write(f"  could not read: {line}\n")
    return 0


# -- export ----------------------------------------------------------------------------------


def cmd_export(args: argparse.Namespace, out: TextIO) -> int:
    settings = resolve(args)
    day = parse_day(args.day)
    if args.expand is not None and not args.expand > 0:
        raise StoreError(f"--expand must be a positive diameter in metres, got {args.expand}")
    data = reader(settings).read_day(day, expand_m=args.expand)
    bounds = settings.site.bounds
    spans = watched_spans(data)
    if spans.size:  # the header must hold every detection too (readers check it)
        ends = [float(spans[0, 0]), float(spans[-1, 1]), *_extent(data.t)]
        domain = (min(ends), max(ends), *_area(data, bounds))
    else:  # nothing watched and nothing seen: the local day, as before
        local = LocalDays(data.tz or settings.site.zone.key)
        domain = (local.start(day), local.end(day), *bounds)
    if args.json:
        _export_json(data, domain, out)
    elif args.format == "csv":
        _write_coverage(out, spans)
        _export_csv(data, out)
    else:
        _export_text(data, domain, spans, out)
    return 0


def _extent(t: np.ndarray) -> list[float]:
    return [float(t.min()), float(t.max())] if t.size else []


def _area(data: DayData, bounds: Sequence[float]) -> tuple[float, float, float, float]:
    """The site's bounds, widened to hold every row (expanded discs reach past the edge:
    readers check that rows lie inside the header)."""
    columns, _ = _columns(data)
    xs, ys = [bounds[0], bounds[1], *_extent(columns[1])], [bounds[2], bounds[3]]
    ys += _extent(columns[2])
    # outward to the millimetre: the header's %g and the rows' %.5f must still nest
    return (
        math.floor(min(xs) * 1000) / 1000,
        math.ceil(max(xs) * 1000) / 1000,
        math.floor(min(ys) * 1000) / 1000,
        math.ceil(max(ys) * 1000) / 1000,
    )


def watched_spans(data: DayData) -> np.ndarray:
    """The day's watched time: the union of its coverage reports (any robot), merged.

    A day stored without coverage reports falls back on its first to last
    detection, the only watch the data shows."""
    spans = np.column_stack([data.coverage.t0, data.coverage.t1]).astype(float)
    if spans.size == 0:
        if data.t.size == 0:
            return np.empty((0, 2))
        spans = np.array([[float(data.t.min()), float(data.t.max())]])
    spans = spans[np.argsort(spans[:, 0], kind="stable")]
    merged = [list(spans[0])]
    for lo, hi in spans[1:]:
        if lo <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append([lo, hi])
    return np.array(merged)


def _write_coverage(out: TextIO, spans: np.ndarray) -> None:
    """`# coverage T0 T1` lines: readers of whyte (formats.files) take them as watched spans;
    other readers skip them as comments."""
    for lo, hi in spans:
        out.write(f"# coverage {lo:.6f} {hi:.6f}\n")


def _columns(data: DayData) -> tuple[list[np.ndarray], list[str]]:
    if data.expanded is not None:
        return list(data.expanded), ["%.6f", "%.5f", "%.5f", "%.6g"]
    return [data.t, data.x, data.y], ["%.6f", "%.5f", "%.5f"]


def _export_text(data: DayData, domain: tuple[float, ...], spans: np.ndarray, out: TextIO) -> None:
    """Lincoln-compatible text: `t0 t1` / `xmin xmax` / `ymin ymax` (first to last watched
    instant), the watched spans as `# coverage` lines, then `t x y [w]` rows."""
    t0, t1, xmin, xmax, ymin, ymax = domain
    out.write(f"{t0:.6f} {t1:.6f}\n{xmin:.10g} {xmax:.10g}\n{ymin:.10g} {ymax:.10g}\n")
    _write_coverage(out, spans)
    columns, formats = _columns(data)
    _savetxt(out, np.column_stack(columns), " ".join(formats))


def _export_csv(data: DayData, out: TextIO) -> None:
    if data.expanded is not None:
        out.write("t,x,y,w\n")
        columns, formats = _columns(data)
        _savetxt(out, np.column_stack(columns), ",".join(formats))
        return
    out.write("t,x,y,robot,confidence\n")
    for t, x, y, r, c in zip(data.t, data.x, data.y, data.robot, data.confidence, strict=True):
        conf = "" if np.isnan(c) else f"{c:.6g}"
        out.write(f"{t:.6f},{x:.5f},{y:.5f},{data.robots[r]},{conf}\n")


def _export_json(data: DayData, domain: tuple[float, ...], out: TextIO) -> None:
    doc: dict[str, Any] = {
        "day": data.day,
        "domain": list(domain),
        "robots": list(data.robots),
        "t": data.t.tolist(),
        "x": data.x.tolist(),
        "y": data.y.tolist(),
        "robot": data.robot.tolist(),
        "coverage": {
            "robot": data.coverage.robot.tolist(),
            "t0": data.coverage.t0.tolist(),
            "t1": data.coverage.t1.tolist(),
            "area": data.coverage.area.tolist(),
        },
    }
    if data.tz:
        doc["tz"] = data.tz  # the site's zone: readers' local days (evaluate --tz)
    if data.expanded is not None:
        doc["expanded"] = dict(zip("txyw", (a.tolist() for a in data.expanded), strict=True))
        doc["expand_m"] = data.expand_m
    json.dump(doc, out)
    out.write("\n")


def _savetxt(out: TextIO, table: np.ndarray, fmt: str) -> None:
    if table.size:
        buffer = io.StringIO()
        np.savetxt(buffer, table, fmt=fmt)
        out.write(buffer.getvalue())


# -- import ----------------------------------------------------------------------------------


def cmd_import(args: argparse.Namespace, out: TextIO) -> int:
    from whyte.store.engine import ShardStore
    from whyte.store.importer import import_files

    settings = resolve(args)
    site = settings.site
    with ShardStore(data_dir(settings), site.id, site.zone.key) as store:
        results = import_files(
            args.files,
            store,
            site.zone.key,
            site.bounds,
            bag=bags.options_from_args(args),
            max_future_s=settings.ingest.max_future_s,
        )
    with ShardStore(data_dir(settings), site.id, site.zone.key) as store:  # what it committed
        closed = [] if args.keep_open else store.close_days_before(time.time())
    if args.json:
        json.dump({"files": [asdict(r) for r in results], "closed_days": closed}, out)
        out.write("\n")
        return 0
    for r in results:
        out.write(
            f"{r.path}: robot {r.robot}: stored {r.stored_detections} of {r.detections} "
            f"detections ({r.stored_messages} messages new, {r.duplicate_messages} already "
            f"stored)\n"
        )
        if r.outside:
            out.write(f"  left out {r.outside} detections outside site.bounds\n")
        if r.implausible:
            out.write(
                f"  left out {r.implausible} implausible detections (time before 2000-01-01 or "
                "in the future, or place beyond 100 km)\n"
            )
    if closed:
        out.write(f"closed {len(closed)} day(s): {', '.join(closed)}\n")
    return 0


# -- serve (the bus process, store/serve.py) -------------------------------------------------


def cmd_serve(args: argparse.Namespace, out: TextIO) -> int:
    from whyte.core.bus import stop_event_on_signals
    from whyte.store.serve import run

    stop: threading.Event = stop_event_on_signals()
    return run(resolve(args), stop)


# -- entry point --------------------------------------------------------------------------------


def _common(parser: argparse.ArgumentParser, json_flag: bool = True) -> None:
    parser.add_argument("--config", help="whyte TOML config")
    parser.add_argument("--data-dir", help="data directory (default: setting store.data_dir)")
    parser.add_argument("--site", help="site id (default: setting site.id)")
    add_set_argument(parser)
    if json_flag:
        parser.add_argument("--json", action="store_true", help="machine-readable output")


def add_ls(sub: Any) -> None:
    p = sub.add_parser("ls", help="list shards: day, detections, robots, coverage, closed, size")
    _common(p)
    p.set_defaults(func=cmd_ls)


def add_verify(sub: Any) -> None:
    p = sub.add_parser("verify", help="check every record's framing and checksum (exit 1 if bad)")
    _common(p)
    p.set_defaults(func=cmd_verify)


def add_repair(sub: Any) -> None:
    p = sub.add_parser(
        "repair",
        help="rebuild quarantined days from their copies, keeping every readable record "
        "(stop the store first)",
    )
    p.add_argument("--day", help="only this local day YYYY-MM-DD (default: every copy)")
    _common(p)
    p.set_defaults(func=cmd_repair)


def add_export(sub: Any) -> None:
    p = sub.add_parser("export", help="print one day's detections (t x y rows) and watched spans")
    p.add_argument("day", help="local day YYYY-MM-DD")
    p.add_argument(
        "--format",
        choices=("txt", "csv"),
        default="txt",
        help="txt: Lincoln-compatible with the 3-line range header (default); csv",
    )
    p.add_argument(
        "--expand",
        type=float,
        metavar="M",
        default=None,
        help="neighbourhood expansion: each detection as a disc of diameter M metres "
        "(adds a weight column)",
    )
    _common(p)
    p.set_defaults(func=cmd_export)


def add_import(sub: Any) -> None:
    p = sub.add_parser(
        "import",
        help="store detection files (text, CSV, .npy, JSON export, ROS bags) into shards, "
        "exactly once",
        description="Store detection files into the daily shards, exactly once: a file's "
        "detections become messages of robot import-<digest of the data>, so importing the "
        "same data again stores nothing new. Needs the store service stopped (it holds the "
        "data directory).",
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="detection files")
    p.add_argument(
        "--keep-open",
        action="store_true",
        help="leave the days open (default: close the days that ended, as the store would)",
    )
    bags.add_bag_arguments(p)
    _common(p)
    p.set_defaults(func=cmd_import)


def add_serve(sub: Any) -> None:
    p = sub.add_parser("serve", help="persist validated messages into shards and ack them")
    _common(p, json_flag=False)
    p.set_defaults(func=cmd_serve)


SUBCOMMANDS: tuple[Callable[[Any], None], ...] = (
    add_ls,
    add_verify,
    add_repair,
    add_export,
    add_import,
    add_serve,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="whyte-store", description=helptext.summary(__doc__))
    sub = parser.add_subparsers(dest="command", required=True)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None, out: TextIO | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = sys.stdout if out is None else out
    try:
        return args.func(args, out)
    except (ConfigError, DataError) as exc:
        log(f"error: {exc}")
        return 2
    except ValueError as exc:  # e.g. a bad site name
        log(f"error: {exc}")
        return 2
    except BrokenPipeError:  # `whyte-store export DAY | head`
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes at exit
        return 0
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
