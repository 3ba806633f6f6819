"""Fleet security as data: access-control rules and zenoh configs from an inventory (pure).

Nothing here touches the disk, zenoh or openssl: `deploy.fleet.cli` feeds
the PEM texts and passwords in and writes what comes out. Everything is
default-deny; a grant is a *capability* (what an identity may do) on a list
of key expressions, expanded into zenoh ACL rules (message types × flows):

========== ======================================== ========================================
capability ingress (from the identity)              egress (to the identity)
========== ======================================== ========================================
publish    put, delete                              declare_subscriber
subscribe  declare_subscriber                       put, delete
serve      declare_queryable, reply                 query
query      query                                    reply, declare_queryable
notice     —                                        declare_subscriber, declare_queryable,
                                                    liveliness_token, query
token      liveliness_token                         —
watch      declare_liveliness_subscriber,           liveliness_token, reply
           liveliness_query
export     declare_subscriber, query                put, delete, reply, declare_queryable
import     put, delete, reply, declare_queryable    declare_subscriber, query
declare    declare_subscriber, declare_queryable    declare_subscriber, declare_queryable
========== ======================================== ========================================

``export``/``import`` are for router links: a router *exports* a key to a
neighbour router when samples of it flow out over that link (the neighbour
subscribes and queries like a client) and *imports* it when they flow in.
``declare`` lets declarations (no data) cross a link: the routers' model
caches subscribe to ``whyte/*/models/*``, and a declaration is allowed only
if the grant *includes* its whole key expression; the samples themselves are
still checked one concrete key at a time against export/import.
Zenoh's ACL has no templating: the rules are written out per identity.

Declarations are checked by *inclusion*: a subscriber on ``whyte/s/robots/*/detections``
is let through only by a rule whose key expression includes that whole
wildcard. A publisher must *see* its matching subscribers (zenoh drops a
put locally when it knows of none), hence ``publish`` lets subscriber
declarations out, and ``notice`` lets declarations (no data) of the other
side's wildcards reach a robot or the trainer: ingest subscribes to every
robot's detections at once, the routers' caches to ``whyte/*/models/*``.
``notice`` also lets wildcard history queries reach a robot's cache; its
replies are still checked on its own keys.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

from whyte.deploy.fleet.inventory import Inventory, Site, detections_read, models_read

ROOT = "whyte"

CAPABILITIES: dict[str, dict[str, tuple[str, ...]]] = {
    "publish": {"ingress": ("put", "delete"), "egress": ("declare_subscriber",)},
    "subscribe": {"ingress": ("declare_subscriber",), "egress": ("put", "delete")},
    "serve": {"ingress": ("declare_queryable", "reply"), "egress": ("query",)},
    "query": {"ingress": ("query",), "egress": ("reply", "declare_queryable")},
    "notice": {"egress": ("declare_subscriber", "declare_queryable", "liveliness_token", "query")},
    "token": {"ingress": ("liveliness_token",)},
    "watch": {
        "ingress": ("declare_liveliness_subscriber", "liveliness_query"),
        "egress": ("liveliness_token", "reply"),
    },
    "export": {
        "ingress": ("declare_subscriber", "query"),
        "egress": ("put", "delete", "reply", "declare_queryable"),
    },
    "import": {
        "ingress": ("put", "delete", "reply", "declare_queryable"),
        "egress": ("declare_subscriber", "query"),
    },
    "declare": {
        "ingress": ("declare_subscriber", "declare_queryable"),
        "egress": ("declare_subscriber", "declare_queryable"),
    },
}


@dataclass(frozen=True)
class Grant:
    capability: str
    key_exprs: tuple[str, ...]


@dataclass(frozen=True)
class Identity:
    """Who connects to a site router: a robot, a service or a neighbour router."""

    name: str  # certificate CN and zenoh user name
    kind: str  # "robot", a service role, or "router"
    grants: tuple[Grant, ...]


# -- key expressions of a site (mirrors core/keys.py, with ACL wildcards) --------------


def _site(site: str) -> str:
    return f"{ROOT}/{site}"


def model_keys(site: str) -> tuple[str, ...]:
    return (f"{_site(site)}/models/*",)


def raw_keys(site: str, robot: str = "*") -> tuple[str, ...]:
    """A robot's own key space; `@adv` segments are the advanced publisher's cache and tokens
    (``**`` never matches a segment starting with ``@``)."""
    base = f"{_site(site)}/robots/{robot}"
    return (
        f"{base}/detections",
        f"{base}/coverage",
        f"{base}/detections/@adv/**",
        f"{base}/coverage/@adv/**",
    )


def shared_keys(site: str) -> tuple[str, ...]:
    """What a site shares when it shares detections: validated data, day notices, shards."""
    return (f"{_site(site)}/valid/**", f"{_site(site)}/days/**", f"{_site(site)}/shards/**")


ALL_MODELS = (f"{ROOT}/*/models/*",)  # what every site router's model cache subscribes to


def _models_of(sites: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(k for s in sites for k in model_keys(s))


# -- grants per role ---------------------------------------------------------------------


def robot_grants(inv: Inventory, site: Site, robot: str) -> tuple[Grant, ...]:
    s = site.id
    own = (*raw_keys(s, robot), f"{_site(s)}/robots/{robot}/alive")
    models = _models_of(models_read(inv, site))
    return (
        Grant("publish", own),
        Grant("serve", raw_keys(s, robot)),
        Grant("token", own),
        Grant("watch", raw_keys(s, robot)),
        Grant("notice", raw_keys(s)),
        Grant("subscribe", (f"{_site(s)}/acks/{robot}", *models)),
        Grant("query", models),
        Grant("serve", (f"{_site(s)}/status/robot/{robot}", f"{_site(s)}/status/query/{robot}")),
        _status_queries(s),
    )


def _status_queries(site: str) -> Grant:
    """``whyte-query status`` asks ``whyte/<site>/status/**`` at once: a process that answers
    for its own status key must be let see that wildcard query (its reply stays checked)."""
    return Grant("notice", (f"{_site(site)}/status/**",))


def service_grants(inv: Inventory, site: Site, name: str, role: str) -> tuple[Grant, ...]:
    s = site.id
    status = Grant("serve", (f"{_site(s)}/status/{role}/*",))
    status_queries = _status_queries(s)
    shared = detections_read(inv, site)
    if role == "ingest":
        return (
            Grant("subscribe", raw_keys(s)),
            Grant("query", raw_keys(s)),
            Grant("watch", raw_keys(s)),
            Grant("token", raw_keys(s)),
            Grant("publish", (f"{_site(s)}/valid/**",)),
            status,
            status_queries,
        )
    if role == "store":
        readable = tuple(f"{_site(m)}/valid/**" for m in (s, *shared))
        grants = [
            Grant("subscribe", readable),
            Grant("publish", (f"{_site(s)}/acks/*", f"{_site(s)}/days/**")),
            Grant("serve", (f"{_site(s)}/shards/**",)),
            Grant("watch", (f"{_site(s)}/robots/*/alive",)),  # connected robots hold days open
            status,
            status_queries,
        ]
        if shared:
            grants.append(Grant("query", tuple(f"{_site(m)}/shards/**" for m in shared)))
        return tuple(grants)
    if role == "trainer":
        sources = (s, *shared)
        return (
            Grant("publish", model_keys(s)),
            Grant("serve", model_keys(s)),
            Grant("notice", ALL_MODELS),
            Grant("subscribe", tuple(f"{_site(m)}/days/**" for m in sources)),
            Grant("query", tuple(f"{_site(m)}/shards/**" for m in sources)),
            status,
            status_queries,
        )
    if role == "query":
        models = _models_of(models_read(inv, site))
        return (
            Grant("subscribe", models),
            Grant("query", (*models, f"{_site(s)}/status/**")),
            Grant("watch", (f"{_site(s)}/robots/*/alive",)),
            Grant("serve", (f"{_site(s)}/status/query/{name}",)),
            status_queries,
        )
    raise ValueError(f"unknown role {role!r}")


