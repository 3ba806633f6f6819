"""The one exception tree of whyte's data path (ingest and store).

::

    DataError (ValueError)          anything wrong with data entering or stored by whyte
     ├── WireError                  bytes that are not a well-formed whyte message
     ├── Rejected                   a well-formed message that ingest refuses (bounds, times, site…)
     └── StoreError                 (store/errors.py) a shard or data directory problem
          └── CorruptShard           framing or checksum failure inside a shard file

Every error carries a short human ``reason``; CLIs print it on one line.
"""

from __future__ import annotations


class DataError(ValueError):
    """Base of every data-path error; ``reason`` is a one-line explanation."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class WireError(DataError):
    """Malformed message bytes. ``robot``/``seq`` are filled when they could be read."""

    def __init__(self, reason: str, robot: str | None = None, seq: int | None = None) -> None:
        super().__init__(reason)
        self.robot = robot
        self.seq = seq


class Rejected(DataError):
    """A message ingest refuses; names the robot and sequence number when known."""

    def __init__(self, reason: str, robot: str | None = None, seq: int | None = None) -> None:
        super().__init__(reason)
        self.robot = robot
        self.seq = seq

    def __str__(self) -> str:
        who = f"robot={self.robot}" if self.robot is not None else "robot=?"
        seq = f"seq={self.seq}" if self.seq is not None else "seq=?"
        return f"{who} {seq}: {self.reason}"
