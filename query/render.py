"""Text rendering for ``whyte-query``: model summaries and terminal heat maps."""

from __future__ import annotations

from typing import Any

import numpy as np

from whyte.core.timeparse import format_duration
from whyte.query.questions import PresenceMap

SHADES = (" ", "░", "▒", "▓", "█")  # empty, then four levels of the scale


def period_text(period_s: float) -> str:
    """``24 h (1 d)``, ``168 h (7 d)``, ``12 h``, ``8.5 h``."""
    hours = period_s / 3600.0
    text = f"{hours:.4g} h"
    if period_s >= 86_400:
        text += f" ({period_s / 86_400:.3g} d)"
    return text


def _clock_text(clock: str | None) -> str:
    if clock is None:
        return "UTC seconds (an older snapshot without a clock: not the site's wall clock)"
    return f"wall-clock time of {clock} (daylight-saving changes followed)"


def info_text(info: dict[str, Any]) -> str:
    lines = [
        f"model      {info['key']}  version {info['version']}",
        f"size       {info['size_bytes']} bytes  (from {info['source']})",
        f"site       {info.get('site') or '(not recorded)'}  area "
        f"{info.get('area') or '(not recorded)'}  zone {info.get('model_tz') or '(not recorded)'}"
        f"  (answers in {info['tz']})",
        f"clock      {_clock_text(info.get('model_clock'))}",
    ]
    week = info.get("week_coverage_h")
    if week:
        lines.append(
            f"observed   {week['observed']:.1f} h of the week's 168 h, closed "
            f"{week['closed']:.1f} h, never observed {week['unobserved']:.1f} h"
        )
        used = info.get("answer_coverage_h") or week
        if used["observed"] != week["observed"]:
            lines.append(
                f"           (periods divide a day: those hours count on every day, "
                f"{used['observed']:.1f} h a week)"
            )
    else:
        lines.append("observed   (coverage not recorded: a format-1 snapshot)")
    span = info.get("training_span")
    if span:
        lines.append(f"trained on {span['start']} → {span['end']}  ({span['days']:.1f} days)")
    else:
        lines.append("trained on (span not recorded in the snapshot)")
    periods = ", ".join(period_text(p) for p in info["periods_s"]) or "none (static model)"
    lines.append(f"periods    {periods}")
    levels = info.get("weekday_levels")
    if levels:
        days = "  ".join(f"{day} {level:.2f}" for day, level in levels.items())
        lines.append(f"weekdays   {days}  (levels over the mixture)")
    lines.append(
        f"basic vol. {info['cell_m']:g} m x {info['cell_m']:g} m x "
        f"{format_duration(info['bin_s'])}  (weights are detections per basic volume)"
    )
    lines.append(f"clusters   {len(info['clusters'])}")
    lines.append("           #   x (m)   y (m)  sd x (m)  sd y (m)    weight")
    for j, c in enumerate(info["clusters"], start=1):
        lines.append(
            f"           {j:<2} {c['x_m']:7.2f} {c['y_m']:7.2f} {c['sd_x_m']:9.2f} "
            f"{c['sd_y_m']:9.2f} {c['weight']:9.4g}"
        )
    fit = info.get("fit") or {}
    lines.append(
        "fit        "
        + ("  ".join(f"{k} {_short(v, 40)}" for k, v in fit.items()) or "(no metrics recorded)")
    )
    lines.extend(selection_lines(info.get("selection")))
    # printed above already
    shown = {"metrics", "training_span", "periods_s", "tz", "site", "area", "week", "selection"}
    meta = {
        k: v for k, v in (info.get("metadata") or {}).items() if k not in fit and k not in shown
    }
    if meta:
        lines.append("metadata")
        for name in sorted(meta):
            lines.append(f"  {name}: {_short(meta[name])}")
    return "\n".join(lines)