def link_grants(inv: Inventory) -> dict[tuple[str, str], list[Grant]]:
    """(router site, neighbour site) → export/import grants, from the flows the inventory asks.

    A flow is models of M read at Y, or the shared data of M read at Y; it
    crosses every link of the path from M to Y (direct, or through the hub).
    Anything not asked for is not routed: the neighbour router is refused it.
    """
    out: dict[tuple[str, str], list[Grant]] = {}
    for reader in inv.sites:
        flows = [(m, model_keys(m), True) for m in models_read(inv, reader) if m != reader.id]
        flows += [(m, shared_keys(m), False) for m in detections_read(inv, reader)]
        for source, key_exprs, is_model in flows:
            path = inv.path(source, reader.id)
            for a, b in itertools.pairwise(path):
                for here, there, cap in ((a, b, "export"), (b, a, "import")):
                    grants = out.setdefault((here, there), [])
                    grants.append(Grant(cap, key_exprs))
                    if is_model:
                        grants.append(Grant("declare", ALL_MODELS))
    return out


def identities(inv: Inventory, site: Site) -> tuple[Identity, ...]:
    """Everything a site's router lets in, with what each may do."""
    out = [Identity(r, "robot", robot_grants(inv, site, r)) for r in site.robots]
    out += [
        Identity(sv.name, sv.role, service_grants(inv, site, sv.name, sv.role))
        for sv in site.services
    ]
    links = link_grants(inv)
    for peer in inv.neighbours(site.id):
        grants = tuple(_merge(links.get((site.id, peer), [])))
        out.append(Identity(inv.site(peer).router_name, "router", grants))
    return tuple(out)


