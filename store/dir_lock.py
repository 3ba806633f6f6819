"""One store per data directory: an flock on the site directory itself, held while open.

The lock is taken on an open descriptor of ``<data_dir>/<site>/`` (the
directory inode, which cannot be deleted while it holds shards), not on the
existence of a file: deleting ``.lock`` does not release it. ``.lock`` only
tells a human which process holds the directory.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path

from whyte.store.errors import StoreError

__all__ = ["DirectoryLock"]


class DirectoryLock:
    """An exclusive flock on `directory` (created if missing); `release()` or `with`."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.directory, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as exc:
            raise StoreError(f"cannot use data directory {self.directory}: {exc}") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._fd)
            self._fd = -1
            holder = self._holder()
            raise StoreError(
                f"data directory {self.directory} is in use by another store{holder}"
            ) from None
        self._note_holder()

    def _holder(self) -> str:
        with contextlib.suppress(OSError, ValueError):
            pid = int((self.directory / ".lock").read_text().split()[0])
            return f" (pid {pid})"
        return ""

    def _note_holder(self) -> None:
        with contextlib.suppress(OSError):
            (self.directory / ".lock").write_text(f"{os.getpid()}\n")

    @property
    def held(self) -> bool:
        return self._fd >= 0

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> DirectoryLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
