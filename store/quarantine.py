"""Shards with unreadable records, moved aside whole: ``<data_dir>/<site>/quarantine/``.

A damaged shard is never rewritten in place nor deleted. The store renames it
to ``quarantine/<day>.<UTC stamp>.shard`` beside a ``.json`` note of what could
not be read, keeps serving, and reports it (status, ``ls``, ``verify`` exit 1)
until an operator runs ``whyte-store repair``, which rebuilds the day from the
copy and moves the copy (never deletes it) to ``quarantine/repaired/``.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from whyte.store.disk import fsync_dir
from whyte.store.errors import StoreError
from whyte.store.shard_file import SUFFIX

__all__ = ["QUARANTINE_DIR", "Quarantine", "QuarantinedShard"]

QUARANTINE_DIR = "quarantine"
REPAIRED_DIR = "repaired"


@dataclass(frozen=True)
class QuarantinedShard:
    day: str
    path: str  # the quarantined copy
    findings: tuple[str, ...]  # what could not be read
    quarantined_at: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "day": self.day,
            "path": self.path,
            "findings": list(self.findings),
            "quarantined_at": self.quarantined_at,
        }


class Quarantine:
    """The quarantine folder of one site directory."""

    def __init__(self, site_directory: Path) -> None:
        self.directory = Path(site_directory) / QUARANTINE_DIR

    def move_aside(self, path: Path, findings: list[str], now: float) -> QuarantinedShard:
        """Rename `path` (whole) into the quarantine folder, with a note of `findings`."""
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now))
        try:
            self.directory.mkdir(exist_ok=True)
            dest = self._free_name(f"{path.stem}.{stamp}")
            note = dest.with_suffix(".json")
            note.write_text(json.dumps({"findings": findings, "quarantined_at": now}, indent=1))
            os.rename(path, dest)
            fsync_dir(self.directory)
            fsync_dir(path.parent)
        except OSError as exc:
            raise StoreError(f"cannot move damaged shard {path} into quarantine: {exc}") from None
        return QuarantinedShard(path.stem, str(dest), tuple(findings), now)

    def _free_name(self, base: str) -> Path:
        dest = self.directory / f"{base}{SUFFIX}"
        n = 1
        while dest.exists():
            n += 1
            dest = self.directory / f"{base}-{n}{SUFFIX}"
        return dest

    def entries(self) -> list[QuarantinedShard]:
        """Quarantined copies not yet repaired, oldest first."""
        if not self.directory.is_dir():
            return []
        out = []
        for copy in sorted(p for p in self.directory.iterdir() if p.suffix == SUFFIX):
            note: dict[str, Any] = {}
            try:
                note = json.loads(copy.with_suffix(".json").read_text())
            except (OSError, ValueError):
                note = {"findings": ["(no readable note beside the copy)"]}
            findings = tuple(str(f) for f in note.get("findings", []))
            at = float(note.get("quarantined_at", 0.0) or 0.0)
            out.append(QuarantinedShard(copy.name.split(".")[0], str(copy), findings, at))
        return out

    def mark_repaired(self, entry: QuarantinedShard, summary: dict[str, Any]) -> Path:
        """Move a repaired copy and its note to ``repaired/`` (kept, never deleted)."""
        copy = Path(entry.path)
        done = self.directory / REPAIRED_DIR
        try:
            done.mkdir(exist_ok=True)
            note = copy.with_suffix(".json")
            record = {"findings": list(entry.findings), "quarantined_at": entry.quarantined_at}
            record["repair"] = summary
            (done / note.name).write_text(json.dumps(record, indent=1))
            note.unlink(missing_ok=True)
            os.rename(copy, done / copy.name)
            fsync_dir(done)
            fsync_dir(self.directory)
        except OSError as exc:
            raise StoreError(f"cannot move repaired copy {copy} aside: {exc}") from None
        return done / copy.name
