"""The set of (robot, seq) a store holds, per robot: what de-duplication and acks read."""

from __future__ import annotations

from bisect import bisect_right

from whyte.formats.ack import MAX_ACK_EXTRA

__all__ = ["SeqIndex"]


class SeqIndex:
    """A set of non-negative seqs as a contiguous prefix [0, through] plus sparse runs.

    Memory is O(number of gaps), not O(number of seqs).
    """

    __slots__ = ("_ends", "_starts", "through")

    def __init__(self) -> None:
        self.through = -1
        self._starts: list[int] = []  # runs [start, end] inclusive, sorted, start > through + 1
        self._ends: list[int] = []

    def __contains__(self, seq: int) -> bool:
        if seq <= self.through:
            return True
        i = bisect_right(self._starts, seq) - 1
        return i >= 0 and self._ends[i] >= seq

    def add(self, seq: int) -> bool:
        """Add `seq`; False if it was already present."""
        if seq in self:
            return False
        starts, ends = self._starts, self._ends
        if seq == self.through + 1:
            self.through = seq
            if starts and starts[0] == seq + 1:
                self.through = ends[0]
                del starts[0], ends[0]
            return True
        i = bisect_right(starts, seq)
        left = i > 0 and ends[i - 1] == seq - 1
        right = i < len(starts) and starts[i] == seq + 1
        if left and right:
            ends[i - 1] = ends[i]
            del starts[i], ends[i]
        elif left:
            ends[i - 1] = seq
        elif right:
            starts[i] = seq
        else:
            starts.insert(i, seq)
            ends.insert(i, seq)
        return True

    @property
    def gaps(self) -> int:
        return len(self._starts)

    def extra(self, limit: int = MAX_ACK_EXTRA) -> list[int]:
        """The highest `limit` seqs above the contiguous prefix, ascending.

        The highest, not the lowest: if a gap never fills (a record lost to
        disk corruption, a robot whose counter started high), the seqs a
        publisher still spools are its newest ones, and those are listed.
        """
        out: list[int] = []
        for start, end in zip(reversed(self._starts), reversed(self._ends), strict=True):
            take = min(end - start + 1, limit - len(out))
            out.extend(range(end, end - take, -1))
            if len(out) >= limit:
                break
        out.reverse()
        return out
