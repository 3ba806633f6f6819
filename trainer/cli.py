"""``whyte-trainer``: the trainer's command line, one function per subcommand.

Subcommands register themselves in ``SUBCOMMANDS`` (name -> (add_arguments,
run)); ``run(args) -> int`` does the work. User errors print one line on
stderr and exit with code 2, never a traceback. The runners import the
fitting code themselves, so that ``--help`` does not load scikit-learn.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

from whyte.core.settings import ConfigError, add_set_argument
from whyte.core.timeparse import parse_duration
from whyte.formats.files import TextDataError
from whyte.ros import bags
from whyte.trainer import offline

USAGE_ERROR = 2

AddArguments = Callable[[argparse.ArgumentParser], None]
Run = Callable[[argparse.Namespace], int]


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line and exit code 2 (no usage dump)."""

    def error(self, message: str):
        self.exit(USAGE_ERROR, f"{self.prog}: error: {message}\n")


def _clusters(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a positive integer or 'auto', got {text!r}"
        ) from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'auto', got {text!r}")
    return value


def _signed_duration(text: str) -> float:
    """'1h', '-90m', '+1h', '0' -> seconds."""
    sign = -1.0 if text.strip().startswith("-") else 1.0
    if text.strip().lstrip("+-") == "0":
        return 0.0
    try:
        return sign * parse_duration(text.strip().lstrip("+-"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _bounds(text: str) -> tuple[float, float, float, float]:
    try:
        x0, x1, y0, y1 = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected XMIN,XMAX,YMIN,YMAX in metres, got {text!r}"
        ) from None
    if not (x0 < x1 and y0 < y1) or not all(map(math.isfinite, (x0, x1, y0, y1))):
        raise argparse.ArgumentTypeError(f"expected XMIN < XMAX and YMIN < YMAX, got {text!r}")
    return x0, x1, y0, y1


def _periods(text: str) -> tuple[float, ...]:
    parts = [part for part in text.split(",") if part.strip()]
    if not parts:
        raise argparse.ArgumentTypeError("expected periods such as 24h,12h")
    try:
        return tuple(parse_duration(part) for part in parts)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# -- evaluate -----------------------------------------------------------------------
def add_evaluate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--train",
        nargs="+",
        metavar="FILE",
        help="training files: text (t x y [...] per line, optional range header), CSV, "
        ".npy, a whyte-store JSON export or a ROS bag (needs whyte[ros])",
    )
    parser.add_argument(
        "--test",
        nargs="+",
        metavar="FILE",
        help="test files, later than the training files",
    )
    parser.add_argument(
        "--protocol",
        choices=("lodo", "forward"),
        default=None,
        help="instead of --train/--test: rotations over --days files (one day each): "
        "lodo = each day held out in turn (moved on by whole weeks if it precedes the "
        "training), forward = train on the days before, test on the next; "
        "prints each rotation and the median and worst ratio across them",
    )
    parser.add_argument(
        "--days", nargs="+", metavar="FILE", help="the day files of --protocol (one day each)"
    )
    parser.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="also write result.json, whyte.snap, bins.csv and (with the plot extra) "
        "ratios.png and series.png into DIR (a subfolder per rotation)",
    )
    parser.add_argument(
        "--no-select",
        dest="select",
        action="store_false",
        help="whyte without its structure selection (fixed clusters, period search)",
    )
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object on stdout instead of tables"
    )
    parser.add_argument(
        "--cells",
        default="0.1,0.2,0.5,1.0",
        metavar="M,...",
        help="grid cell sizes in metres (default: %(default)s)",
    )
    parser.add_argument(
        "--bins",
        default="10,20,30,60",
        metavar="MIN,...",
        help="grid time bins in minutes (default: %(default)s)",
    )
    parser.add_argument(
        "--weighted", action="store_true", help="the 4th column is a weight (an aggregated count)"
    )
    parser.add_argument(
        "--closed",
        default=None,
        metavar="HH:MM-HH:MM",
        help="closed hours (local, --tz): observed and empty, e.g. 19:00-07:00",
    )
    parser.add_argument(
        "--tz",
        default=None,
        metavar="ZONE",
        help="IANA time zone of days and closed hours, and the wall clock every method keeps "
        "(default: the zone the files record, "
        "as a whyte-store JSON export does, else --config's site.tz, else UTC)",
    )
    parser.add_argument("--config", help="whyte TOML config (its site.tz is the default --tz)")
    add_set_argument(parser)
    parser.add_argument(
        "--shift",
        type=_signed_duration,
        default=0.0,
        metavar="D",
        help="--protocol lodo: move the test day's times by D (e.g. 1h, -1h), as after a "
        "timetable change (default: 0)",
    )
    parser.add_argument(
        "--clip",
        type=_bounds,
        default=None,
        metavar="XMIN,XMAX,YMIN,YMAX",
        help="keep the detections inside this rectangle (m), which becomes the area: days "
        "seen by different fields of view compared on their common extent",
    )
    parser.add_argument(
        "--disc",
        type=float,
        default=0.5,
        metavar="M",
        help="disc diameter each detection stands for; 0 = off (default: %(default)s)",
    )
    parser.add_argument(
        "--clusters",
        type=_clusters,
        default=None,
        metavar="N|auto",
        help="whyte's number of clusters, or 'auto' to choose it on held-out "
        "training days (default: the model's default, 3)",
    )
    parser.add_argument(
        "--periods",
        type=_periods,
        default=None,
        metavar="T,...",
        help="whyte's periods, fixed (no search), e.g. 24h,12h or 1d,7d",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of whyte's fit and its structure selection (default: %(default)s)",
    )
    bags.add_bag_arguments(parser)


