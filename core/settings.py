"""One configuration for every whyte process: TOML file, then environment, then flags.

Every setting of every process is a field of one of the section dataclasses
below, and ``SECTIONS`` is the one table of them. ``load`` always checks the
whole file against that table, whichever process reads it: an unknown section
or key is refused with the nearest valid name, and every value is parsed and
checked by its field's own rule. A setting ``store.data_dir`` is ``[store]
data_dir = ...`` in TOML, ``WHYTE_STORE_DATA_DIR`` in the environment and
``--set store.data_dir=...`` on a command line. ``load`` returns one frozen
``Settings``: each section as an attribute (``settings.store.data_dir``),
``[site]`` resolved as a ``Site`` (its zone a ``ZoneInfo``), and the rules
across sections checked there, once (docs/configuration.md). The documented
settings table is ``markdown_table()`` (checked by ``tests/test_docs.py``).

A new setting is a field of its section, ``setting(default, help, check)``
(a new section is a dataclass, a row of ``SECTIONS`` and a field of
``Settings``), a line in ``deploy/whyte.toml`` and the table regenerated
(``python -c "from whyte.core.settings import markdown_table;
print(markdown_table())"``).

Kept light on purpose (stdlib and ``whyte.core`` only): query peers on
robots import it.
"""

from __future__ import annotations

import difflib
import json
import math
import os
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import Field, dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar
from zoneinfo import ZoneInfo

from whyte.core.errors import WhyteError
from whyte.core.keys import SEGMENT_RULE, is_segment
from whyte.core.timeparse import parse_closed_hours, parse_duration, site_zone

__all__ = [
    "SECTIONS",
    "SETTINGS",
    "BusSettings",
    "ConfigError",
    "IngestSettings",
    "ModelSettings",
    "QuerySettings",
    "Ros2Settings",
    "RouterSettings",
    "Setting",
    "Settings",
    "Site",
    "SiteSettings",
    "StoreSettings",
    "TrainerSettings",
    "add_set_argument",
    "dumps",
    "load",
    "load_for",
    "markdown_table",
    "parse_overrides",
]


class ConfigError(WhyteError, ValueError):
    """A configuration file, variable or flag is missing or malformed."""


T = TypeVar("T")


# -- parsers: environment text (or a TOML value) into the default's type -------------------


def _as_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected true or false, got {value!r}")


def _as_int(value: Any) -> int:
    if isinstance(value, bool):
        raise ValueError(f"expected an integer, got {value!r}")
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    try:
        return int(str(value).strip())
    except ValueError:
        raise ValueError(f"expected an integer, got {value!r}") from None


def _as_float(value: Any) -> float:
    if isinstance(value, bool):
        raise ValueError(f"expected a number, got {value!r}")
    try:
        number = float(value if isinstance(value, int | float) else str(value).strip())
    except ValueError:
        raise ValueError(f"expected a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ValueError(f"expected a finite number, got {value!r}")
    return number


def _as_str(value: Any) -> str:
    if isinstance(value, bool | list | tuple | dict):
        raise ValueError(f"expected a string, got {value!r}")
    return str(value)


def _as_list(value: Any) -> list:
    if isinstance(value, list | tuple):
        return list(value)
    text = str(value).strip()
    if text.startswith("["):
        try:
            items = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"expected a JSON list, got {value!r}: {exc}") from None
        if not isinstance(items, list):
            raise ValueError(f"expected a list, got {value!r}")
        return items
    return [part.strip() for part in text.split(",") if part.strip()]


def _as_bounds(value: Any) -> tuple[float, float, float, float]:
    try:
        items = [_as_float(v) for v in _as_list(value)]
    except ValueError:
        items = []
    if len(items) != 4 or not (items[0] < items[1] and items[2] < items[3]):
        raise ValueError(f"expected [xmin, xmax, ymin, ymax] with min < max, got {value!r}")
    return tuple(items)  # type: ignore[return-value]


def _parser_like(default: Any) -> Callable[[Any], Any]:
    if isinstance(default, bool):
        return _as_bool
    if isinstance(default, int):
        return _as_int
    if isinstance(default, float):
        return _as_float
    if isinstance(default, list):
        return _as_list
    return _as_str


# -- checks: what values make sense ----------------------------------------------------------


