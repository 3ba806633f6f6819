"""The text report of an evaluation: Fig. 3 as numbers, Table I, fit times, what was found."""

from __future__ import annotations

from whyte.trainer.evaluation.options import HEADLINE_ORDER, METHODS, TABLE_CELLS_M
from whyte.trainer.evaluation.scoring import WORST

HEADLINE = {
    "trained": "headline: watched bins at times of day the training watched",
    "watched": "the bins the test robot watched",
    "domain": "the paper's protocol: every bin of the test days",
}


def format_report(result: dict) -> str:
    """The human-readable tables (Fig. 3 as numbers, Table I, fit times, what was found)."""
    lines = []
    for scoring in HEADLINE_ORDER:
        lines.append(
            f"RMSD per box and ratio = 1 - RMSD/RMSD_Mean, scoring '{scoring}' "
            f"({HEADLINE[scoring]})"
        )
        lines.append(
            f"{'cell':>6} {'bin':>7}  " + "  ".join(f"{m:>17}" for m in METHODS) + "  whyte best"
        )
        wins = total = 0
        for g in (g for g in result["grids"] if g["scoring"] == scoring):
            cells = []
            for m in METHODS:
                ratio = "" if m == "mean" else f" ({g['ratio'][m]:+.3f})"
                cells.append(f"{g['rmsd'][m]:.5f}{ratio}".rjust(17))
            best = g["ratio"]["whyte"] > max(g["ratio"]["hist"], g["ratio"]["fremen"])
            wins += best
            total += 1
            lines.append(
                f"{g['cell_m']:>5g}m {g['bin_min']:>4g}min  "
                + "  ".join(cells)
                + ("  yes" if best else "  no")
            )
        lines.append(f"whyte's ratio above Hist's and FreMEn's in {wins} of {total} grids")
        lines.extend(_error_lines([g for g in result["grids"] if g["scoring"] == scoring]))
        lines.append("")
    methods = result["methods"]
    lines.append("Model size (Table I; baselines: float64 parameters in every cell of the area)")
    hist_h = methods["hist"]["params"].get("h_for_size")
    fremen_f = methods["fremen"]["params"].get("f_for_size")
    names = {
        "whyte": "whyte",
        "mean": "mean",
        "hist": f"hist h={hist_h}",
        "fremen": f"fremen f={fremen_f}",
    }
    lines.append(f"{'cell':>6}  " + "  ".join(f"{names[m]:>12}" for m in METHODS))
    for cell in TABLE_CELLS_M:
        key = f"{cell:g}"
        row = [_size(methods[m]["model_bytes"][key]).rjust(12) for m in METHODS]
        lines.append(f"{cell:>5g}m  " + "  ".join(row))
    lines.append("")
    lines.append(
        "Fit time: "
        + ", ".join(f"{m} {methods[m]['fit_s']:.2f} s" for m in METHODS)
        + " (baselines: every grid, parameter search included)"
    )
    whyte = methods["whyte"]["params"]
    lines.append(
        f"whyte: {whyte.get('clusters')} clusters, periods "
        f"{', '.join(f'{p:g} h' for p in whyte.get('periods_h', [])) or 'none'}"
    )
    chosen = whyte.get("selection")
    if chosen:
        lines.append(selection_line(chosen))
    lines.append(_choices_line(methods["hist"]["params"], "hist", "h"))
    lines.append(_choices_line(methods["fremen"]["params"], "fremen", "f"))
    top = _fremen_periods_line(methods["fremen"]["params"])
    if top:
        lines.append(top)
    return "\n".join(lines) + "\n"


def _error_lines(grids: list[dict]) -> list[str]:
    """Where the error is (share held by the worst cells and time bins, on the coarsest
    grid) and how sure the ratio is (its day-level bootstrap interval, if several days)."""
    if not grids:
        return []
    g = max(grids, key=lambda r: (r["cell_m"], r["bin_min"]))
    shares = g.get("worst_share")
    lines = []
    if shares:
        lines.append(
            f"share of the squared error in the {WORST} worst cells / time bins at "
            f"{g['cell_m']:g} m x {g['bin_min']:g} min: "
            + ", ".join(f"{m} {shares[m]['cells']:.0%} / {shares[m]['bins']:.0%}" for m in METHODS)
        )
    interval = g.get("ratio_interval")
    if interval:
        lines.append(
            "90 % day-level bootstrap interval of the ratio there: "
            + ", ".join(
                f"{m} {interval[m][0]:+.3f}..{interval[m][1]:+.3f}" for m in METHODS if m != "mean"
            )
        )
    return lines