def selection_lines(record: Any) -> list[str]:
    """The structure selection a snapshot records: what was tried, what won and why."""
    if not isinstance(record, dict):
        return ["structure  (no selection recorded: fixed by the trainer's settings)"]
    if not record.get("folds"):
        return [f"structure  not validated: {record.get('note', 'no held-out day')}"]
    days = ", ".join(str(d) for d in record.get("test_days", []))
    lines = [
        f"structure  {record.get('chosen')}, chosen on held-out day(s) {days} "
        f"({record.get('folds')} fold(s), {record.get('s', '?')} s)",
        f"           why: {record.get('why')}",
    ]
    rows = record.get("tried")
    if isinstance(rows, list) and rows:
        shown = f", {len(rows)} of {record['tried_n']} shown" if "tried_n" in record else ""
        lines.append(f"           tried (held-out RMSD/deviance per bin{shown}):")
        lines.extend(f"             {_short(row, 60)}" for row in rows)
    for note in record.get("not_validated") or []:
        lines.append(f"           not validated: {note}")
    if record.get("budget"):
        lines.append(f"           time budget: {record['budget']}")
    return lines


def _short(value: Any, limit: int = 100) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list) and all(isinstance(v, float) for v in value):
        text = "[" + ", ".join(f"{v:.4g}" for v in value) + "]"
    elif isinstance(value, dict):
        text = ", ".join(f"{k}={_short(v, 40)}" for k, v in value.items())
    else:
        text = str(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def scale(maximum: float) -> np.ndarray:
    """Lower bounds of the four shade levels: a linear scale up to `maximum`."""
    return maximum * np.array([0.05, 0.25, 0.5, 0.75])


def shade_indices(rate: np.ndarray, peak: float | None = None) -> np.ndarray:
    """0 (blank) .. 4 (full block) per cell, linear in rate up to `peak` (default: the map's max).

    A shared `peak` draws several maps on one scale, so one shade means one value.
    """
    if peak is None:
        peak = float(np.max(rate)) if rate.size else 0.0
    if peak <= 0:
        return np.zeros(rate.shape, dtype=int)
    return np.searchsorted(scale(peak), rate, side="right")


def legend(peak: float, unit: str = "detections per m² per hour", note: str = "") -> str:
    """The shade levels of a scale up to `peak`, in `unit`."""
    bounds = scale(peak)
    parts = [f"{SHADES[k + 1]} ≥ {bounds[k]:.3g}" for k in range(4)]
    return (
        "legend: " + "   ".join(parts) + f"   {unit}"
        f" (max {note or f'{peak:.3g}'}; y in m, north up)"
    )


def heat_map(
    grid: PresenceMap,
    title: str,
    values: np.ndarray | None = None,
    unit: str = "detections per m² per hour",
    peak: float | None = None,
) -> str:
    """A unicode heat map (north up, two characters per cell), axes and a legend.

    Shades `values` (the grid's rate unless given: any quantity per cell). `peak`
    fixes the top of the scale (maps meant to be compared share one); by default
    it is this map's maximum.
    """
    values = grid.rate if values is None else values
    own = float(values.max())
    levels = shade_indices(values, own if peak is None else peak)
    nx, ny = values.shape
    _, yc = grid.centres()
    label_every = max(1, ny // 8)
    lines = [title]
    for j in range(ny - 1, -1, -1):
        label = f"{yc[j]:6.1f} " if (ny - 1 - j) % label_every == 0 else " " * 7
        row = "".join(SHADES[levels[i, j]] * 2 for i in range(nx))
        lines.append(f"{label}│{row}│")
    lines.append(" " * 7 + "└" + "─" * (2 * nx) + "┘")
    left, right = f"{grid.x_edges[0]:g}", f"{grid.x_edges[-1]:g} m (x)"
    lines.append(" " * 8 + left + " " * max(1, 2 * nx - len(left) - len(right) + 1) + right)
    if peak is None or peak == own:
        lines.append(legend(own, unit))
    else:
        lines.append(legend(peak, unit, f"of the scale {peak:.3g}, of this map {own:.3g}"))
    return "\n".join(lines)
