"""The observed domain of a training set: where and when detections could have been made.

Three kinds of time (Unix seconds):

- *observed*: spans when the area was watched; detections count as seen and
  empty space-time counts as "no people";
- *closed*: spans the site declares empty (closed hours, e.g. 19:00–07:00
  local). They count as observed with zero detections, as the paper's data
  treated nights;
- anything else is *unobserved*: it never enters a volume or a histogram, so a
  robot away at night does not teach the model that nights are empty.

Times are Unix seconds; `tz` is the site's zone, whose wall-clock time the
model keeps (`wall_clock`): bins, volumes and histograms stay in real time (an
autumn day of 25 hours has 25 hours of bins), and only their projection onto
the circles is in wall-clock time.

Space is the bounds rectangle, optionally restricted by a cell mask (the
estimated domain: cells near detections). Volumes (eq. 8) and histograms
(eq. 6) are sums over bins of `cell_m` × `bin_s` whose centres fall in the
domain; a time bin partly covered counts with its covered fraction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import timedelta

import numpy as np

from whyte.core.local_days import LocalDays, WallClock
from whyte.core.timeparse import parse_closed_hours

DAY_S = 86_400.0


@dataclass(frozen=True, eq=False)
class Domain:
    """Where (bounds, optional cell mask) and when (observed, closed spans) was watched."""

    bounds: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax (m)
    observed: np.ndarray  # (n, 2) disjoint sorted [t0, t1) spans
    closed: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))  # known empty
    space_mask: np.ndarray | None = None  # bool (nx, ny) over mask_cell_m cells from bounds' min
    mask_cell_m: float = 0.0
    tz: str = "UTC"  # the site's zone: the model keeps its wall-clock time

    def __post_init__(self) -> None:
        bounds = tuple(float(b) for b in self.bounds)
        if (
            len(bounds) != 4
            or not all(np.isfinite(bounds))
            or not (bounds[0] < bounds[1] and bounds[2] < bounds[3])
        ):
            raise ValueError(
                f"bounds must be (xmin, xmax, ymin, ymax) with min < max, got {self.bounds!r}"
            )
        observed = merge_spans(self.observed)
        closed = subtract_spans(merge_spans(self.closed), observed)
        if observed.shape[0] == 0 and closed.shape[0] == 0:
            raise ValueError("the domain has no observed or closed time")
        object.__setattr__(self, "bounds", bounds)
        object.__setattr__(self, "observed", observed)
        object.__setattr__(self, "closed", closed)
        if self.space_mask is not None:
            mask = np.asarray(self.space_mask, dtype=bool)
            if mask.ndim != 2 or not self.mask_cell_m > 0:
                raise ValueError("space_mask must be a 2-D bool array with mask_cell_m > 0")
            object.__setattr__(self, "space_mask", mask)
        _local_days(self.tz)

    @property
    def wall_clock(self) -> WallClock:
        """The site's wall clock: the time the model's circles keep."""
        return WallClock(self.tz)

    def with_space(self, space_mask: np.ndarray, mask_cell_m: float) -> Domain:
        """The same times (and zone) over a cell mask."""
        return Domain(self.bounds, self.observed, self.closed, space_mask, mask_cell_m, self.tz)

    # -- constructors ---------------------------------------------------------
    @classmethod
    def from_coverage(
        cls,
        spans,
        bounds,
        closed_hours=None,
        tz: str = "UTC",
        space_mask=None,
        mask_cell_m: float = 0.0,
    ) -> Domain:
        """Explicit coverage: `spans` [(t0, t1), …] watched; closed hours declared empty.

        `closed_hours` is "HH:MM-HH:MM" (local, may wrap midnight) or a pair of
        hours; it is laid over every local day the coverage touches.
        """
        observed = _spans_array(spans, "spans")
        closed = np.empty((0, 2))
        if closed_hours and observed.shape[0]:
            closed = closed_spans(closed_hours, observed[0, 0], observed[-1, 1], tz)
        return cls(tuple(bounds), observed, closed, space_mask, mask_cell_m, tz)

    @classmethod
    def from_data(
        cls,
        t,
        x,
        y,
        bounds=None,
        neighbourhood_s: float = 900.0,
        neighbourhood_m: float = 1.0,
        mask_cell_m: float = 0.25,
        closed_hours=None,
        tz: str = "UTC",
    ) -> Domain:
        """Estimate the domain as the union of neighbourhoods of the detections (the paper).

        Time: the union of [t_i − neighbourhood_s, t_i + neighbourhood_s];
        space: mask cells within `neighbourhood_m` of any detection. A product
        of the two, not a joint space-time union: a cell seen once is taken as
        watched whenever the robot was there.
        """
        t, x, y = (np.asarray(a, dtype=float).ravel() for a in (t, x, y))
        if t.size == 0:
            raise ValueError("cannot estimate a domain from no detections")
        if not (t.size == x.size == y.size):
            raise ValueError(f"t, x, y must have the same length, got {t.size}, {x.size}, {y.size}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError("t, x, y must be finite (no NaN or inf)")
        if bounds is None:
            pad = neighbourhood_m
            bounds = (x.min() - pad, x.max() + pad, y.min() - pad, y.max() + pad)
            if bounds[1] - bounds[0] <= 0 or bounds[3] - bounds[2] <= 0:
                raise ValueError("detections have no spatial extent and no bounds were given")
        ts = np.sort(t)
        observed = merge_spans(np.column_stack([ts - neighbourhood_s, ts + neighbourhood_s]))
        mask = near_mask(x, y, tuple(bounds), neighbourhood_m, mask_cell_m)
        closed = np.empty((0, 2))
        if closed_hours:
            closed = closed_spans(closed_hours, observed[0, 0], observed[-1, 1], tz)
        return cls(tuple(bounds), observed, closed, mask, mask_cell_m, tz)

    # -- time -----------------------------------------------------------------
    @property
    def counted(self) -> np.ndarray:
        """Spans that count in volumes and histograms: observed ∪ closed."""
        return merge_spans(np.concatenate([self.observed, self.closed]))

    @property
    def span(self) -> tuple[float, float]:
        c = self.counted
        return float(c[0, 0]), float(c[-1, 1])

    def contains_time(self, t) -> np.ndarray:
        """True where t falls in an observed or closed span."""
        return in_spans(t, self.counted)

    def time_bins(self, bin_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Centres and covered fractions of the bin_s bins (aligned to the epoch) in the domain."""
        if not bin_s > 0:
            raise ValueError(f"bin_s must be > 0, got {bin_s}")
        counted = self.counted
        first = np.floor(counted[:, 0] / bin_s).astype(np.int64)
        last = np.ceil(counted[:, 1] / bin_s).astype(np.int64)
        ranges = [np.arange(a, b) for a, b in zip(first, last, strict=True)]
        index = np.unique(np.concatenate(ranges))
        lo, hi = index * bin_s, (index + 1) * bin_s
        frac = _overlap(lo, hi, counted) / bin_s
        keep = frac > 1e-9
        return (lo[keep] + 0.5 * bin_s), frac[keep]

    def within(self, spans) -> Domain:
        """The domain restricted to `spans` (e.g. training days)."""
        spans = merge_spans(_spans_array(spans, "spans"))
        return Domain(
            self.bounds,
            intersect_spans(self.observed, spans),
            intersect_spans(self.closed, spans),
            self.space_mask,
            self.mask_cell_m,
            self.tz,
        )

    # -- space ----------------------------------------------------------------
    def cells(self, cell_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x_edges, y_edges, inside): the cell grid over the bounds and its mask (nx, ny)."""
        if not cell_m > 0:
            raise ValueError(f"cell_m must be > 0, got {cell_m}")
        xmin, xmax, ymin, ymax = self.bounds
        nx = max(1, int(np.ceil((xmax - xmin) / cell_m - 1e-9)))
        ny = max(1, int(np.ceil((ymax - ymin) / cell_m - 1e-9)))
        xe, ye = xmin + cell_m * np.arange(nx + 1), ymin + cell_m * np.arange(ny + 1)
        inside = np.ones((nx, ny), dtype=bool)
        if self.space_mask is not None:
            xc, yc = 0.5 * (xe[:-1] + xe[1:]), 0.5 * (ye[:-1] + ye[1:])
            inside = self.in_space(xc[:, None], yc[None, :])
        return xe, ye, inside

    def in_space(self, x, y) -> np.ndarray:
        """True where (x, y) lies in the bounds and, if any, the cell mask."""
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        xmin, xmax, ymin, ymax = self.bounds
        ok = (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)
        if self.space_mask is None:
            return ok
        nx, ny = self.space_mask.shape
        i = np.clip(np.floor((x - xmin) / self.mask_cell_m).astype(np.int64), 0, nx - 1)
        j = np.clip(np.floor((y - ymin) / self.mask_cell_m).astype(np.int64), 0, ny - 1)
        return ok & self.space_mask[i, j]

    def summary(self) -> dict:
        """Plain values for snapshot metadata."""
        t0, t1 = self.span
        return {
            "t0": t0,
            "t1": t1,
            "obs_s": float(np.sum(np.diff(self.observed, axis=1))),
            "closed_s": float(np.sum(np.diff(self.closed, axis=1))),
            "bounds": [round(b, 3) for b in self.bounds],
        }


# -- interval arithmetic ------------------------------------------------------
def merge_spans(spans) -> np.ndarray:
    """Sorted disjoint union of [t0, t1) spans (empty spans dropped)."""
    s = np.asarray(spans, dtype=float).reshape(-1, 2)
    s = s[s[:, 1] > s[:, 0]]
    if s.shape[0] == 0:
        return np.empty((0, 2))
    s = s[np.argsort(s[:, 0], kind="stable")]
    ends = np.maximum.accumulate(s[:, 1])
    starts_new = np.concatenate([[True], s[1:, 0] > ends[:-1]])
    group = np.cumsum(starts_new) - 1
    lo = s[starts_new, 0]
    hi = np.zeros(lo.size)
    np.maximum.at(hi, group, s[:, 1])
    return np.column_stack([lo, hi])


def intersect_spans(a, b) -> np.ndarray:
    a, b = merge_spans(a), merge_spans(b)
    out = [(max(x0, y0), min(x1, y1)) for x0, x1 in a for y0, y1 in b if min(x1, y1) > max(x0, y0)]
    return merge_spans(out) if out else np.empty((0, 2))


def subtract_spans(a, b) -> np.ndarray:
    a, b = merge_spans(a), merge_spans(b)
    out = []
    for x0, x1 in a:
        cur = x0
        for y0, y1 in b:
            if y1 <= cur or y0 >= x1:
                continue
            if y0 > cur:
                out.append((cur, y0))
            cur = max(cur, y1)
        if cur < x1:
            out.append((cur, x1))
    return merge_spans(out) if out else np.empty((0, 2))


def in_spans(t, spans) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    spans = merge_spans(spans)
    if spans.shape[0] == 0:
        return np.zeros(t.shape, dtype=bool)
    k = np.searchsorted(spans[:, 0], t, side="right") - 1
    kk = np.clip(k, 0, spans.shape[0] - 1)
    return (k >= 0) & (t < spans[kk, 1])


def closed_spans(closed_hours, t0: float, t1: float, tz: str = "UTC") -> np.ndarray:
    """Closed-hours spans over the local days from the one holding t0 to the one holding t1.

    The hours are wall-clock hours (`LocalDays.wall`): on a day the clocks
    change, 19:00 is still 19:00; an end in the spring gap is the change itself.
    """
    start_h, end_h = parse_closed_hours(closed_hours)
    days = _local_days(tz)
    first, last = days.day_of(t0), days.day_of(t1 - 1e-6)
    spans = [
        (days.wall(day, start_h), _wall_end(days, day, start_h, end_h))
        for day in days.days(first - timedelta(days=1), last)
    ]
    return intersect_spans(spans, [(days.start(first), days.end(last))])


def _wall_end(days: LocalDays, day, start_h: float, end_h: float) -> float:
    """Where closed hours from `start_h` on `day` end: `end_h` that day, or the next if wrapped."""
    if end_h > start_h:
        return days.wall(day, end_h)
    return days.wall(day + timedelta(days=1), end_h)


def local_day_starts(t, tz: str = "UTC") -> np.ndarray:
    """Local midnight (Unix s) of the day holding each time."""
    t = np.asarray(t, dtype=float).ravel()
    days = _local_days(tz)
    if t.size == 0:
        return np.empty(0)
    first, last = days.day_of(float(t.min())), days.day_of(float(t.max()))
    starts = np.array([days.start(day) for day in days.days(first, last)])
    return starts[np.searchsorted(starts, t, side="right") - 1]


def daily_watch(t, tz: str = "UTC") -> np.ndarray:
    """Each local day's [first detection, last detection] span (1 ms at least).

    The watch of a robot that reports no coverage: what it saw tells when it
    looked, and a day it saw nothing is a day it was away.
    """
    t = np.asarray(t, dtype=float).ravel()
    if t.size == 0:
        return np.empty((0, 2))
    days = local_day_starts(t, tz)
    out = []
    for d in np.unique(days):
        mine = t[days == d]
        out.append((float(mine.min()), max(float(mine.max()), float(mine.min()) + 1e-3)))
    return merge_spans(np.array(out))


def default_watch(t, tz: str = "UTC") -> np.ndarray:
    """What was watched when nothing says: `daily_watch`, each day's last detection kept
    inside its (half-open) span. `whyte.fit` and `whyte-trainer fit` both default to it."""
    watch = daily_watch(t, tz)
    watch[:, 1] = np.nextafter(watch[:, 1], np.inf)
    return watch


def detections_box(x, y, pad_m: float) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) of the detections grown by `pad_m` (the disc's radius:
    where their discs reach), the default area of `whyte.fit` and `whyte-trainer fit`."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    return (
        float(x.min() - pad_m),
        float(x.max() + pad_m),
        float(y.min() - pad_m),
        float(y.max() + pad_m),
    )


def _local_days(tz: str) -> LocalDays:
    return LocalDays(tz)  # ValueError in `site_zone`'s words for an unknown zone


def _spans_array(spans, name: str) -> np.ndarray:
    s = np.asarray(spans, dtype=float)
    if s.size == 0:
        return np.empty((0, 2))
    s = s.reshape(-1, 2) if s.ndim == 1 else s
    if s.ndim != 2 or s.shape[1] != 2:
        raise ValueError(f"{name} must be (t0, t1) pairs, got shape {s.shape}")
    if not np.all(np.isfinite(s)) or np.any(s[:, 1] < s[:, 0]):
        raise ValueError(f"{name} must be finite (t0, t1) pairs with t0 <= t1")
    return s


def _overlap(lo: np.ndarray, hi: np.ndarray, spans: np.ndarray) -> np.ndarray:
    """Length of [lo, hi) ∩ spans for each interval (spans disjoint and sorted)."""
    starts, ends = spans[:, 0], spans[:, 1]
    cum = np.concatenate([[0.0], np.cumsum(ends - starts)])

    def covered_before(t: np.ndarray) -> np.ndarray:
        k = np.searchsorted(starts, t, side="right")  # spans starting at or before t
        kk = np.clip(k - 1, 0, None)
        part = np.where(k > 0, np.clip(t - starts[kk], 0.0, ends[kk] - starts[kk]), 0.0)
        return cum[np.clip(k - 1, 0, None)] * (k > 0) + part

    out = covered_before(hi) - covered_before(lo)
    return np.maximum(out, 0.0)


def near_mask(x, y, bounds, radius_m: float, cell_m: float) -> np.ndarray:
    """Cells (of cell_m from the bounds' min) whose centre is within radius_m of a detection."""
    xmin, xmax, ymin, ymax = bounds
    nx = max(1, int(np.ceil((xmax - xmin) / cell_m)))
    ny = max(1, int(np.ceil((ymax - ymin) / cell_m)))
    occupied = np.zeros((nx, ny), dtype=bool)
    i = np.floor((x - xmin) / cell_m).astype(np.int64)
    j = np.floor((y - ymin) / cell_m).astype(np.int64)
    ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    occupied[i[ok], j[ok]] = True
    reach = int(np.ceil(radius_m / cell_m))
    mask = np.zeros_like(occupied)
    for di in range(-reach, reach + 1):
        for dj in range(-reach, reach + 1):
            if (di * cell_m) ** 2 + (dj * cell_m) ** 2 > (radius_m + 0.5 * cell_m) ** 2:
                continue
            mask |= _pad_shift(_pad_shift(occupied, di, 0), dj, 1)
    return mask


def _pad_shift(a: np.ndarray, shift: int, axis: int) -> np.ndarray:
    """Shift without wrap-around (vacated cells False)."""
    if shift == 0:
        return a
    out = np.zeros_like(a)
    src = [slice(None)] * 2
    dst = [slice(None)] * 2
    if shift > 0:
        src[axis], dst[axis] = slice(0, -shift), slice(shift, None)
    else:
        src[axis], dst[axis] = slice(-shift, None), slice(0, shift)
    out[tuple(dst)] = a[tuple(src)]
    return out
