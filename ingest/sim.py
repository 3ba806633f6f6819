"""Seeded simulator of people detections at a T-shaped corridor junction.

The ground truth is an inhomogeneous Poisson process whose intensity is known
in closed form (`Simulator.intensity`), so tests can compare a fitted model
with the truth. Three flows share the junction, each with its own daily
profile (local time) and all with a weekly rhythm:

- the west arm carries the morning arrivals (peak 08:45),
- the stem carries the lunch crowd (peak 12:30),
- the east arm carries the evening departures (peak 17:00).

Weekdays differ (Monday busiest, Friday quiet); weekends are almost empty.
The layout spans about x -8..10 m, y -2..15 m, like the Lincoln junction.

Two options change the rhythm, both off by default: `day_flows` gives some
weekdays flows of their own daily shape (`FRIDAY_FLOWS`: the evening
departure at 15:00 and a smaller lunch crowd), and `timetable_from` /
`timetable_shift_h` move every flow's peak by that many hours from an
instant on (a timetable change).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from datetime import timedelta
from functools import cached_property

import numpy as np

from whyte.core.local_days import LocalDays, WallClock, weekday_of

DAY_S = 86_400.0
WEEK_S = 7 * DAY_S
STEP_S = 300.0  # the intensity is integrated in 5-minute steps

# Corridor rectangles (x0, x1, y0, y1), metres: the T's bar and its stem.
CORRIDORS = ((-8.0, 10.0, -2.0, 2.0), (-2.0, 2.0, 2.0, 15.0))
BOUNDS = (-8.0, 10.0, -2.0, 15.0)  # x0, x1, y0, y1 of the whole site

# Monday .. Sunday
WEEKLY_FACTOR = np.array([1.25, 1.1, 1.0, 0.95, 0.6, 0.08, 0.04])


@dataclass(frozen=True)
class Flow:
    """One stream of people: where they walk and when (local hour of day)."""

    name: str
    share: float  # fraction of a typical day's detections
    centre: tuple[float, float]
    sigma: tuple[float, float]  # spatial spread along x and y, metres
    peak_hour: float
    width_h: float  # standard deviation of the daily bump, hours

    @cached_property
    def corridor_mass(self) -> float:
        """Mass of the flow's Gaussian inside the corridors (computed once per flow)."""
        return _corridor_mass(self)


FLOWS = (
    Flow("west-arm", 0.35, (-4.5, 0.0), (2.0, 0.7), 8.75, 0.9),
    Flow("stem", 0.30, (0.0, 8.0), (0.7, 3.0), 12.5, 0.8),
    Flow("east-arm", 0.35, (5.5, 0.0), (2.2, 0.7), 17.0, 1.0),
)
# A Friday of its own shape: people leave at 15:00, and fewer stay for lunch.
FRIDAY_FLOWS = (
    FLOWS[0],
    replace(FLOWS[1], share=0.15),
    replace(FLOWS[2], peak_hour=15.0),
)
FRIDAY = 4  # weekday index, 0 = Monday


