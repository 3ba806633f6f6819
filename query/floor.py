"""The highest model version accepted per key, remembered on disk: snapshots never roll back.

A router or query peer that restarts would otherwise take any genuine,
signed snapshot as its first, however old: an attacker who kept the archived
``v000001.whyte`` and its ``.sig`` could put it after a restart and have it
served (TUF's rollback attack). A `VersionFloor` holds, per model key, the
highest version its process ever accepted, and `admits` only that version or
a newer one; with a path it survives restarts (``site.state_dir``).

The file is JSON ``{"schema": "whyte/floor/1", "versions": {key: version}}``,
rewritten atomically (fsynced, renamed) each time a floor rises; a file that
does not read as one is refused (`ConfigError`), never taken for "no floor".
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

from whyte.core.settings import ConfigError, Site

__all__ = ["FLOOR_SCHEMA", "VersionFloor"]

FLOOR_SCHEMA = "whyte/floor/1"
_MAX_FILE_BYTES = 1 << 20  # one line per model key: far below this


class VersionFloor:
    """Per model key, the highest version accepted; thread-safe. `path` None: memory only."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        self._lock = threading.Lock()
        self._versions: dict[str, int] = {} if self.path is None else _read(self.path)

    @classmethod
    def for_site(cls, site: Site, who: str) -> VersionFloor:
        """The floor of process kind `who` (``router``, ``query``) in ``site.state_dir``."""
        if site.state_dir is None:
            return cls(None)
        return cls(site.state_dir / f"{site.id}.{who}.versions.json")

    def floor(self, key: str) -> int | None:
        with self._lock:
            return self._versions.get(key)

    def admits(self, key: str, version: int) -> bool:
        """Whether `version` is at least the highest accepted on `key` (the same one may
        come again: a trainer republishes it after a restart)."""
        held = self.floor(key)
        return held is None or version >= held

    def raise_to(self, key: str, version: int) -> None:
        """Remember `version` as accepted on `key` (durably before returning, with a path)."""
        with self._lock:
            if self._versions.get(key, -1) >= version:
                return
            self._versions[key] = version
            if self.path is not None:
                _write(self.path, dict(self._versions))


def _read(path: Path) -> dict[str, int]:
    try:
        if path.stat().st_size > _MAX_FILE_BYTES:
            raise ConfigError(f"version floor {path} is over {_MAX_FILE_BYTES} bytes")
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ConfigError(f"cannot read the version floor {path}: {exc}") from None
    versions = doc.get("versions") if isinstance(doc, dict) else None
    if not (
        isinstance(versions, dict)
        and doc.get("schema") == FLOOR_SCHEMA
        and all(isinstance(k, str) and type(v) is int and v >= 0 for k, v in versions.items())
    ):
        raise ConfigError(f"{path} is not a {FLOOR_SCHEMA} file; move it aside to start afresh")
    return dict(versions)


def _write(path: Path, versions: dict[str, int]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp")
    with open(temporary, "w", encoding="utf-8") as handle:
        json.dump({"schema": FLOOR_SCHEMA, "versions": versions}, handle, sort_keys=True)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)
