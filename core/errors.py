"""The one exception tree of whyte: catch `WhyteError` for anything whyte raises on purpose.

::

    WhyteError                       base of every error whyte raises on purpose
     ├── DataError (ValueError)      anything wrong with data entering or stored by whyte
     │    ├── WireError              bytes that are not a well-formed whyte message
     │    ├── Rejected               a well-formed message ingest refuses (bounds, times, site…)
     │    └── StoreError             (store/errors.py) a shard or data directory problem
     │         └── CorruptShard      framing or checksum failure inside a shard file
     ├── SnapshotError (ValueError)  a model snapshot corrupt, of an unknown format, or bad crc
     ├── NotFittedError (ValueError, AttributeError)  an estimator used before ``fit``
     ├── ConfigError (ValueError)    (core/settings.py) a setting missing or malformed
     ├── SignatureError (ValueError) (core/signature.py) a signature missing, unknown or wrong
     ├── TextDataError (ValueError)  (formats/files.py) a detection file unreadable or malformed
     ├── NoModelError (TimeoutError) (query/peer.py) no valid snapshot received (yet)
     ├── SpoolError (OSError)        (ingest/spool.py) the robot's spool directory unusable
     ├── SourceError (RuntimeError)  (trainer/day_source.py) closed days could not be read
     ├── EvaluationError (ValueError)  (trainer/evaluation/options.py) evaluate cannot run
     ├── InventoryError (ValueError) (deploy/fleet/inventory.py) a malformed fleet inventory
     └── FleetError (RuntimeError)   (deploy/fleet/certs.py) a fleet CA or file not usable

Each keeps the built-in base it had, so ``except ValueError`` still works. The
ROS codecs' errors (`ros/bags.py`, `ros/rmw.py`) stay outside: those modules
import nothing of whyte on purpose. This module imports nothing at all, so a
robot that catches `NotFittedError` or `SnapshotError` never loads scikit-learn.

Data-path errors carry a short human ``reason``; CLIs print it on one line.
"""

from __future__ import annotations


class WhyteError(Exception):
    """Base of every exception whyte raises on purpose."""


class DataError(WhyteError, ValueError):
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


class SnapshotError(WhyteError, ValueError):
    """A snapshot is corrupt, of an unknown format version, or fails its checksum."""


class NotFittedError(WhyteError, ValueError, AttributeError):
    """An estimator was used before ``fit``: a ValueError and an AttributeError, as
    scikit-learn's (whose ``check_is_fitted`` raises its own)."""