@dataclass(frozen=True)
class Check:
    """What values of a setting make sense: `test` raises ValueError("must be ..."), `rule`
    says it in docs/settings.md's table."""

    rule: str
    test: Callable[[Any], None]

    def __call__(self, value: Any) -> None:
        self.test(value)


def _positive(value: float) -> None:
    if not value > 0:
        kind = "integer" if isinstance(value, int) else "number"
        raise ValueError(f"must be a positive {kind}, got {value!r}")


def _not_negative(value: float) -> None:
    if value < 0:
        raise ValueError(f"must be >= 0, got {value!r}")


def one_of(*choices: str) -> Check:
    def test(value: str) -> None:
        if value not in choices:
            raise ValueError(f"must be one of {', '.join(map(repr, choices))}, got {value!r}")

    return Check(" or ".join(f"`{c}`" for c in choices), test)


MAX_NAME_LEN = 128  # the wire formats' limit on site, robot and frame names


def _segment(value: str) -> None:
    """One key segment, usable as a directory name (`keys.is_segment`)."""
    if not is_segment(value):
        raise ValueError(f"must be one key segment: {SEGMENT_RULE}, got {value!r}")
    if len(value) > MAX_NAME_LEN:
        raise ValueError(f"must be at most {MAX_NAME_LEN} characters, got {len(value)}")


def _segment_or_empty(value: str) -> None:
    if value:
        _segment(value)


def _name(value: str) -> None:
    if not 0 < len(value) <= MAX_NAME_LEN:
        raise ValueError(f"must be a non-empty name of at most {MAX_NAME_LEN} characters")


def _path(value: str) -> None:
    if not value.strip():
        raise ValueError("must be a path, got an empty string")


_ENDPOINT = re.compile(r"^[a-z0-9-]+/\S+$")


def _endpoints(value: list) -> None:
    # `<protocol>/<address>` only: zenoh checks the rest when the session opens
    for item in value:
        if not isinstance(item, str) or not _ENDPOINT.match(item):
            raise ValueError(f"must be zenoh endpoints like 'tcp/127.0.0.1:7447', got {item!r}")


def _closed_hours(value: str) -> None:
    if value:
        parse_closed_hours(value)


def _fraction_below_one(value: float) -> None:
    if not 0.0 <= value < 1.0:
        raise ValueError(f"must be a fraction in [0, 1), got {value!r}")


def _hour_or_off(value: int) -> None:
    if not (value == -1 or 0 <= value <= 23):
        raise ValueError(f"must be an hour 0-23 or -1 (off), got {value!r}")


def _at_least_64k(value: int) -> None:
    if value < 65_536:
        raise ValueError(f"must be at least 65536, got {value!r}")


POSITIVE = Check("> 0", _positive)
NOT_NEGATIVE = Check("≥ 0", _not_negative)
SEGMENT = Check("key segment", _segment)
SEGMENT_OR_EMPTY = Check("key segment or empty", _segment_or_empty)
NAME = Check(f"1-{MAX_NAME_LEN} characters", _name)
PATH = Check("non-empty path", _path)
ENDPOINTS = Check("zenoh endpoints", _endpoints)
TIME_ZONE = Check("IANA zone", site_zone)  # raises "unknown time zone ..."
CLOSED_HOURS = Check("`HH:MM-HH:MM` or empty", _closed_hours)
DURATION = Check("duration (`30m`, `1h`)", parse_duration)
HOUR_OR_OFF = Check("0-23 or -1", _hour_or_off)
FRACTION_BELOW_ONE = Check("[0, 1)", _fraction_below_one)


# -- the table ---------------------------------------------------------------------------------


def setting(
    default: T, help: str, check: Check | None = None, parse: Callable[[Any], Any] | None = None
) -> T:
    """A field of a section: its default, its help (docs/settings.md's meaning column), how a TOML
    value or environment text becomes a value (`parse`, by the default's type unless given)
    and which values are valid (`check`)."""
    metadata = {"help": help, "parse": parse or _parser_like(default), "check": check}
    if isinstance(default, list):
        items = list(default)
        return field(default_factory=lambda: list(items), metadata=metadata)  # type: ignore[return-value]
    return field(default=default, metadata=metadata)  # type: ignore[return-value]


