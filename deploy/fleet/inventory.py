"""The fleet inventory: sites, their routers, robots and services (pure, no I/O but parsing).

One TOML file (``deploy/fleet.example.toml``) is the single source of every
security artefact ``whyte-fleet generate`` writes: certificates, passwords,
router and client zenoh configs and the access-control rules. This module
only parses and checks it; `deploy.fleet.acl` turns it into configs as data.

Names are identities: a robot or service name is its certificate common name,
its zenoh user name and (for robots) its key segment, so every name is unique
across the whole fleet (one CA signs them all: a robot of site A must not be
mistaken for a robot of site B).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from whyte.core.errors import WhyteError
from whyte.core.keys import check_segment
from whyte.core.settings import SETTINGS, ConfigError

ROLES = ("store", "ingest", "trainer", "query")
TOPOLOGIES = ("mesh", "hub")
ALL = "*"


class InventoryError(WhyteError, ValueError):
    """The inventory is malformed: unknown role, duplicate name, invalid name, bad link."""


@dataclass(frozen=True)
class Service:
    name: str
    role: str  # one of ROLES


@dataclass(frozen=True)
class Site:
    id: str
    host: str  # the router's address as robots and services reach it
    port: int
    listen_host: str  # the address the router binds (default: host)
    tz: str
    bounds: tuple[float, float, float, float]
    robots: tuple[str, ...]
    services: tuple[Service, ...]
    share_detections_with: tuple[str, ...]  # sites whose store/trainer may read this site's data
    read_models_of: tuple[str, ...]  # sites whose models this site's robots and users read

    @property
    def router_name(self) -> str:
        """The router's identity (certificate CN and user name on router links)."""
        return f"router-{self.id}"


@dataclass(frozen=True)
class Inventory:
    name: str
    topology: str
    hub: str
    cert_days: int
    sites: tuple[Site, ...]
    site_index: dict[str, Site] = field(compare=False, repr=False)

    def site(self, site_id: str) -> Site:
        return self.site_index[site_id]

    def links(self) -> tuple[tuple[str, str], ...]:
        """Router links as (connecting site, listening site) pairs."""
        ids = [s.id for s in self.sites]
        if self.topology == "hub":
            return tuple((s, self.hub) for s in ids if s != self.hub)
        return tuple((ids[j], ids[i]) for i in range(len(ids)) for j in range(i + 1, len(ids)))

    def neighbours(self, site_id: str) -> tuple[str, ...]:
        out = [b for a, b in self.links() if a == site_id]
        out += [a for a, b in self.links() if b == site_id]
        return tuple(out)

    def path(self, src: str, dst: str) -> tuple[str, ...]:
        """Sites a message crosses from `src` to `dst` (zenoh routes over the direct link)."""
        if src == dst:
            return (src,)
        if dst in self.neighbours(src):
            return (src, dst)
        return (src, self.hub, dst)  # hub topology: spoke to spoke through the hub


