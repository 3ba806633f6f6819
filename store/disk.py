"""Durable file writes: resumable appends, directory fsync, atomic shard rewrites."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from whyte.store.errors import StoreError
from whyte.store.framing import frame, pack_record
from whyte.store.shard_file import ShardFile

__all__ = ["fsync_dir", "rewrite_shard", "write_all", "write_shard"]


def rewrite_shard(
    path: Path, shard: ShardFile, header: dict[str, Any], records: list[tuple[int, int]]
) -> None:
    """Atomically replace `path` by `header` + the given records of `shard` (fsynced)."""
    write_shard(path, header, (shard.payload(offset, length) for offset, length in records))


def write_shard(path: Path, header: dict[str, Any], payloads: Iterable[bytes]) -> None:
    """Atomically create or replace `path`: `header`, then each payload framed (fsynced)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as out:
            out.write(frame(pack_record(header)))
            for payload in payloads:
                out.write(frame(payload))
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise StoreError(f"cannot write {path}: {exc}") from None


def write_all(fd: int, data: bytearray) -> None:
    """Write `data`, removing from it what was written (so a failed write can resume)."""
    while data:
        written = os.write(fd, data)
        del data[:written]


def fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
