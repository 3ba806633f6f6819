"""The store's exceptions (their place in whyte's tree: core/errors.py)."""

from __future__ import annotations

from whyte.core.errors import DataError

__all__ = ["CorruptShard", "StoreError"]


class StoreError(DataError):
    """A shard, data directory or store configuration problem."""


class CorruptShard(StoreError):
    """Framing or checksum failure inside a shard file."""
