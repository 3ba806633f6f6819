"""Evaluation of whyte against the per-cell baselines: the paper's Fig. 3 and Table I.

The public face of `whyte.trainer.evaluation` (one module per job, see its
docstring): ``sample_of`` turns parsed files into a sample with its domain,
``evaluate`` fits every method on the training sample only and scores it on
the test sample's space-time grids, ``rotations`` runs a protocol over days,
``format_report`` renders a result for people. The result is the JSON
object that ``whyte-trainer evaluate --json`` prints (docs/evaluation.md).

Scoring: for each grid (cell_m x bin) the test detections (expanded like the
training data) are counted per box; RMSD = sqrt(mean over the scored boxes
of (M - H)^2), i.e. eq. 6 divided by the number of boxes, so that grids of
different sizes are comparable; the ratio 1 - RMSD/RMSD_Mean (eq. 9) is the
same for the sum and the mean form.
"""

from __future__ import annotations

from whyte.trainer.evaluation.options import (
    DEFAULT_BINS_MIN,
    DEFAULT_CELLS_M,
    METHODS,
    SCORINGS,
    EvalOptions,
    EvaluationError,
    check_options,
    parse_bins,
    parse_cells,
)
from whyte.trainer.evaluation.report import format_report
from whyte.trainer.evaluation.samples import Sample, check_samples, sample_of
from whyte.trainer.evaluation.scoring import evaluate

__all__ = [
    "DEFAULT_BINS_MIN",
    "DEFAULT_CELLS_M",
    "METHODS",
    "SCORINGS",
    "EvalOptions",
    "EvaluationError",
    "Sample",
    "check_options",
    "check_samples",
    "evaluate",
    "format_report",
    "parse_bins",
    "parse_cells",
    "sample_of",
]
