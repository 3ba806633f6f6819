"""Help text from docstrings: the docs' markup (``code``, `code`) stripped for a terminal."""

from __future__ import annotations

import re

_MARKUP = re.compile(r"``(.+?)``|`(.+?)`")


def plain(text: str) -> str:
    """``python -m x`` and `whyte-store` become python -m x and whyte-store."""
    return _MARKUP.sub(lambda m: m.group(1) or m.group(2), text)


def summary(doc: str | None) -> str:
    """The first line of a module docstring, plain."""
    return plain((doc or "").strip().split("\n")[0])


def body(doc: str | None) -> str:
    """A module docstring after its first line and the blank line, plain."""
    parts = (doc or "").strip().split("\n", 2)
    return plain(parts[2]) if len(parts) > 2 else ""