def run_evaluate(args: argparse.Namespace) -> int:
    from whyte.trainer.evaluate import (
        EvalOptions,
        check_options,
        check_samples,
        format_report,
        parse_bins,
        parse_cells,
        sample_of,
    )
    from whyte.trainer.evaluation.protocols import run_protocol
    from whyte.trainer.evaluation.report import format_summary

    def progress(message: str) -> None:
        print(f"evaluate: {message}", file=sys.stderr, flush=True)

    _check_inputs(args)
    bag = bags.options_from_args(args)
    files = {
        flag: [_read(p, args, bag) for p in getattr(args, flag) or ()]
        for flag in ("train", "test", "days")
    }
    options = EvalOptions(
        cells_m=parse_cells(args.cells),
        bins_min=parse_bins(args.bins),
        tz=_evaluation_zone(args, [f for group in files.values() for f in group]),
        closed=args.closed,
        disc_m=args.disc,
        clusters=args.clusters,
        seed=args.seed,
        periods_s=args.periods,
        select=args.select,
        shift_s=args.shift,
    )
    check_options(options)
    out = Path(args.out) if args.out else None
    if args.protocol is not None:

        def one(rotation, prefix: str) -> dict:
            train = sample_of(rotation.train, options, "--days")
            test = sample_of([rotation.test], options, "--days")
            return _evaluate_once(
                train, test, options, lambda m: progress(prefix + m), out, rotation
            )

        progress(f"zone {options.tz}")
        result = run_protocol(files["days"], args.protocol, options, one, progress)
        if out is not None:
            (out / "summary.json").write_text(json.dumps(result["summary"]) + "\n", "utf-8")
        if args.json:
            print(json.dumps(result, sort_keys=False))
        else:
            for rot in result["rotations"]:
                print(f"== test {rot['test']} (train on the other days) ==")
                print(format_report(rot["result"]))
            print(format_summary(result["summary"]), end="")
        return 0
    train = sample_of(files["train"], options, "--train")
    test = sample_of(files["test"], options, "--test")
    check_samples(train, test)
    progress(f"{len(train)} training and {len(test)} test detections, zone {options.tz}")
    result = _evaluate_once(train, test, options, progress, out, None)
    if args.json:
        print(json.dumps(result, sort_keys=False))
    else:
        print(format_report(result), end="")
    return 0