@dataclass(frozen=True)
class Detections:
    """Columnar detections, sorted by time. `robot` indexes `robots`."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    robot: np.ndarray
    robots: tuple[str, ...]
    coverage: tuple[tuple[float, float], ...] = field(default=())  # watched [t0, t1) spans

    def __len__(self) -> int:
        return int(self.t.size)

    def for_robot(self, name: str) -> Detections:
        keep = self.robot == self.robots.index(name)
        return Detections(
            self.t[keep], self.x[keep], self.y[keep], self.robot[keep], self.robots, self.coverage
        )


@dataclass(frozen=True)
class Simulator:
    """A seeded T-junction with daily and weekly rhythms.

    `detections_per_day` is the expected number of detections over a whole
    Wednesday (weekly factor 1.0); the real Lincoln days have about 32,000.
    `day_flows` pairs weekdays (0 = Monday) with flows of their own shape
    (the same walks in the same places, at other hours or in other shares;
    e.g. ``((FRIDAY, FRIDAY_FLOWS),)``); other days keep `FLOWS`. From
    `timetable_from` (Unix s; None: never) every flow peaks
    `timetable_shift_h` hours later (earlier if negative).
    """

    seed: int = 0
    detections_per_day: float = 32_000.0
    tz: str = "UTC"
    robots: tuple[str, ...] = ("robot1",)
    day_flows: tuple[tuple[int, tuple[Flow, ...]], ...] = ()
    timetable_from: float | None = None
    timetable_shift_h: float = 0.0

    def __post_init__(self) -> None:
        for weekday, flows in self.day_flows:
            if weekday not in range(7):
                raise ValueError(f"day_flows: weekday must be 0..6, got {weekday!r}")
            places = [(f.centre, f.sigma) for f in flows]
            if places != [(f.centre, f.sigma) for f in FLOWS]:
                raise ValueError("day_flows: each day's flows must walk where FLOWS walk")

    # -- ground truth -------------------------------------------------------
    def local_hour_and_weekday(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local hour of day (float) and weekday (0 = Monday) of Unix times."""
        t = np.asarray(t, dtype=float)
        local = WallClock(self.tz).local(t)
        days = np.floor(local / DAY_S)
        hour = (local - days * DAY_S) / 3600.0
        return hour, weekday_of(local)

    def temporal_rate(self, t: np.ndarray) -> np.ndarray:
        """Expected detections per hour of each flow at times t, shape (flows, n)."""
        t = np.asarray(t, dtype=float)
        hour, weekday = self.local_hour_and_weekday(t.ravel())
        if self.timetable_from is not None:
            hour = hour - self.timetable_shift_h * (t.ravel() >= self.timetable_from)
        week = WEEKLY_FACTOR[weekday]
        rates = np.zeros((len(FLOWS), hour.size))
        shapes = dict(self.day_flows)
        usual = ~np.isin(weekday, list(shapes))
        for days, flows in [(usual, FLOWS)] + [(weekday == d, f) for d, f in shapes.items()]:
            for k, flow in enumerate(flows):
                rates[k, days] = self._per_hour(flow) * _bump(flow, hour[days]) * week[days]
        return rates.reshape((len(FLOWS), *t.shape))

    def _per_hour(self, flow: Flow) -> float:
        """A flow's detections per hour at its peak on a Wednesday."""
        return self.detections_per_day * flow.share / (flow.width_h * np.sqrt(2 * np.pi))

    def intensity(self, x: np.ndarray, y: np.ndarray, t: np.ndarray) -> np.ndarray:
        """True expected detections per m² per hour at (x, y, t); broadcasts."""
        x, y, t = np.broadcast_arrays(
            np.asarray(x, float), np.asarray(y, float), np.asarray(t, float)
        )
        rates = self.temporal_rate(t.ravel()).reshape((len(FLOWS), *t.shape))
        total = np.zeros(t.shape)
        for k, flow in enumerate(FLOWS):
            total += rates[k] * _flow_density(flow, x, y)
        return total

    def expected_count(self, t0: float, t1: float) -> float:
        """True expected number of detections in [t0, t1) over the whole site."""
        n = max(1, int(np.ceil((t1 - t0) / 60.0)))
        edges = np.linspace(t0, t1, n + 1)
        mids = 0.5 * (edges[:-1] + edges[1:])
        return float(self.temporal_rate(mids).sum() * (t1 - t0) / n / 3600.0)

    # -- sampling -------------------------------------------------------------
    def sample(
        self,
        start: float,
        days: float,
        watch: tuple[float, float] | None = (9.0, 18.0),
        weekdays_only: bool = True,
    ) -> Detections:
        """Draw detections from `start` (Unix s) for `days` days.

        Only times the robots watch are sampled: local hours `watch` (None =
        round the clock) and, if `weekdays_only`, Monday to Friday.
        """
        rng = np.random.default_rng(self.seed)
        coverage = self.watched_spans(start, days, watch, weekdays_only)
        steps = _steps_within(coverage)
        if steps.size == 0:
            empty = np.empty(0)
            return Detections(empty, empty, empty, np.empty(0, np.int64), self.robots, coverage)
        mids = steps + 0.5 * STEP_S
        expected = self.temporal_rate(mids) * STEP_S / 3600.0  # (flows, steps)
        counts = rng.poisson(expected)
        ts, xs, ys = [], [], []
        for k, flow in enumerate(FLOWS):
            n = int(counts[k].sum())
            ts.append(np.repeat(steps, counts[k]) + rng.uniform(0.0, STEP_S, n))
            x, y = _draw_positions(flow, n, rng)
            xs.append(x)
            ys.append(y)
        t = np.concatenate(ts)
        order = np.argsort(t, kind="stable")
        t, x, y = t[order], np.concatenate(xs)[order], np.concatenate(ys)[order]
        robot = _robot_of(x, y, len(self.robots))
        return Detections(t, x, y, robot, self.robots, coverage)

    def watched_spans(
        self, start: float, days: float, watch: tuple[float, float] | None, weekdays_only: bool
    ) -> tuple[tuple[float, float], ...]:
        """The [t0, t1) spans the robots observe, in Unix seconds."""
        local = LocalDays(self.tz)
        end = start + days * DAY_S
        spans = []
        day = local.day_of(start)
        while local.start(day) < end:
            if not (weekdays_only and day.weekday() >= 5):
                lo, hi = (0.0, 24.0) if watch is None else watch
                t0, t1 = max(local.wall(day, lo), start), min(local.wall(day, hi), end)
                if t1 > t0:
                    spans.append((t0, t1))
            day += timedelta(days=1)
        return tuple(spans)


