"""How far event time has got: per robot, and for the site as a quorum of robots.

A day closes when the site's watermark passes its end plus the grace. One
batch must never move it: a robot's watermark is the second-latest event time
it has sent (its single latest message is not trusted alone), and the site's
is the watermark that more than `quorum` of the robots have reached (with two
robots: both; with three: two). A backfill replay therefore closes each day
once, when most robots have moved past it, whatever one stray batch says.
"""

from __future__ import annotations

import math

__all__ = ["Watermarks"]

NEG_INF = float("-inf")


class Watermarks:
    """Per-robot top-two event times and the site's quorum watermark."""

    def __init__(self, quorum: float = 0.5) -> None:
        if not 0.0 <= quorum < 1.0:
            raise ValueError(f"close quorum must be in [0, 1), got {quorum!r}")
        self.quorum = quorum
        self._top: dict[str, tuple[float, float]] = {}  # robot -> (latest, second latest)

    def note(self, robot: str, t: float) -> None:
        """One message of `robot` reached event time `t`."""
        first, second = self._top.get(robot, (NEG_INF, NEG_INF))
        if t > first:
            first, second = t, first
        elif t > second:
            second = t
        self._top[robot] = (first, second)

    def robot(self, robot: str) -> float:
        return self._top.get(robot, (NEG_INF, NEG_INF))[1]

    def site(self) -> float | None:
        """The event time reached by more than `quorum` of the robots, None before any."""
        marks = sorted((second for _, second in self._top.values()), reverse=True)
        if not marks:
            return None
        need = min(len(marks), math.floor(self.quorum * len(marks)) + 1)
        mark = marks[need - 1]
        return mark if mark > NEG_INF else None

    def as_dict(self) -> dict[str, float | None]:
        marks = {robot: self.robot(robot) for robot in sorted(self._top)}
        return {robot: (m if m > NEG_INF else None) for robot, m in marks.items()}