class Section:
    """Base of the section dataclasses: every instance holds checked values only."""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            check = f.metadata["check"]
            if check is not None:
                try:
                    check(getattr(self, f.name))
                except ValueError as exc:
                    raise ValueError(f"{f.name} {_reason(exc)}") from None
        self.check()

    def check(self) -> None:
        """Rules across the fields of the section (none by default)."""


@dataclass(frozen=True)
class SiteSettings(Section):
    """`[site]`: the site's name, time zone, area and closed hours."""

    id: str = setting("site1", "Site name: one key segment, e.g. `lincoln`.", SEGMENT)
    tz: str = setting(
        "UTC", "IANA time zone of the site; days and closed hours are local.", TIME_ZONE
    )
    bounds: tuple[float, float, float, float] = setting(
        (-8.0, 10.0, -2.0, 15.0),
        "Site area `[xmin, xmax, ymin, ymax]` in metres; detections outside are rejected.",
        parse=_as_bounds,
    )
    closed: str = setting(
        "",
        "Closed hours `HH:MM-HH:MM` (local) when the building is known to be empty; empty = none.",
        CLOSED_HOURS,
    )
    keys_dir: str = setting(
        "keys",
        "Directory of the signing keys (`<site>.store.key`, `<site>.trainer.key`, 0600, made on "
        "first start) and of the public keys acks and models are verified with "
        "(`<site>.<role>.pub`).",
        PATH,
    )
    signed: bool = setting(
        True,
        "Sign acks (store) and models (trainer) and refuse unsigned or forged ones (robots, "
        "routers, query peers). Off only for a measurement: then anyone on the bus can forge both.",
    )
    state_dir: str = setting(
        "",
        "Directory where routers and query peers remember the highest model version they accepted "
        "per site and area (`<site>.router.versions.json`, `<site>.query.versions.json`), so "
        "that after a restart an older genuine snapshot is refused (no rollback); empty = "
        "remembered in memory only.",
    )
    strict_key_modes: bool = setting(
        True,
        "Refuse to start when `site.keys_dir` or a key file in it is writable by group or others "
        "or not owned by the user running the process (like OpenSSH's StrictModes): whoever can "
        "write there can plant a key and forge acks. False only where the directory is guarded "
        "otherwise.",
    )


@dataclass(frozen=True)
class BusSettings(Section):
    """`[bus]`: how whyte processes reach zenoh."""

    mode: str = setting(
        "client", "zenoh mode of whyte processes: `client` or `peer`.", one_of("client", "peer")
    )
    connect: list[str] = setting(
        ["tcp/127.0.0.1:7447"], "zenoh endpoints to connect to.", ENDPOINTS
    )
    listen: list[str] = setting([], "zenoh endpoints to listen on (routers and peers).", ENDPOINTS)
    zenoh_config: str = setting(
        "", "Path of a zenoh JSON5 config loaded first (then `bus.*` applied); empty = none."
    )
    multicast: bool = setting(False, "zenoh multicast scouting (off: endpoints are explicit).")
    max_message_bytes: int = setting(
        32 * 1024 * 1024,
        "Largest zenoh message a whyte process or router assembles (zenoh's "
        "`transport/link/rx/max_message_size`): bigger ones are dropped by zenoh before they are "
        "reassembled. At least `ingest.max_bytes`; it also bounds a day's shard reply.",
        Check("≥ 65536", _at_least_64k),
    )
    router_wait_s: float = setting(
        0.0,
        "Services (`serve`, `publish`, `ros2`): how long to wait at start for an unreachable "
        "router, retrying with backoff and saying so, seconds; 0 = forever (start in any "
        "order). One-shot commands never wait.",
        NOT_NEGATIVE,
    )


@dataclass(frozen=True)
class RouterSettings(Section):
    """`[router]`: the site's router process."""

    listen: list[str] = setting(
        ["tcp/127.0.0.1:7447"], "Endpoints the local router listens on.", ENDPOINTS
    )
    zenoh_config: str = setting(
        "", "Path of a zenoh JSON5 config the router loads first (e.g. deploy/router.json5)."
    )
    keep_models: bool = setting(
        True, "The router keeps the latest model snapshot per key and answers queries for it."
    )