def _bump(flow: Flow, hour: np.ndarray) -> np.ndarray:
    """A flow's daily bump at these hours of day (1 at its peak)."""
    return np.exp(-0.5 * ((hour - flow.peak_hour) / flow.width_h) ** 2)


def _steps_within(coverage: tuple[tuple[float, float], ...]) -> np.ndarray:
    """Start times of the 5-minute steps that fill the coverage spans."""
    parts = [np.arange(t0, t1 - 1e-9, STEP_S) for t0, t1 in coverage]
    return np.concatenate(parts) if parts else np.empty(0)


def _in_corridors(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    inside = np.zeros(x.shape, dtype=bool)
    for x0, x1, y0, y1 in CORRIDORS:
        inside |= (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    return inside


def _draw_positions(flow: Flow, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian positions around the flow's centre, kept inside the corridors."""
    xs, ys, have = [], [], 0
    while have < n:
        m = int((n - have) * 1.5) + 16
        x = rng.normal(flow.centre[0], flow.sigma[0], m)
        y = rng.normal(flow.centre[1], flow.sigma[1], m)
        keep = _in_corridors(x, y)
        xs.append(x[keep])
        ys.append(y[keep])
        have += int(keep.sum())
    return np.concatenate(xs)[:n], np.concatenate(ys)[:n]


def _gaussian(flow: Flow, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    g = np.exp(
        -0.5
        * (
            ((x - flow.centre[0]) / flow.sigma[0]) ** 2
            + ((y - flow.centre[1]) / flow.sigma[1]) ** 2
        )
    )
    return g / (2 * np.pi * flow.sigma[0] * flow.sigma[1])


def _flow_density(flow: Flow, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spatial density (per m²) of a flow: its Gaussian truncated to the corridors."""
    return np.where(_in_corridors(x, y), _gaussian(flow, x, y) / flow.corridor_mass, 0.0)


def _corridor_mass(flow: Flow) -> float:
    """Probability mass of the flow's Gaussian inside the corridors (grid quadrature)."""
    x0, x1, y0, y1 = BOUNDS
    gx, gy = np.meshgrid(np.arange(x0, x1, 0.02) + 0.01, np.arange(y0, y1, 0.02) + 0.01)
    return float((_gaussian(flow, gx, gy) * _in_corridors(gx, gy)).sum() * 0.02 * 0.02)


def _robot_of(x: np.ndarray, y: np.ndarray, n_robots: int) -> np.ndarray:
    """Which robot sees each detection: robots split the site by bearing from the junction."""
    if n_robots == 1:
        return np.zeros(x.shape, dtype=np.int64)
    bearing = np.mod(np.arctan2(y - 0.5, x) + np.pi / 2, 2 * np.pi)
    return np.minimum((bearing / (2 * np.pi) * n_robots).astype(np.int64), n_robots - 1)