def _merge(grants: list[Grant]) -> list[Grant]:
    by_cap: dict[str, list[str]] = {}
    for g in grants:
        by_cap.setdefault(g.capability, []).extend(g.key_exprs)
    return [Grant(c, tuple(dict.fromkeys(k))) for c, k in by_cap.items()]


# -- zenoh access_control section ---------------------------------------------------------


def access_control(idents: tuple[Identity, ...]) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one subject per identity.

    A subject is the conjunction of certificate CN *and* user name: a stolen
    password without the key (or the reverse) matches nothing. A neighbour
    router is matched by its certificate CN alone: on the link it dialled
    itself a router sees the other's server certificate but no user name
    (user/password authenticates the dialling side only).
    """
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for ident in idents:
        subject: dict[str, Any] = {"id": ident.name, "cert_common_names": [ident.name]}
        if ident.kind != "router":
            subject["usernames"] = [ident.name]
        subjects.append(subject)
        ids = []
        for n, grant in enumerate(ident.grants):
            for flow, messages in CAPABILITIES[grant.capability].items():
                rule_id = f"{ident.name}-{n}-{grant.capability}-{flow}"
                rules.append(
                    {
                        "id": rule_id,
                        "messages": list(messages),
                        "flows": [flow],
                        "permission": "allow",
                        "key_exprs": list(grant.key_exprs),
                    }
                )
                ids.append(rule_id)
        if ids:
            policies.append({"id": ident.name, "rules": ids, "subjects": [ident.name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def acl_table(idents: tuple[Identity, ...]) -> list[tuple[str, str, str, str]]:
    """(identity, kind, capability, key expressions) rows, for the generated summary."""
    return [
        (i.name, i.kind, g.capability, ", ".join(g.key_exprs)) for i in idents for g in i.grants
    ]


# -- zenoh configs --------------------------------------------------------------------------


@dataclass(frozen=True)
class Credentials:
    """One identity's secrets as text: base64 of PEM files, and its password."""

    user: str
    password: str
    cert_b64: str
    key_b64: str
    ca_b64: str


def endpoint(host: str, port: int) -> str:
    return f"tls/[{host}]:{port}" if ":" in host else f"tls/{host}:{port}"


def client_config(site: Site, cred: Credentials, max_message_bytes: int) -> dict[str, Any]:
    """A robot's or a service's zenoh config: a TLS (mTLS) client of its site router, which
    drops messages bigger than `max_message_bytes` (`bus.max_message_bytes`)."""
    return {
        "mode": "client",
        "connect": {"endpoints": [endpoint(site.host, site.port)]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            # every byte over the authenticated TLS link: no shared-memory shortcut between
            # processes of one host (zenoh would otherwise pass large payloads through /dev/shm)
            "shared_memory": {"enabled": False},
            "auth": {"usrpwd": {"user": cred.user, "password": cred.password}},
            "link": {
                "tls": {
                    "root_ca_certificate_base64": cred.ca_b64,
                    "enable_mtls": True,
                    "connect_certificate_base64": cred.cert_b64,
                    "connect_private_key_base64": cred.key_b64,
                },
                # detections are published with BLOCK: 10 s before a slow link is closed
                "tx": {
                    "queue": {"congestion_control": {"block": {"wait_before_close": 10_000_000}}}
                },
                "rx": {"max_message_size": max_message_bytes},
            },
        },
    }


def router_config(
    inv: Inventory, site: Site, cred: Credentials, dictionary_file: str, max_message_bytes: int
) -> dict[str, Any]:
    """A site router: TLS listener with mTLS, user/password dictionary, ACL, router links."""
    connect = [endpoint(inv.site(b).host, inv.site(b).port) for a, b in inv.links() if a == site.id]
    tls = {
        "listen_certificate_base64": cred.cert_b64,
        "listen_private_key_base64": cred.key_b64,
        "root_ca_certificate_base64": cred.ca_b64,
        "enable_mtls": True,
        "connect_certificate_base64": cred.cert_b64,
        "connect_private_key_base64": cred.key_b64,
    }
    return {
        "mode": "router",
        "listen": {"endpoints": [endpoint(site.listen_host, site.port)]},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}},
        "timestamping": {"enabled": {"router": True}},
        "transport": {
            "shared_memory": {"enabled": False},
            "auth": {
                "usrpwd": {
                    "dictionary_file": dictionary_file,
                    "user": cred.user,
                    "password": cred.password,
                }
            },
            # a hostile 900 MB put is dropped before it is reassembled (bus.max_message_bytes)
            "link": {"tls": tls, "rx": {"max_message_size": max_message_bytes}},
        },
        "access_control": access_control(identities(inv, site)),
    }


def dictionary(passwords: dict[str, str], names: list[str]) -> str:
    """The router's ``user:password`` lines for the identities it accepts."""
    return "".join(f"{n}:{passwords[n]}\n" for n in names)
