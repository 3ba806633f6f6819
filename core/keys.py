"""Every zenoh key expression whyte uses, in one place (tabled in docs/design.md).

Layout: ``whyte/<site>/<role>/...``. A site is one zenoh key space prefix so
that a fleet can share a router mesh and still keep sites apart; a robot
speaks only under ``whyte/<site>/robots/<robot>/`` so that access control can
be one rule per robot.
"""

from __future__ import annotations

import re

ROOT = "whyte"
_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]+$")


SEGMENT_RULE = "letters, digits, '_', '-' or '.' (not '.' or '..')"


def is_segment(value: object) -> bool:
    """One plain key segment. Names are also directory names (``<data_dir>/<site>``,
    ``<spool_dir>/<site>/<robot>``, ``<snapshot_dir>/<area>``): ``.`` and ``..`` are not."""
    return isinstance(value, str) and bool(_SEGMENT.fullmatch(value)) and value not in (".", "..")


def check_segment(value: str, what: str) -> str:
    """A site, robot or area name must be one plain key segment."""
    if not is_segment(value):
        raise ValueError(f"{what} must be {SEGMENT_RULE}, got {value!r}")
    return value


def robot_prefix(site: str, robot: str) -> str:
    return f"{ROOT}/{check_segment(site, 'site')}/robots/{check_segment(robot, 'robot')}"


def detections(site: str, robot: str) -> str:
    """Detection batches published by one robot."""
    return f"{robot_prefix(site, robot)}/detections"


def coverage(site: str, robot: str) -> str:
    """Observation-coverage reports published by one robot."""
    return f"{robot_prefix(site, robot)}/coverage"


def alive(site: str, robot: str) -> str:
    """Liveliness token of a robot publisher."""
    return f"{robot_prefix(site, robot)}/alive"


def all_robots(site: str, leaf: str) -> str:
    """Key expression matching one leaf (detections, coverage, alive) of every robot."""
    return f"{ROOT}/{check_segment(site, 'site')}/robots/*/{leaf}"


def valid(site: str, robot: str, leaf: str) -> str:
    """Validated data forwarded by ingest to the store (leaf: detections or coverage)."""
    return f"{ROOT}/{check_segment(site, 'site')}/valid/{check_segment(robot, 'robot')}/{leaf}"


def all_valid(site: str) -> str:
    return f"{ROOT}/{check_segment(site, 'site')}/valid/*/*"


def ack(site: str, robot: str) -> str:
    """The store's acknowledgement of what it has durably stored for one robot."""
    return f"{ROOT}/{check_segment(site, 'site')}/acks/{check_segment(robot, 'robot')}"


def day_closed(site: str, day: str) -> str:
    """Published by the store when event time passes the end of a day (YYYY-MM-DD)."""
    return f"{ROOT}/{check_segment(site, 'site')}/days/{day}/closed"


def all_days_closed(site: str) -> str:
    return f"{ROOT}/{check_segment(site, 'site')}/days/*/closed"


def shards(site: str) -> str:
    """The store's queryable: the shard list (``.../shards``) or one day (``.../shards/<day>``)."""
    return f"{ROOT}/{check_segment(site, 'site')}/shards"


def model(site: str, area: str = "main") -> str:
    """Model snapshots of one area of a site."""
    return f"{ROOT}/{check_segment(site, 'site')}/models/{check_segment(area, 'area')}"


def all_models(site: str = "*") -> str:
    return f"{ROOT}/{site}/models/*"


def status(site: str, process: str, ident: str) -> str:
    """Health and counters queryable of one process."""
    return (
        f"{ROOT}/{check_segment(site, 'site')}/status/{check_segment(process, 'process')}/"
        f"{check_segment(ident, 'process id')}"
    )


def all_status(site: str) -> str:
    return f"{ROOT}/{check_segment(site, 'site')}/status/**"
