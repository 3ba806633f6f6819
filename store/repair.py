"""`whyte-store repair`: rebuild a day from its quarantined copy, keeping every readable record.

Run with the store stopped (it takes the same directory lock). For each
quarantined copy (of one day, or all): every record whose framing, checksum,
record fields and wire bytes read back is kept; the records of the day's
live shard, if the store has written one since (replays of what was lost),
are merged in, each (robot, seq, part) once. The result replaces the live
shard atomically, open (not closed), so the store closes and compacts it
again; the copy moves to ``quarantine/repaired/`` with a note of what was
kept and what could not be read. Nothing is deleted.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from whyte.store.dir_lock import DirectoryLock
from whyte.store.disk import write_shard
from whyte.store.errors import StoreError
from whyte.store.quarantine import Quarantine, QuarantinedShard
from whyte.store.shard_file import FORMAT_VERSION, SUFFIX, ShardFile, check_wire, parse_day

__all__ = ["RepairReport", "repair"]


@dataclass(frozen=True)
class RepairReport:
    day: str
    copy: str  # the quarantined copy read (now under quarantine/repaired/)
    shard: str  # the rebuilt shard
    kept_records: int  # from the copy
    kept_detections: int
    live_records: int  # merged from the live shard
    duplicates: int  # records present in both (kept once)
    unreadable: tuple[str, ...]  # what could not be read

    def as_dict(self) -> dict[str, Any]:
        return {**self.__dict__, "unreadable": list(self.unreadable)}


class _Merge:
    """Records of a rebuilt day, each (robot, seq, part) once: where they are, not their bytes
    (the shards stay open until the new one is written, so memory stays small)."""

    def __init__(self) -> None:
        self.sources: list[tuple[ShardFile, int, int]] = []  # (shard, offset, length)
        self.seen: set[tuple[str, int, int]] = set()
        self.duplicates = 0
        self.detections = 0

    def add(self, shard: ShardFile, unreadable: list[str]) -> int:
        added = 0
        for offset, length, record in shard.records():
            bad = check_wire(record, offset)
            if bad:
                unreadable.extend(bad)
                continue
            ident = (record["robot"], record["seq"], int(record.get("p", 0)))
            if ident in self.seen:
                self.duplicates += 1
                continue
            self.seen.add(ident)
            self.sources.append((shard, offset, length))
            self.detections += int(record.get("n", 0)) if record["k"] == "d" else 0
            added += 1
        return added

    def payloads(self) -> Iterator[bytes]:
        for shard, offset, length in self.sources:
            yield shard.payload(offset, length)


def repair(
    directory: Path, site: str, tz: str, now: float, day: str | None = None
) -> list[RepairReport]:
    """Repair every quarantined copy (of `day`, if given); the store must not be running."""
    site_dir = Path(directory) / site
    if not site_dir.is_dir():
        raise StoreError(f"no data for site {site!r} in {directory}")
    if day is not None:
        day = parse_day(day).isoformat()
    with DirectoryLock(site_dir):
        quarantine = Quarantine(site_dir)
        entries = [e for e in quarantine.entries() if day is None or e.day == day]
        return [_repair_one(quarantine, entry, site_dir, site, tz, now) for entry in entries]


def _repair_one(
    quarantine: Quarantine,
    entry: QuarantinedShard,
    site_dir: Path,
    site: str,
    tz: str,
    now: float,
) -> RepairReport:
    day = parse_day(entry.day).isoformat()
    live_path = site_dir / f"{day}{SUFFIX}"
    merge, unreadable = _Merge(), []
    opened = [ShardFile(Path(entry.path))]
    try:
        kept = merge.add(opened[0], unreadable)
        kept_detections = merge.detections
        unreadable = opened[0].damage() + unreadable
        live_records = 0
        if live_path.exists():
            opened.append(ShardFile(live_path))
            live_records = merge.add(opened[1], [])
            if opened[1].damage():
                raise StoreError(
                    f"{live_path} is damaged too: start the store once (it quarantines it), "
                    "then repair again"
                )
        _write_day(live_path, site, day, tz, now, merge)
    finally:
        for shard in opened:
            shard.close()
    report = RepairReport(
        day,
        entry.path,
        str(live_path),
        kept,
        kept_detections,
        live_records,
        merge.duplicates,
        tuple(unreadable),
    )
    moved = quarantine.mark_repaired(entry, report.as_dict())
    return RepairReport(**{**report.__dict__, "copy": str(moved)})


def _write_day(path: Path, site: str, day: str, tz: str, now: float, merge: _Merge) -> None:
    header = {
        "k": "h",
        "v": FORMAT_VERSION,
        "site": site,
        "day": day,
        "tz": tz,
        "closed": False,  # the store closes and compacts it again (and announces it)
        "compacted": -1,
        "written": now,
    }
    write_shard(path, header, merge.payloads())
