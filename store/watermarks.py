"""How far event time has got: per robot, and for the site as a quorum of robots.

A day closes when the site's watermark passes its end plus the grace. One
batch must never move it, and neither must the order in which messages
happen to arrive (detections and coverage travel on different keys; a
replay runs thousands of event seconds per wall second):

* a robot's watermark counts only the gap-free run of its messages from seq 0
  (publishers number their messages in event order), so a batch ahead of a
  gap, or stamped "now" with a seq of its own, does not count until
  everything before it has arrived;
* within that run, it is the second-latest event time (the single latest
  message is not trusted alone);
* the site's watermark is the one more than `quorum` of the robots have
  reached (two robots: both; three: two). Robots count from their first
  message, or earlier from their liveliness token (`expect`): a robot that
  is connected but has sent nothing yet holds the days back.

A gap that stays open while `MAX_PENDING` later messages arrived is a loss,
not a reordering: the run skips it (memory stays bounded).
"""

from __future__ import annotations

import math

__all__ = ["Watermarks"]

NEG_INF = float("-inf")
MAX_PENDING = 4096


class _Robot:
    __slots__ = ("pending", "through", "top")

    def __init__(self) -> None:
        self.through = -1  # every seq <= through has arrived
        self.pending: dict[int, float] = {}  # seq -> event time, above a gap
        self.top = (NEG_INF, NEG_INF)  # latest and second-latest event time of the run

    def note(self, seq: int, t: float) -> None:
        if seq <= self.through:
            return
        self.pending[seq] = max(t, self.pending.get(seq, NEG_INF))
        if len(self.pending) > MAX_PENDING:
            self.through = min(self.pending) - 1  # a lost message: move past its gap
        while self.through + 1 in self.pending:
            self.through += 1
            self._fold(self.pending.pop(self.through))

    def _fold(self, t: float) -> None:
        first, second = self.top
        if t > first:
            self.top = (t, first)
        elif t > second:
            self.top = (first, t)


class Watermarks:
    """Per-robot gap-free runs of messages and the site's quorum watermark."""

    def __init__(self, quorum: float = 0.5) -> None:
        if not 0.0 <= quorum < 1.0:
            raise ValueError(f"close quorum must be in [0, 1), got {quorum!r}")
        self.quorum = quorum
        self._robots: dict[str, _Robot] = {}

    def note(self, robot: str, seq: int, t: float | None) -> None:
        """Message `seq` of `robot` arrived; `t` its latest event time (None: it has none)."""
        self._robots.setdefault(robot, _Robot()).note(int(seq), NEG_INF if t is None else t)

    def expect(self, robot: str) -> None:
        """`robot` is connected: count it in the quorum (from -inf) before its first message."""
        self._robots.setdefault(robot, _Robot())

    def forget_if_silent(self, robot: str) -> None:
        """`robot` left without sending anything: stop waiting for it."""
        state = self._robots.get(robot)
        if state is not None and state.through < 0 and not state.pending:
            del self._robots[robot]

    def robot(self, robot: str) -> float:
        state = self._robots.get(robot)
        return NEG_INF if state is None else state.top[1]

    def site(self) -> float | None:
        """The event time reached by more than `quorum` of the robots; None before any."""
        marks = sorted((r.top[1] for r in self._robots.values()), reverse=True)
        if not marks:
            return None
        need = min(len(marks), math.floor(self.quorum * len(marks)) + 1)
        mark = marks[need - 1]
        return mark if mark > NEG_INF else None
