"""One configuration for every whyte process: TOML file, then environment, then flags.

Each package registers the settings it reads (``register``) in its own
``settings`` module; this module holds the registry, the loader and the
settings every process shares (site, bus). A setting ``store.data_dir`` is
``[store] data_dir = ...`` in TOML and ``WHYTE_STORE_DATA_DIR`` in the
environment. ``tests/test_docs.py`` checks that the README documents each one.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration file, variable or flag is missing or malformed."""


@dataclass(frozen=True)
class Setting:
    name: str  # "section.key"
    default: Any
    help: str
    parse: Callable[[Any], Any] = lambda v: v

    @property
    def env(self) -> str:
        return "WHYTE_" + self.name.upper().replace(".", "_")


REGISTRY: dict[str, Setting] = {}

# Sections of the one config file, each owned by the package that registers its
# settings. A process checks the sections it has registered strictly and skips
# the others (their owner checks them), so every process can read the same file.
SECTIONS = ("site", "bus", "router", "ingest", "store", "trainer", "model", "query")


def register(name: str, default: Any, help: str, parse: Callable[[Any], Any] | None = None) -> None:
    if parse is None:
        parse = _parser_like(default)
    REGISTRY[name] = Setting(name, default, help, parse)


def _parser_like(default: Any) -> Callable[[Any], Any]:
    """Parse environment text (or TOML values) into the default's type."""
    if isinstance(default, bool):
        return _as_bool
    if isinstance(default, int):
        return int
    if isinstance(default, float):
        return float
    if isinstance(default, list | tuple):
        return _as_list
    return str


def _as_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected true or false, got {value!r}")


def _as_list(value: Any) -> list:
    if isinstance(value, list | tuple):
        return list(value)
    text = str(value).strip()
    if text.startswith("["):
        return list(json.loads(text))
    return [part.strip() for part in text.split(",") if part.strip()]


def _as_bounds(value: Any) -> tuple[float, float, float, float]:
    items = [float(v) for v in _as_list(value)]
    if len(items) != 4 or not (items[0] < items[1] and items[2] < items[3]):
        raise ValueError(f"expected [xmin, xmax, ymin, ymax] with min < max, got {value!r}")
    return tuple(items)  # type: ignore[return-value]


register("site.id", "site1", "Site name: one key segment, e.g. `lincoln`.")
register("site.tz", "UTC", "IANA time zone of the site; days and closed hours are local.")
register(
    "site.bounds",
    [-8.0, 10.0, -2.0, 15.0],
    "Site area `[xmin, xmax, ymin, ymax]` in metres; detections outside are rejected.",
    _as_bounds,
)
register(
    "site.closed",
    "",
    "Closed hours `HH:MM-HH:MM` (local) when the building is known to be empty; empty = none.",
)
register("bus.mode", "client", "zenoh mode of whyte processes: `client` or `peer`.")
register("bus.connect", ["tcp/127.0.0.1:7447"], "zenoh endpoints to connect to.")
register("bus.listen", [], "zenoh endpoints to listen on (routers and peers).")
register(
    "bus.zenoh_config",
    "",
    "Path of a zenoh JSON5 config loaded first (then `bus.*` applied); empty = none.",
)
register("bus.multicast", False, "zenoh multicast scouting (off: endpoints are explicit).")


class Config(Mapping[str, Any]):
    """Resolved settings: a read-only mapping from setting name to value."""

    def __init__(self, values: dict[str, Any], source: str = "defaults") -> None:
        self._values = values
        self.source = source

    def __getitem__(self, name: str) -> Any:
        if name not in self._values:
            raise KeyError(f"unknown setting {name!r}")
        return self._values[name]

    def __iter__(self):
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def with_overrides(self, overrides: Mapping[str, Any]) -> Config:
        values = dict(self._values)
        for name, raw in overrides.items():
            values[name] = _parse(name, raw, "override")
        return Config(values, self.source)


def _parse(name: str, raw: Any, origin: str) -> Any:
    setting = REGISTRY.get(name)
    if setting is None:
        raise ConfigError(f"{origin}: unknown setting {name!r}")
    try:
        return setting.parse(raw)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{origin}: setting {name}: {exc}") from None


def parse_overrides(items: list[str] | tuple[str, ...] | None) -> dict[str, str]:
    """`--set section.key=value` flags as overrides for `load`."""
    overrides = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set expects section.key=value, got {item!r}")
        overrides[name.strip()] = value
    return overrides


def load(
    path: str | Path | None = None,
    environ: Mapping[str, str] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> Config:
    """Defaults, then the TOML file at `path`, then WHYTE_* variables, then overrides."""
    environ = os.environ if environ is None else environ
    values = {name: s.parse(s.default) for name, s in REGISTRY.items()}
    source = "defaults"
    if path:
        values.update(_read_toml(Path(path)))
        source = str(path)
    for name, setting in REGISTRY.items():
        if setting.env in environ:
            values[name] = _parse(name, environ[setting.env], f"environment {setting.env}")
    return Config(values, source).with_overrides(overrides or {})


def dumps(sections: Mapping[str, Mapping[str, Any]], header: str = "") -> str:
    """A whyte TOML file of `sections` (strings, numbers, booleans and lists), for tools
    that write configs; `load` reads it back."""
    lines = [f"# {line}" for line in header.splitlines()]
    for section, values in sections.items():
        lines.append(f"\n[{section}]" if lines else f"[{section}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in values.items()]
    return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string is a JSON string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, int | float):
        return repr(value)
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        document = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read config {path}: {exc}") from None
    values = {}
    for section, table in document.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: top-level key {section!r} must be a [section]")
        if section not in SECTIONS:
            raise ConfigError(f"{path}: unknown section [{section}]; known: {', '.join(SECTIONS)}")
        owned = any(name.startswith(section + ".") for name in REGISTRY)
        for key, raw in table.items():
            name = f"{section}.{key}"
            if owned or name in REGISTRY:
                values[name] = _parse(name, raw, str(path))
    return values