def _check_inputs(args: argparse.Namespace) -> None:
    from whyte.trainer.evaluate import EvaluationError

    if args.protocol is not None:
        if args.train or args.test or not args.days:
            raise EvaluationError("--protocol takes --days FILE... instead of --train/--test")
        return
    if not args.train or not args.test or args.days:
        raise EvaluationError("give --train FILE... and --test FILE... (or --protocol and --days)")
    if args.shift:
        raise EvaluationError("--shift moves the test days of --protocol lodo")


def _read(path: str, args: argparse.Namespace, bag):
    (data,) = offline.read_files([path], args.weighted, bag)  # says what it left out
    return data if args.clip is None else data.clipped(args.clip)


def _evaluation_zone(args: argparse.Namespace, files: list) -> str:
    """--tz, else the one zone the files record, else --config's site.tz (UTC by default)."""
    from whyte.core.settings import load_for
    from whyte.trainer.evaluate import EvaluationError

    if args.tz:
        return args.tz
    recorded = {f.tz for f in files if f.tz}
    if len(recorded) > 1:
        raise EvaluationError(f"the files record different zones {sorted(recorded)}: give --tz")
    if recorded:
        return recorded.pop()
    return load_for(args).site.zone.key


def _evaluate_once(train, test, options, progress, out: Path | None, rotation) -> dict:
    """One evaluation; with --out, its files (in a folder per rotation)."""
    from whyte.trainer.evaluate import evaluate
    from whyte.trainer.evaluation.output import write_outputs

    keep: dict = {}
    result = evaluate(train, test, options, progress, keep=keep)
    if out is not None:
        folder = out if rotation is None else out / rotation.label.split(" ")[0]
        for line in write_outputs(folder, result, keep):
            progress(f"wrote {line}")
    return result


# -- serve, run-once ----------------------------------------------------------------
def add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="whyte TOML config (see deploy/whyte.toml)")
    add_set_argument(parser)


def add_run_once_arguments(parser: argparse.ArgumentParser) -> None:
    add_serve_arguments(parser)
    parser.add_argument(
        "--publish",
        action="store_true",
        help="publish the new snapshot on the bus (and archive it) if it "
        "qualifies under trainer.publish_if",
    )
    parser.add_argument("--out", help="also write the snapshot to this file")


def run_serve(args: argparse.Namespace) -> int:
    from whyte.trainer import serve

    return serve.run_serve(args)


def run_once(args: argparse.Namespace) -> int:
    from whyte.trainer import serve

    return serve.run_once(args)


def _user_errors() -> tuple[type[Exception], ...]:
    """The errors that are the user's, not bugs (imported only once a runner has failed)."""
    from whyte.trainer.day_source import SourceError
    from whyte.trainer.evaluate import EvaluationError

    return (TextDataError, EvaluationError, ConfigError, SourceError)


SUBCOMMANDS: dict[str, tuple[str, AddArguments, Run]] = {
    "evaluate": (
        "fit every method on training files and score it on test files (Fig. 3, Table I)",
        add_evaluate_arguments,
        run_evaluate,
    ),
    "fit": (
        "fit a snapshot from detection files (text, CSV, .npy, JSON export, ROS bags), no bus",
        offline.add_fit_arguments,
        offline.run_fit,
    ),
    "serve": (
        "retrain when the store closes a day (and/or overnight) and publish snapshots",
        add_serve_arguments,
        run_serve,
    ),
    "run-once": (
        "retrain now from the closed days, with progress; optionally publish",
        add_run_once_arguments,
        run_once,
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="whyte-trainer", description="Fit and evaluate whyte models.")
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_Parser
    )
    for name, (help_text, add_arguments, run) in SUBCOMMANDS.items():
        child = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(child)
        child.set_defaults(run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # --help, or a usage error already printed
        return int(exit_.code or 0)
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print(f"whyte-trainer {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if not isinstance(exc, _user_errors()):
            raise
        print(f"whyte-trainer {args.command}: error: {exc}", file=sys.stderr)
        return USAGE_ERROR


if __name__ == "__main__":
    sys.exit(main())