@dataclass(frozen=True)
class IngestSettings(Section):
    """`[ingest]`: validation limits, dead letters, the ingest service, the robot-side publisher."""

    # validation limits and dead letters (`whyte-ingest serve`)
    max_future_s: float = setting(
        3600.0,
        "Reject detections/coverage stamped more than this many seconds after the ingest clock.",
        NOT_NEGATIVE,
    )
    max_past_s: float = setting(
        400 * 86_400.0,
        "Reject detections/coverage stamped more than this many seconds before the ingest clock.",
        NOT_NEGATIVE,
    )
    max_batch: int = setting(100_000, "Most detections accepted in one batch.", POSITIVE)
    max_bytes: int = setting(4 * 1024 * 1024, "Largest message accepted, in bytes.", POSITIVE)
    max_span_s: float = setting(
        86_400.0, "Longest coverage report (t1 - t0) accepted, seconds.", POSITIVE
    )
    dead_letter_dir: str = setting(
        "dead-letters",
        "Directory of the dead-letter files (rejected messages, raw bytes + reason).",
        PATH,
    )
    dead_letter_max_raw_bytes: int = setting(
        65_536,
        "Raw bytes kept per dead letter (the rest is cut; the original length is recorded).",
        NOT_NEGATIVE,
    )
    dead_letter_max_total_bytes: int = setting(
        256 * 1024 * 1024,
        "Dead-letter bytes one ingest process writes at most; beyond, letters are only counted.",
        NOT_NEGATIVE,
    )
    dedup_size: int = setting(
        16_384,
        "Ingest: (robot, seq, attempt) ids remembered to drop zenoh-level replays.",
        POSITIVE,
    )
    history_samples: int = setting(
        256, "Ingest: history fetched per publisher when it (or ingest) joins late.", POSITIVE
    )
    queue: int = setting(
        256, "Ingest: bounded queue between the zenoh callback and the worker.", POSITIVE
    )
    ident: str = setting(
        "", "Ingest process id in its status key; empty = <host>-<pid>.", SEGMENT_OR_EMPTY
    )
    progress_s: float = setting(
        2.0, "Publisher and ingest: seconds between progress lines.", POSITIVE
    )
    # the robot-side publisher (`whyte-ingest publish`, docs/datapath-bus.md)
    robot: str = setting(
        "robot1", "Robot name of `whyte-ingest publish` (one key segment).", SEGMENT
    )
    frame: str = setting("map", "Frame name written into published detection batches.", NAME)
    batch_size: int = setting(1000, "Publisher: most detections per batch.", POSITIVE)
    batch_age_s: float = setting(
        1.0,
        "Publisher: a batch spans at most this much event time before it is sent (latency).",
        POSITIVE,
    )
    coverage_interval_s: float = setting(
        300.0,
        "Publisher: watched spans are reported in chunks cut at multiples of this (event s).",
        POSITIVE,
    )
    spool_dir: str = setting(
        "spool",
        "Publisher: root of the disk spools (one directory per site and robot below it).",
        PATH,
    )
    spool_max_bytes: int = setting(
        64 * 1024 * 1024,
        "Publisher: unacknowledged bytes kept at most; the publisher waits when full.",
        POSITIVE,
    )
    spool_segment_bytes: int = setting(
        4 * 1024 * 1024, "Publisher: size of one spool segment file.", POSITIVE
    )
    window_bytes: int = setting(
        8 * 1024 * 1024,
        "Publisher: sent but unacknowledged bytes at most (flow control; the rest waits in the "
        "spool).",
        POSITIVE,
    )
    spool_fsync: bool = setting(
        True,
        "Publisher: fsync the spool after each message (off: survives a process kill, not a "
        "power cut).",
    )
    retransmit_s: float = setting(
        5.0,
        "Publisher: resend a spooled message unacknowledged this long (doubling, up to 16x).",
        POSITIVE,
    )
    cache_samples: int = setting(
        256, "Publisher: advanced-publisher cache (samples per key).", POSITIVE
    )
    ack_timeout_s: float = setting(
        120.0,
        "Publisher: after the last message, wait this long for acks before exiting 1; "
        "negative = forever.",
    )


_ROS_TYPE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*/msg/[A-Za-z][A-Za-z0-9_]*$")


def _ros_topic(value: str) -> None:
    name = value.strip("/")
    if not name or "//" in name or any(c in name for c in "*$?# "):
        raise ValueError(f"must be a ROS topic name such as /people, got {value!r}")


def _ros_type(value: str) -> None:
    if not _ROS_TYPE.match(value):
        raise ValueError(f"must be a ROS message type pkg/msg/Name, got {value!r}")


