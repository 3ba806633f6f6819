"""``evaluate --out DIR``: what a person can look at after an evaluation.

Writes ``result.json`` (what ``--json`` prints), ``whyte.snap`` (the fitted
snapshot, readable by ``whyte-query --snapshot``), ``bins.csv`` (per grid
and test time bin: observed and predicted counts summed over the area, and
the share of the bin scored as `watched` and as `trained`) and, with the `plot`
extra installed (matplotlib), ``ratios.png`` (the paper's Fig. 3: ratio per
grid and method, one panel per scoring) and ``series.png`` (predicted vs
observed counts per time bin on the coarsest grid).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from whyte.trainer.evaluation.options import METHODS, SCORINGS, EvaluationError

CSV_FIELDS = ("cell_m", "bin_min", "t0", "t1", "watched", "trained", "observed", *METHODS)


def write_outputs(out: Path, result: dict, keep: dict) -> list[str]:
    """Write the files into `out` (created); returns one line per file, or a skip note."""
    from whyte.query.model import WhyteModel
    from whyte.query.snapshot import dumps

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EvaluationError(f"--out: cannot create {out}: {exc.strerror}") from None
    (out / "result.json").write_text(json.dumps(result) + "\n", encoding="utf-8")
    written = [f"{out / 'result.json'}"]
    if keep.get("model") is not None and isinstance(keep["model"], WhyteModel):
        (out / "whyte.snap").write_bytes(dumps(keep["model"], 0))
        written.append(f"{out / 'whyte.snap'}")
    with (out / "bins.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(keep.get("series", []))
    written.append(f"{out / 'bins.csv'}")
    written.extend(_plots(out, result, keep.get("series", [])))
    return written


def _plots(out: Path, result: dict, series: list[dict]) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return ["plots skipped: matplotlib is not installed (pip install 'whyte[plot]')"]
    fig, axes = plt.subplots(1, len(SCORINGS), figsize=(5 * len(SCORINGS), 4), sharey=True)
    for ax, scoring in zip(axes, SCORINGS, strict=True):
        grids = [g for g in result["grids"] if g["scoring"] == scoring]
        labels = [f"{g['cell_m']:g}m\n{g['bin_min']:g}min" for g in grids]
        for method in METHODS:
            ax.plot(labels, [g["ratio"][method] for g in grids], marker="o", label=method)
        ax.set_title(f"scoring '{scoring}'")
        ax.axhline(0.0, color="grey", linewidth=0.8)
        ax.tick_params(axis="x", labelsize=6)
    axes[0].set_ylabel("1 - RMSD / RMSD_Mean")
    axes[-1].legend()
    fig.tight_layout()
    fig.savefig(out / "ratios.png", dpi=120)
    plt.close(fig)
    written = [f"{out / 'ratios.png'}"]
    if series:
        cell = max(r["cell_m"] for r in series)
        bin_min = max(r["bin_min"] for r in series if r["cell_m"] == cell)
        rows = [r for r in series if r["cell_m"] == cell and r["bin_min"] == bin_min]
        fig, ax = plt.subplots(figsize=(10, 4))
        x = range(len(rows))
        ax.bar(x, [r["observed"] for r in rows], color="lightgrey", label="observed")
        for method in METHODS:
            ax.plot(x, [r[method] for r in rows], marker=".", label=method)
        ax.set_xlabel(f"test time bin ({bin_min:g} min; grey bars: observed)")
        ax.set_ylabel("detections in the area")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "series.png", dpi=120)
        plt.close(fig)
        written.append(f"{out / 'series.png'}")
    return written
