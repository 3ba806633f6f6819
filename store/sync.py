"""When the store writes and fsyncs what it appended (the `[store] sync_*` settings)."""

from __future__ import annotations

from dataclasses import dataclass

from whyte.core.settings import StoreSettings

__all__ = ["SyncPolicy"]


@dataclass(frozen=True)
class SyncPolicy:
    """When appended records are written and fsynced: whichever limit is reached first.

    Acks only ever cover flushed (and, with `fsync`, fsynced) data; the store
    process also flushes before it publishes acks and on shutdown.
    """

    every_records: int = 500
    every_bytes: int = 16 * 1024 * 1024
    every_s: float = 0.2
    fsync: bool = True

    @classmethod
    def from_settings(cls, store: StoreSettings) -> SyncPolicy:
        return cls(
            every_records=store.sync_every_records,
            every_bytes=store.sync_every_bytes,
            every_s=store.sync_every_s,
            fsync=store.fsync,
        )