ROS_TOPIC = Check("ROS topic", _ros_topic)
ROS_TYPE = Check("pkg/msg/Name", _ros_type)


@dataclass(frozen=True)
class Ros2Settings(Section):
    """`[ros2]`: `whyte-ingest ros2`, live detections from a ROS 2 robot's rmw_zenoh bus."""

    topic: str = setting("/people", "ROS 2 ingest: topic of the people detections.", ROS_TOPIC)
    type: str = setting(
        "people_msgs/msg/People",
        "ROS 2 ingest: message type expected on the topic (others are dead-lettered).",
        ROS_TYPE,
    )
    domain: int = setting(
        0, "ROS 2 ingest: ROS domain id (the first segment of rmw_zenoh keys).", NOT_NEGATIVE
    )
    frame: str = setting(
        "map", "ROS 2 ingest: frame detections must be in (others dead-lettered).", NAME
    )
    time: str = setting(
        "header",
        "ROS 2 ingest: detection time, `header` stamp or `receive` time.",
        one_of("header", "receive"),
    )
    queue: int = setting(
        65_536, "ROS 2 ingest: bounded queue between the zenoh callback and decoding.", POSITIVE
    )
    flush_timeout_s: float = setting(
        10.0,
        "ROS 2 ingest: on stop, wait this long for acks of the last messages (then exit 1).",
        NOT_NEGATIVE,
    )


@dataclass(frozen=True)
class StoreSettings(Section):
    """`[store]`: the shards on disk and the store service."""

    data_dir: str = setting(
        "data", "Directory of the shards (`<data_dir>/<site>/<YYYY-MM-DD>.shard`).", PATH
    )
    sync_every_records: int = setting(
        500,
        "Flush and fsync after this many appended records (a record = one message part).",
        POSITIVE,
    )
    sync_every_bytes: int = setting(
        16 * 1024 * 1024, "Flush and fsync when this many bytes are buffered.", POSITIVE
    )
    sync_every_s: float = setting(
        0.2,
        "Flush and fsync when the oldest buffered record is this old (seconds; 0 = at once).",
        NOT_NEGATIVE,
    )
    fsync: bool = setting(
        True, "fsync shard files on flush (off: data survives a process kill, not a power cut)."
    )
    close_grace_s: float = setting(
        3600.0,
        "A day closes when the site's watermark (see store.close_quorum) passes its local end "
        "by this many seconds.",
        NOT_NEGATIVE,
    )
    close_quorum: float = setting(
        0.5,
        "A day closes on event time only when more than this fraction of the robots have moved "
        "past it (each robot's watermark ignores its single latest message).",
        FRACTION_BELOW_ONE,
    )
    close_idle_s: float = setting(
        3600.0,
        "A day whose end + grace is past in wall time also closes when no record for it "
        "arrived for this many seconds (the last day of a replay, robots gone).",
        NOT_NEGATIVE,
    )
    # `whyte-store serve` on the bus (docs/datapath-bus.md)
    queue: int = setting(
        512,
        "Serve: bounded queue between the zenoh callback and the writer (messages).",
        POSITIVE,
    )
    ack_repeat_s: float = setting(
        2.0,
        "Serve: every robot's ack is republished this often (restarted robots learn their state).",
        POSITIVE,
    )
    progress_s: float = setting(5.0, "Serve: seconds between progress lines on stderr.", POSITIVE)
    ident: str = setting(
        "", "Store process id in its status key; empty = <host>-<pid>.", SEGMENT_OR_EMPTY
    )
    error_exit_s: float = setting(
        30.0,
        "Serve: exit 1 when shard writes keep failing this long (a restart recovers).",
        POSITIVE,
    )
    dead_letter_dir: str = setting(
        "store-dead-letters",
        "Serve: dead-letter files of messages the store's re-validation refused.",
        PATH,
    )


