"""``whyte-trainer fit``: a snapshot from detection files, without the bus or the store.

    whyte-trainer fit 2017-05-25.txt --out lincoln.snap --site lincoln --tz Europe/London

Files are read by ``whyte.formats.files.read_detections`` (text, CSV, .npy,
a store JSON export). What was watched: the coverage a file declares
(``# coverage`` lines, a JSON export's reports), else its range header, else
each local day's first to last detection. The area is the union of the files'
headers and the detections' extent (widened by the disc's radius). The model
options are the ``[model]`` settings of ``--config``; the site, area, zone
and the week of observed hours go into the snapshot.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from whyte.core.settings import ConfigError, Settings, add_set_argument, load_for
from whyte.formats.files import TextData, TextDataError, read_detections, watched_spans
from whyte.ros import bags
from whyte.trainer.domain import default_watch, detections_box


def add_fit_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE", help="detection files (any reader)")
    parser.add_argument("--out", required=True, metavar="FILE", help="snapshot file to write")
    parser.add_argument("--config", help="whyte TOML config ([model], site.* defaults)")
    add_set_argument(parser)
    parser.add_argument("--site", help="site recorded in the snapshot (default: site.id)")
    parser.add_argument("--area", help="area recorded in the snapshot (default: trainer.area)")
    parser.add_argument("--tz", metavar="ZONE", help="IANA zone of the site (default: site.tz)")
    parser.add_argument(
        "--closed",
        metavar="HH:MM-HH:MM",
        help="closed hours, local: observed and empty (default: site.closed)",
    )
    parser.add_argument("--version", type=int, default=1, help="model version (default: 1)")
    parser.add_argument(
        "--weighted", action="store_true", help="the 4th column is a weight (an aggregated count)"
    )
    bags.add_bag_arguments(parser)


def run_fit(args: argparse.Namespace) -> int:

    settings = load_for(args, _flag_overrides(args))
    site, area, tz = settings.site.id, settings.trainer.area, settings.site.zone.key
    if args.version < 0:
        raise ConfigError(f"--version must be >= 0, got {args.version}")
    bag = bags.options_from_args(args)
    files = read_files(args.files, args.weighted, bag)
    data = fit_files(files, settings, args.version)
    try:
        Path(args.out).write_bytes(data)
    except OSError as exc:
        raise ConfigError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    print(json.dumps({"out": args.out, "bytes": len(data), "site": site, "area": area, "tz": tz}))
    return 0


def _flag_overrides(args: argparse.Namespace) -> dict[str, str]:
    """--site, --area, --tz and --closed as the settings they stand for (checked by their rules)."""
    flags = {"site.id": args.site, "trainer.area": args.area, "site.tz": args.tz}
    overrides = {name: value for name, value in flags.items() if value}
    if args.closed is not None:  # "" = no closed hours
        overrides["site.closed"] = args.closed
    return overrides


def read_files(paths: list[str], weighted: bool, bag: Any) -> list[TextData]:
    """Read detection files, saying on stderr how many implausible detections each left out."""
    files = [read_detections(path, weighted, bag) for path in paths]
    for data in files:
        if data.left_out:
            print(
                f"{data.name}: left out {data.left_out} implausible detections "
                "(time before 2000-01-01 or in the future, or place beyond 100 km)",
                file=sys.stderr,
                flush=True,
            )
    return files


def fit_files(files: list[TextData], settings: Settings, version: int) -> bytes:
    """The snapshot of a model fitted on `files` (see the module docstring)."""
    from whyte.query import snapshot
    from whyte.trainer.domain import Domain
    from whyte.trainer.fit import fit
    from whyte.trainer.jobs import coverage_metadata
    from whyte.trainer.settings import fit_options

    options = fit_options(settings.model)
    tz, closed = settings.site.zone.key, settings.site.closed
    t = np.concatenate([f.t for f in files])
    if t.size == 0:
        raise TextDataError("the files hold no detections")
    x, y, w = (np.concatenate([getattr(f, c) for f in files]) for c in ("x", "y", "w"))
    spans = np.concatenate([_watched(f, tz) for f in files])
    bounds = _bounds(files, 0.5 * options.disc_diameter_m)
    try:
        domain = Domain.from_coverage(spans, bounds, closed or None, tz)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None

    def progress(line: str) -> None:
        print(f"fit: {line}", file=sys.stderr, flush=True)

    model = fit(t, x, y, weights=w, domain=domain, options=options, progress=progress)
    meta = coverage_metadata(t, spans, tz, closed, settings.site.id, settings.trainer.area)
    return snapshot.dumps(model, version, bounds=list(bounds), **meta)


def _watched(data: TextData, tz: str) -> np.ndarray:
    """The file's coverage or range header; else the default of `whyte.fit`, so that both
    fit the same model to the same file."""
    if (data.coverage is None or not data.coverage.size) and data.span is None:
        return default_watch(data.t, tz)
    return watched_spans(data, tz)


def _bounds(files: list[TextData], pad: float) -> tuple[float, float, float, float]:
    boxes = [f.bounds for f in files if f.bounds is not None]
    boxes += [detections_box(f.x, f.y, pad) for f in files if len(f)]
    return (
        float(min(b[0] for b in boxes)),
        float(max(b[1] for b in boxes)),
        float(min(b[2] for b in boxes)),
        float(max(b[3] for b in boxes)),
    )
