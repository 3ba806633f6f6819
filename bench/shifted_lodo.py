"""The `lodo` rotations with each test day's times moved by D: a timetable change.

    python bench/shifted_lodo.py --shift 1h --shift=-1h [--tz Europe/London] DAY.txt...

Each rotation is `whyte-trainer evaluate --protocol lodo`'s (the same
training days, the test day moved on by whole weeks when it comes first),
then the test day's detections and watch are moved by each `--shift`: the
crowd and the robot's rounds an hour later or earlier than the training
saw. Prints the protocol summary per shift (`trained` is the scoring that
matters: bins the training watched) and, per rotation, how many grids put
whyte above both baselines and below Mean. Give the Lincoln days clipped to
x −8…12, y −3…17 m (docs/evaluation.md).
"""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from whyte.core.timeparse import parse_duration
from whyte.formats.files import read_detections
from whyte.trainer.evaluate import EvalOptions, evaluate, sample_of
from whyte.trainer.evaluation.protocols import rotations, shifted, summarise
from whyte.trainer.evaluation.report import format_summary


def _progress(prefix: str, message: str) -> None:
    print(f"{prefix}: {message}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("days", nargs="+", help="one detection file per day")
    parser.add_argument("--shift", action="append", required=True, help="e.g. 1h, -1h")
    parser.add_argument("--tz", default="Europe/London")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    options = EvalOptions(tz=args.tz, seed=args.seed)
    days = [read_detections(p) for p in args.days]
    plan = rotations(days, "lodo", options.tz)
    for text in args.shift:
        shift_s = parse_duration(text.lstrip("+-")) * (-1.0 if text.startswith("-") else 1.0)
        results = []
        for rot in plan:
            train = sample_of(rot.train, options, "--days")
            test = sample_of([shifted(rot.test, shift_s)], options, "--days")
            say = partial(_progress, f"{text} {rot.label}")
            results.append((rot.label, evaluate(train, test, options, say)))
        summary = summarise("lodo", results)
        print(f"== test days moved by {text} ==")
        print(format_summary(summary), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