@dataclass(frozen=True)
class TrainerSettings(Section):
    """`[trainer]`: when the trainer refits, on which days, and what it publishes."""

    area: str = setting(
        "main", "Area name of the published model (`whyte/<site>/models/<area>`).", SEGMENT
    )
    days: int = setting(
        14,
        "Train on the N closed days before the newest, score that model and the "
        "current one on the newest, and publish it refitted with the newest too.",
        POSITIVE,
    )
    on_day_closed: bool = setting(
        True,
        "Retrain when the store closes a day (event time: replays at any speed exercise it).",
    )
    retrain_hour: int = setting(
        -1,
        "Also retrain every night at this local hour (0-23) by the wall clock; -1 = off.",
        HOUR_OR_OFF,
    )
    publish_if: str = setting(
        "not-worse",
        "`not-worse`: publish only if the holdout RMSD is not worse than the current model's; "
        "`always`.",
        one_of("not-worse", "always"),
    )
    tolerance: float = setting(
        0.0, "Relative slack for `not-worse` (0.05 = publish if at most 5 % worse).", NOT_NEGATIVE
    )
    snapshot_dir: str = setting(
        "var/whyte/snapshots",
        "Directory that keeps every published snapshot (`<area>/v000001.whyte`, ...).",
        PATH,
    )
    source: str = setting(
        "bus",
        "Where the daily shards come from: `bus` (the store's queryable, any machine) or `local` "
        "(read the shard files under `store.data_dir`).",
        one_of("bus", "local"),
    )


@dataclass(frozen=True)
class ModelSettings(Section):
    """`[model]`: the fit's options. `whyte.trainer.fit.FitOptions` takes its defaults from
    these; `whyte.trainer.settings.fit_options` converts."""

    clusters: int = setting(
        3, "Clusters of the mixture; 0 = choose on held-out days.", NOT_NEGATIVE
    )
    min_period_s: float = setting(4 * 3600.0, "Shortest candidate period, seconds.", POSITIVE)
    max_period_s: float = setting(
        14 * 86_400.0, "Longest candidate period T_max, seconds.", POSITIVE
    )
    max_periods: int = setting(4, "Most periods the search may add.", NOT_NEGATIVE)
    disc_diameter_m: float = setting(
        0.5,
        "Each detection stands for a disc of this diameter (metres); 0 = a point.",
        NOT_NEGATIVE,
    )
    init: str = setting(
        "poisson",
        "Mixture seeding: `poisson` (paper's Algorithm 1) or `kmeans++`.",
        one_of("poisson", "kmeans++"),
    )
    cell_m: float = setting(0.5, "Basic volume: cell side in metres (volumes, RMSD).", POSITIVE)
    bin_s: float = setting(
        1800.0, "Basic volume: time bin in seconds (volumes, RMSD, spectrum).", POSITIVE
    )
    seed: int = setting(0, "Random seed of the fit (subsampling, seeding).", NOT_NEGATIVE)
    select: bool = setting(
        True,
        "Choose clusters, periods, smoothing floor and Poisson refinement on held-out days "
        "(forward validation); false = the fixed clusters and the period search.",
    )
    select_budget_s: float = setting(120.0, "Wall-time bound of that selection, s.", POSITIVE)

    def check(self) -> None:
        if self.min_period_s > self.max_period_s:
            raise ValueError(
                f"min_period_s ({self.min_period_s:g}) must not exceed max_period_s "
                f"({self.max_period_s:g})"
            )


@dataclass(frozen=True)
class QuerySettings(Section):
    """`[query]`: defaults of query peers and `whyte-query`."""

    area: str = setting(
        "main", "Area of the site whose model query peers follow (one key segment).", SEGMENT
    )
    timeout: float = setting(
        5.0,
        "Seconds `whyte-query` waits for a model snapshot from the bus before giving up.",
        POSITIVE,
    )
    radius_m: float = setting(
        1.0,
        "Default half-side (metres) of the square around (X, Y) used by `at` and `best-time`.",
        POSITIVE,
    )
    cell_m: float = setting(0.5, "Default cell size (metres) of `whyte-query map`.", POSITIVE)
    step: str = setting(
        "15m", "Default step between candidate start times of `best-time`.", DURATION
    )


# The one table: every section of the config file, in the order the docs list them.
SECTIONS: dict[str, type[Section]] = {
    "site": SiteSettings,
    "bus": BusSettings,
    "router": RouterSettings,
    "ingest": IngestSettings,
    "ros2": Ros2Settings,
    "store": StoreSettings,
    "trainer": TrainerSettings,
    "model": ModelSettings,
    "query": QuerySettings,
}