def load(path: str | Path) -> Inventory:
    """Parse and check an inventory file; InventoryError with one clear line on any problem."""
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise InventoryError(f"cannot read inventory {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InventoryError(f"inventory {path} is not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:  # a binary file: tomllib decodes before it parses
        raise InventoryError(
            f"inventory {path} is not UTF-8 text (byte {exc.start}): not a TOML file"
        ) from None
    return parse(data)


def parse(data: dict[str, Any]) -> Inventory:
    fleet = _table(data.get("fleet", {}), "[fleet]")
    _known(data, {"fleet", "site"}, "the inventory")
    _known(fleet, {"name", "topology", "hub", "cert_days"}, "[fleet]")
    raw_sites = data.get("site", [])
    if not isinstance(raw_sites, list) or not raw_sites:
        raise InventoryError("the inventory needs at least one [[site]]")
    sites = tuple(_site(_table(s, "[[site]]"), i) for i, s in enumerate(raw_sites))
    inventory = Inventory(
        name=_name(fleet.get("name", "whyte"), "fleet.name"),
        topology=_choice(fleet.get("topology", "mesh"), TOPOLOGIES, "fleet.topology"),
        hub=str(fleet.get("hub", "")),
        cert_days=_int(fleet.get("cert_days", 825), "fleet.cert_days", 1, 36500),
        sites=sites,
        site_index={s.id: s for s in sites},
    )
    _check_fleet(inventory)
    return inventory


def _site(raw: dict[str, Any], index: int) -> Site:
    where = f"site #{index + 1}"
    _known(
        raw,
        {
            "id",
            "router",
            "listen",
            "tz",
            "bounds",
            "robots",
            "service",
            "share_detections_with",
            "read_models_of",
        },
        where,
    )
    site_id = _name(raw.get("id"), f"{where} id")
    where = f"site {site_id}"
    host, port = _endpoint(raw.get("router"), f"{where} router")
    listen_host = _endpoint(raw["listen"], f"{where} listen")[0] if "listen" in raw else host
    services = tuple(
        _service(_table(s, f"{where} [[site.service]]"), where)
        for s in _list(raw.get("service", []), f"{where} service")
    )
    return Site(
        id=site_id,
        host=host,
        port=port,
        listen_host=listen_host,
        tz=_setting("site.tz", raw.get("tz"), where),
        bounds=_setting("site.bounds", raw.get("bounds"), where),
        robots=tuple(
            _name(r, f"{where} robot") for r in _list(raw.get("robots", []), f"{where} robots")
        ),
        services=services,
        share_detections_with=tuple(
            str(s)
            for s in _list(raw.get("share_detections_with", []), f"{where} share_detections_with")
        ),
        read_models_of=tuple(
            str(s) for s in _list(raw.get("read_models_of", [ALL]), f"{where} read_models_of")
        ),
    )


def _service(raw: dict[str, Any], where: str) -> Service:
    _known(raw, {"name", "role"}, f"{where} service")
    name = _name(raw.get("name"), f"{where} service name")
    role = raw.get("role")
    if role not in ROLES:
        raise InventoryError(
            f"{where} service {name}: unknown role {role!r} (expected one of {', '.join(ROLES)})"
        )
    return Service(name, role)


def _check_fleet(inv: Inventory) -> None:
    seen: dict[str, str] = {}
    for site in inv.sites:
        if site.id in seen:
            raise InventoryError(f"duplicate site {site.id!r}")
        seen[site.id] = "site"
    identities: dict[str, str] = {s.router_name: f"the router of site {s.id}" for s in inv.sites}
    for site in inv.sites:
        for robot in site.robots:
            _claim(identities, robot, f"robot {robot} of site {site.id}")
        for service in site.services:
            _claim(identities, service.name, f"service {service.name} of site {site.id}")
        for ref in site.share_detections_with:
            _site_ref(inv, ref, f"site {site.id} share_detections_with", allow_all=False)
        for ref in site.read_models_of:
            _site_ref(inv, ref, f"site {site.id} read_models_of", allow_all=True)
    endpoints = [(s.host, s.port) for s in inv.sites]
    if len(set(endpoints)) != len(endpoints):
        raise InventoryError("two sites share one router endpoint")
    if inv.topology == "hub" and inv.hub not in inv.site_index:
        raise InventoryError(f"fleet.hub {inv.hub!r} is not a site (topology hub needs one)")
    if inv.topology == "mesh" and inv.hub:
        raise InventoryError('fleet.hub is only for topology = "hub"')


def _claim(identities: dict[str, str], name: str, what: str) -> None:
    if name in identities:
        raise InventoryError(
            f"duplicate name {name!r}: {what} and {identities[name]} "
            "(names are certificate identities, unique in the fleet)"
        )
    identities[name] = what


def _site_ref(inv: Inventory, ref: str, where: str, allow_all: bool) -> None:
    if ref == ALL and allow_all:
        return
    if ref not in inv.site_index:
        raise InventoryError(f"{where}: unknown site {ref!r}")


def models_read(inv: Inventory, site: Site) -> tuple[str, ...]:
    """Site ids whose models the robots and users of `site` read (always its own)."""
    if ALL in site.read_models_of:
        return tuple(s.id for s in inv.sites)
    return tuple(dict.fromkeys((site.id, *site.read_models_of)))


def detections_read(inv: Inventory, site: Site) -> tuple[str, ...]:
    """Other sites that share their validated detections with `site`."""
    return tuple(s.id for s in inv.sites if site.id in s.share_detections_with and s.id != site.id)


# -- small checked accessors ------------------------------------------------------------


def _table(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise InventoryError(f"{where} must be a table")
    return value


def _list(value: Any, where: str) -> list[Any]:
    if not isinstance(value, list):
        raise InventoryError(f"{where} must be a list")
    return value


def _known(raw: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise InventoryError(f"{where}: unknown key {unknown[0]!r}")


def _name(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise InventoryError(f"{where} must be a string, got {value!r}")
    try:
        check_segment(value, where)
    except ValueError as exc:
        raise InventoryError(f"invalid name: {exc}") from None
    return value


def _choice(value: Any, choices: tuple[str, ...], where: str) -> str:
    if value not in choices:
        raise InventoryError(f"{where} must be one of {', '.join(choices)}, got {value!r}")
    return value


def _int(value: Any, where: str, low: int, high: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise InventoryError(f"{where} must be an integer in [{low}, {high}], got {value!r}")
    return value


def _endpoint(value: Any, where: str) -> tuple[str, int]:
    if not isinstance(value, str) or ":" not in value:
        raise InventoryError(f'{where} must be "host:port", got {value!r}')
    host, _, port = value.rpartition(":")
    host = host.strip("[]")
    if (
        not host
        or any(c.isspace() or c in "/,;" for c in host)
        or not port.isdigit()
        or not 0 < int(port) < 65536
    ):
        raise InventoryError(f'{where} must be "host:port", got {value!r}')
    return host, int(port)


def _setting(name: str, value: Any, where: str) -> Any:
    """`value` (None: the setting's default) checked by the rule of the whyte setting `name`,
    the one the generated whyte.toml is loaded with."""
    setting = SETTINGS[name]
    try:
        return setting.value(setting.default if value is None else value, where)
    except ConfigError as exc:
        raise InventoryError(str(exc)) from None