def _choices_line(params: dict, name: str, key: str) -> str:
    chosen = ", ".join(f"{c['cell_m']:g}m/{c['bin_min']:g}min:{c[key]}" for c in params["by_grid"])
    return f"{name}: {key} chosen by {_validation(params)}: {chosen}"


def _validation(params: dict) -> str:
    """'forward validation (1 fold, held out 2017-05-26; not validated: 1 fold)', or the note."""
    record = params.get("validation", {})
    if not record.get("folds"):
        return record.get("note", params["selection"])
    text = f"{params['selection']} validation ({record['folds']} fold(s), held out "
    text += ", ".join(record["test_days"])
    if record.get("not_validated"):
        text += "; not validated: " + ", ".join(record["not_validated"])
    return text + ")"


def _fremen_periods_line(params: dict) -> str:
    shares: dict[str, float] = {}
    for c in params["by_grid"]:
        for p, share in c.get("strongest_periods_h", {}).items():
            shares[p] = shares.get(p, 0.0) + share / len(params["by_grid"])
    if not shares:
        return ""
    top = sorted(shares.items(), key=lambda kv: -kv[1])[:3]
    return "fremen: strongest per-cell period (share of detections): " + ", ".join(
        f"{p} h {s:.0%}" for p, s in top
    )


def _size(n: int) -> str:
    if n < 1024:
        return f"{n} B"
    if n < 1024**2:
        return f"{n / 1024:.1f} KiB"
    return f"{n / 1024**2:.1f} MiB"


def selection_line(record: dict) -> str:
    """One line on whyte's structure selection (what won, on which days, why)."""
    if not record.get("folds"):
        return f"whyte selection: {record.get('note', 'not run')}"
    text = (
        f"whyte selection: {record['chosen']} on {record['folds']} held-out day(s) "
        f"{', '.join(record.get('test_days', []))}, {len(record.get('tried', []))} tried: "
        f"{record['why']}"
    )
    if record.get("not_validated"):
        text += "; not validated: " + "; ".join(record["not_validated"])
    return text


def format_summary(summary: dict) -> str:
    """The protocol's summary: per scoring and grid, median and worst ratio of each method."""
    lines = [
        f"Summary over {summary['rotations']} rotations ({summary['protocol']}): "
        "ratio 1 - RMSD/RMSD_Mean, median / worst"
    ]
    for scoring in HEADLINE_ORDER:
        rows = [r for r in summary["grids"] if r["scoring"] == scoring]
        if not rows:
            continue
        lines.append(f"scoring '{scoring}' ({HEADLINE[scoring]})")
        names = [m for m in METHODS if m != "mean"]
        lines.append(
            f"{'cell':>6} {'bin':>7}  "
            + "  ".join(f"{m:>17}" for m in names)
            + "  whyte over all days (90 % bootstrap)"
        )
        for r in rows:
            cells = [f"{r['median'][m]:+.3f} / {r['worst'][m]:+.3f}".rjust(17) for m in names]
            lines.append(
                f"{r['cell_m']:>5g}m {r['bin_min']:>4g}min  " + "  ".join(cells) + _pooled(r)
            )
    lines.append("")
    lines.append(
        "per rotation: grids where whyte is above Hist and FreMEn (and by at least 5 "
        "points), and grids where whyte is below Mean"
    )
    for rot in summary["per_rotation"]:
        parts = [
            f"{s}: above both {rot['above_both'][s]}/{rot['grids'][s]} "
            f"(by 5 points {rot['above_both_by_5'][s]}), below Mean {rot['below_mean'][s]}"
            for s in HEADLINE_ORDER
            if s in rot["grids"]
        ]
        lines.append(f"  {rot['test']}: " + "; ".join(parts))
    return "\n".join(lines) + "\n"


def _pooled(row: dict) -> str:
    if "pooled" not in row:
        return ""
    text = f"  {row['pooled']['whyte']:+.3f}"
    interval = row.get("pooled_interval")
    if interval:
        text += f" ({interval['whyte'][0]:+.3f}..{interval['whyte'][1]:+.3f})"
    return text