@dataclass(frozen=True)
class Setting:
    """One row of the table: `section.key`, its default, help, parser and check."""

    name: str
    default: Any
    help: str
    parse: Callable[[Any], Any]
    check: Check | None

    @property
    def env(self) -> str:
        return "WHYTE_" + self.name.upper().replace(".", "_")

    @property
    def rule(self) -> str:
        """The valid values in words (docs/settings.md's table)."""
        kind = _KINDS.get(self.parse, "text")
        if self.check is None:
            return kind
        return (
            f"{kind} {self.check.rule}" if self.parse in (_as_int, _as_float) else self.check.rule
        )

    def value(self, raw: Any, origin: str) -> Any:
        """`raw` (TOML value or environment text) parsed and checked; ConfigError naming
        `origin` and the setting otherwise."""
        try:
            value = self.parse(raw)
            if self.check is not None:
                self.check(value)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{origin}: {self.name} {_reason(exc)}") from None
        return value


_KINDS: dict[Callable[[Any], Any], str] = {
    _as_bool: "`true` or `false`",
    _as_int: "integer",
    _as_float: "number",
    _as_bounds: "4 numbers, min < max",
}


def _reason(exc: Exception) -> str:
    text = str(exc)
    return text if text.startswith("must ") else f"is invalid: {text}"


def _default(f: Field) -> Any:
    return f.default_factory() if callable(f.default_factory) else f.default  # type: ignore[misc]


SETTINGS: dict[str, Setting] = {
    f"{section}.{f.name}": Setting(
        f"{section}.{f.name}",
        _default(f),
        f.metadata["help"],
        f.metadata["parse"],
        f.metadata["check"],
    )
    for section, cls in SECTIONS.items()
    for f in fields(cls)  # type: ignore[arg-type]
}


def _unknown(kind: str, what: str, known: list[str]) -> str:
    close = difflib.get_close_matches(what, known, n=1)
    if kind == "section":
        hint = f"; did you mean [{close[0]}]?" if close else ""
        return f"unknown section [{what}]{hint} (known: {', '.join(SECTIONS)})"
    return f"unknown setting {what!r}" + (f"; did you mean {close[0]!r}?" if close else "")


# -- resolved settings -------------------------------------------------------------------------


@dataclass(frozen=True)
class Site:
    """The `[site]` section resolved: the site's id, its zone as a `ZoneInfo`, its area, its
    closed hours and its signing keys."""

    id: str
    zone: ZoneInfo
    bounds: tuple[float, float, float, float]
    closed: str  # `HH:MM-HH:MM` local, or "" (none)
    keys_dir: Path
    signed: bool
    state_dir: Path | None = None  # None: versions accepted are remembered in memory only
    strict_key_modes: bool = True

    @classmethod
    def from_section(cls, section: SiteSettings) -> Site:
        """The checked section as a Site (its zone name was checked by `TIME_ZONE`)."""
        return cls(
            section.id,
            ZoneInfo(section.tz),
            section.bounds,
            section.closed,
            Path(section.keys_dir),
            section.signed,
            Path(section.state_dir) if section.state_dir else None,
            section.strict_key_modes,
        )

    @property
    def closed_hours(self) -> tuple[float, float] | None:
        """The closed hours as (start, end) local hours, None when the site has none."""
        return parse_closed_hours(self.closed) if self.closed else None


@dataclass(frozen=True)
class Settings:
    """Resolved settings: every section as its frozen dataclass (`settings.store.data_dir`),
    `[site]` as a `Site`; the rules across sections are checked here, once."""

    site: Site
    bus: BusSettings
    router: RouterSettings
    ingest: IngestSettings
    ros2: Ros2Settings
    store: StoreSettings
    trainer: TrainerSettings
    model: ModelSettings
    query: QuerySettings
    source: str = "defaults"  # the file they were read from

    def __post_init__(self) -> None:
        # zenoh would drop, unseen, messages ingest is meant to accept
        if self.ingest.max_bytes > self.bus.max_message_bytes:
            raise ConfigError(
                f"settings: ingest.max_bytes ({self.ingest.max_bytes}) must not exceed "
                f"bus.max_message_bytes ({self.bus.max_message_bytes})"
            )


def _parsed(raw: Mapping[str, Any], origin: str) -> dict[str, Any]:
    values = {}
    for name, value in raw.items():
        if name not in SETTINGS:
            raise ConfigError(f"{origin}: {_unknown('setting', name, list(SETTINGS))}")
        values[name] = SETTINGS[name].value(value, origin)
    return values


