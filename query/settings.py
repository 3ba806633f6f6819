"""Settings read by query peers and ``whyte-query`` (see docs/query.md)."""

from __future__ import annotations

from whyte.query.core.settings import register

register("query.area", "main", "Area of the site whose model query peers follow (one key segment).")
register(
    "query.timeout",
    5.0,
    "Seconds `whyte-query` waits for a model snapshot from the bus before giving up.",
)
register(
    "query.radius_m",
    1.0,
    "Default half-side (metres) of the square around (X, Y) used by `at` and `best-time`.",
)
register("query.cell_m", 0.5, "Default cell size (metres) of `whyte-query map`.")
register("query.step", "15m", "Default step between candidate start times of `best-time`.")