def _build(*layers: Mapping[str, Any], source: str = "defaults") -> Settings:
    """The settings from `section.key` values (later layers win)."""
    merged: dict[str, dict[str, Any]] = {section: {} for section in SECTIONS}
    for layer in layers:
        for name, value in layer.items():
            section, _, key = name.partition(".")
            merged[section][key] = value
    built = {}
    for section, cls in SECTIONS.items():
        try:
            built[section] = cls(**merged[section])
        except ValueError as exc:  # a rule across fields (each value was checked already)
            raise ConfigError(f"settings [{section}]: {exc}") from None
    site = Site.from_section(built.pop("site"))  # type: ignore[arg-type]
    return Settings(site, **built, source=source)  # type: ignore[arg-type]


SET_HELP = "override a setting, e.g. store.fsync=false (repeatable; after the file and WHYTE_*)"


def add_set_argument(parser: Any, **extra: Any) -> None:
    """`--set SECTION.KEY=VALUE`, on every command that reads a config (`extra`: e.g. a
    shared group's ``default=argparse.SUPPRESS``)."""
    parser.add_argument(
        "--set", action="append", metavar="SECTION.KEY=VALUE", help=SET_HELP, **extra
    )


def load_for(args: Any, flags: Mapping[str, Any] | None = None) -> Settings:
    """The settings of a command: its ``--config`` file, its ``--set`` flags on top, then the
    `flags` that stand for a setting (``{"site.id": args.site}``; None values skipped)."""
    given = {name: value for name, value in (flags or {}).items() if value is not None}
    overrides = {**parse_overrides(getattr(args, "set", None)), **given}
    return load(getattr(args, "config", None), overrides=overrides)


def parse_overrides(items: list[str] | tuple[str, ...] | None) -> dict[str, str]:
    """`--set section.key=value` flags as overrides for `load`."""
    overrides = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set expects section.key=value, got {item!r}")
        overrides[key.strip()] = value
    return overrides


def load(
    path: str | Path | None = None,
    environ: Mapping[str, str] | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> Settings:
    """Defaults, then the TOML file at `path`, then WHYTE_* variables, then overrides; every
    section and value checked against the table. Variables that name no setting are left
    alone (other tools share the prefix, e.g. WHYTE_ROUTER_ARGS of the systemd units)."""
    environ = os.environ if environ is None else environ
    from_file = _read_toml(Path(path)) if path else {}
    from_env = {
        name: s.value(environ[s.env], f"environment {s.env}")
        for name, s in SETTINGS.items()
        if s.env in environ
    }
    from_flags = _parsed(overrides or {}, "command line")
    return _build(from_file, from_env, from_flags, source=str(path) if path else "defaults")


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        document = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read config {path}: {exc}") from None
    raw = {}
    for section, table in document.items():
        if section not in SECTIONS:
            raise ConfigError(f"{path}: {_unknown('section', section, list(SECTIONS))}")
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: top-level key {section!r} must be a [section]")
        for key, value in table.items():
            raw[f"{section}.{key}"] = value
    return _parsed(raw, str(path))


# -- writers: a TOML file for tools, docs/settings.md's table ---------------------------------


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
        return _toml_string(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, int | float):
        return repr(value)
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


_TOML_ESCAPES = {
    '"': '\\"',
    "\\": "\\\\",
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
}


def _toml_string(text: str) -> str:
    """A TOML basic string: quotes, backslashes and control characters escaped, every other
    character as itself (JSON's surrogate pairs, `\\ud83d\\ude00`, are not TOML)."""
    if any("\ud800" <= c <= "\udfff" for c in text):
        raise ValueError(f"cannot write a lone surrogate to TOML: {text!r}")
    escaped = "".join(
        _TOML_ESCAPES.get(c) or (f"\\u{ord(c):04x}" if c < " " or c == "\x7f" else c) for c in text
    )
    return f'"{escaped}"'


def markdown_table() -> str:
    """docs/settings.md's settings table: every setting, its default as TOML, the valid values,
    its variable and help."""
    rows = ["| setting | default | valid | environment | meaning |", "|---|---|---|---|---|"]
    rows += [
        f"| `{s.name}` | `{_toml_value(s.default)}` | {s.rule} | `{s.env}` | {s.help} |"
        for s in SETTINGS.values()
    ]
    return "\n".join(rows)
