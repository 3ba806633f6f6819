"""``whyte-fleet``: certificates, passwords, router and client zenoh configs from one inventory.

    whyte-fleet generate --inventory deploy/fleet.example.toml --out fleet/ [--prefix /etc/whyte]
    whyte-fleet check --inventory deploy/fleet.example.toml
    whyte-fleet refusals --log router.out      (a router run with RUST_LOG=...access_control=trace)

`generate` writes (see docs/fleet-security.md)::

    OUT/README.md                      what was generated, links, the ACL table
    OUT/ca/ca.crt, ca.key              the fleet CA (keep ca.key off the fleet)
    OUT/<site>/router/                 router.json5, users.txt, whyte.toml, cert.pem, key.pem
    OUT/<site>/robots/<robot>/         zenoh.json5, whyte.toml, cert.pem, key.pem, password
    OUT/<site>/services/<name>/        the same, for store/ingest/trainer/query identities

A client ``zenoh.json5`` is self-contained (CA, certificate and key inline as
base64, user and password): it is a secret, written 0600 like every key and
password. Paths written into configs (``users.txt``, ``zenoh.json5``) are under
``--prefix`` (default: OUT itself), i.e. where OUT is copied on the machines.
Running `generate` again keeps the CA, keys and passwords already in OUT
(adding a robot re-issues nothing); delete a bundle to re-issue it.
Certificates are made with ``cryptography.x509`` (`whyte.deploy.fleet.certs`).
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import re
import secrets
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from whyte.core import helptext, signing
from whyte.core.settings import BusSettings, ConfigError, parse_overrides
from whyte.core.settings import dumps as dump_toml
from whyte.core.settings import load as load_settings
from whyte.deploy.fleet import acl
from whyte.deploy.fleet.acl import Credentials
from whyte.deploy.fleet.certs import FleetError, make_ca, make_leaf
from whyte.deploy.fleet.inventory import Inventory, InventoryError, Site, load

NAME = "whyte-fleet"
PRIVATE = 0o600


@dataclass(frozen=True)
class Bundle:
    """One identity's directory: where it lives in OUT and on the target machine."""

    site: Site
    name: str
    kind: str  # "router", "robot" or a service role
    rel: Path  # relative to OUT (and to --prefix)

    @property
    def is_router(self) -> bool:
        return self.kind == "router"


def bundles(inv: Inventory) -> list[Bundle]:
    out = []
    for site in inv.sites:
        out.append(Bundle(site, site.router_name, "router", Path(site.id) / "router"))
        out += [Bundle(site, r, "robot", Path(site.id) / "robots" / r) for r in site.robots]
        out += [
            Bundle(site, s.name, s.role, Path(site.id) / "services" / s.name) for s in site.services
        ]
    return out


# -- certificates ---------------------------------------------------------------------------


def router_hosts(site: Site) -> list[str]:
    hosts = [site.host]
    if site.listen_host not in ("0.0.0.0", "::", site.host):
        hosts.append(site.listen_host)
    return hosts


# -- files ----------------------------------------------------------------------------------


def write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, PRIVATE)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.chmod(path, PRIVATE)


def _b64(path: Path) -> str:
    return base64.b64encode(path.read_bytes()).decode("ascii")


def ensure_identity(out: Path, bundle: Bundle, days: int, fresh_ca: bool) -> Credentials:
    """Create (or keep) the bundle's key, certificate and password; return them as text."""
    directory = out / bundle.rel
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    if fresh_ca or not ((directory / "cert.pem").exists() and (directory / "key.pem").exists()):
        make_leaf(
            directory,
            out / "ca",
            bundle.name,
            router_hosts(bundle.site) if bundle.is_router else [],
            days,
        )
    password_file = directory / "password"
    if not password_file.exists():
        write_private(password_file, secrets.token_urlsafe(24) + "\n")
    return Credentials(
        user=bundle.name,
        password=password_file.read_text().strip(),
        cert_b64=_b64(directory / "cert.pem"),
        key_b64=_b64(directory / "key.pem"),
        ca_b64=_b64(out / "ca" / "ca.crt"),
    )


def whyte_toml(inv: Inventory, bundle: Bundle, prefix: Path, bus: BusSettings) -> str:
    """The whyte settings this identity needs (merge with the site's own deploy/whyte.toml)."""
    site = bundle.site
    own = prefix / bundle.rel
    sections: dict[str, dict[str, object]] = {
        "site": {
            "id": site.id,
            "tz": site.tz,
            "bounds": list(site.bounds),
            "keys_dir": str(own / "keys"),
            "state_dir": str(own / "state"),
            "signed": True,
        },
        "bus": {
            "connect": [acl.endpoint(site.host, site.port)],
            "multicast": False,
            "zenoh_config": str(own / "zenoh.json5"),
            "max_message_bytes": bus.max_message_bytes,
        },
    }
    if bundle.is_router:
        sections["bus"].pop("zenoh_config")
        sections["router"] = {
            "listen": [acl.endpoint(site.listen_host, site.port)],
            "zenoh_config": str(own / "router.json5"),
        }
    elif bundle.kind == "robot":
        sections["ingest"] = {"robot": bundle.name}
    elif bundle.kind in ("store", "ingest"):
        sections[bundle.kind] = {"ident": bundle.name}
    return dump_toml(
        sections,
        f"generated by {NAME} for {bundle.kind} {bundle.name} of site {site.id} (fleet {inv.name})",
    )


SIGNING_ROLES = {"store": "store", "trainer": "trainer"}  # bundle kind -> the key it signs with


def ensure_signing_keys(inv: Inventory, out: Path) -> None:
    """Every site's store and trainer signing keys in ``OUT/<site>/keys`` (kept when present)."""
    for site in inv.sites:
        for role in signing.ROLES:
            signing.ensure_key(out / site.id / "keys", site.id, role)


def install_keys(inv: Inventory, out: Path, bundle: Bundle) -> list[Path]:
    """A bundle's ``keys/``: every site's public keys (what acks and models are verified
    with; rotated ones too), and the private key of its own role (store, trainer) only."""
    directory = out / bundle.rel / "keys"
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    for stale in directory.iterdir():  # retired keys leave every bundle
        stale.unlink()
    written = []
    for site in inv.sites:
        for public in sorted((out / site.id / "keys").glob("*.pub")):
            shutil.copyfile(public, directory / public.name)
            os.chmod(directory / public.name, 0o644)  # whatever the umask: strict key modes
            written.append(directory / public.name)
    role = SIGNING_ROLES.get(bundle.kind)
    if role is not None:
        private = signing.private_path(out / bundle.site.id / "keys", bundle.site.id, role)
        write_private(directory / private.name, private.read_text())
        written.append(directory / private.name)
    return written


def generate(
    inv: Inventory, out: Path, prefix: Path | None = None, bus: BusSettings | None = None
) -> list[Path]:
    """Write every artefact of the fleet into `out`; returns the files written. `bus` (the
    `[bus]` settings, default theirs) bounds the messages of every zenoh config written."""
    bus = bus or BusSettings()
    out = out.resolve()
    prefix = prefix or out
    (out / "ca").mkdir(parents=True, exist_ok=True)
    os.chmod(out / "ca", 0o700)
    fresh_ca = not (out / "ca" / "ca.key").exists()
    if fresh_ca:
        make_ca(out / "ca", f"{inv.name}-ca", inv.cert_days)
    creds = {b.name: ensure_identity(out, b, inv.cert_days, fresh_ca) for b in bundles(inv)}
    ensure_signing_keys(inv, out)
    passwords = {name: c.password for name, c in creds.items()}
    written: list[Path] = []
    for b in bundles(inv):
        directory = out / b.rel
        if b.is_router:
            accepted = [i.name for i in acl.identities(inv, b.site)]
            write_private(directory / "users.txt", acl.dictionary(passwords, accepted))
            config = acl.router_config(
                inv, b.site, creds[b.name], str(prefix / b.rel / "users.txt"), bus.max_message_bytes
            )
            target = directory / "router.json5"
            written.append(directory / "users.txt")
        else:
            config = acl.client_config(b.site, creds[b.name], bus.max_message_bytes)
            target = directory / "zenoh.json5"
        write_private(target, _json5_header(b) + json.dumps(config, indent=2) + "\n")
        (directory / "whyte.toml").write_text(whyte_toml(inv, b, prefix, bus))
        written += [target, directory / "whyte.toml", *install_keys(inv, out, b)]
    summary = out / "README.md"
    summary.write_text(summary_text(inv, prefix))
    written.append(summary)
    return written


def _json5_header(b: Bundle) -> str:
    return (
        f"// zenoh config of {b.kind} {b.name}, site {b.site.id}: generated by {NAME}.\n"
        "// SECRET: holds the private key and the password. Do not edit; regenerate.\n"
    )


# -- the summary -----------------------------------------------------------------------------


def summary_text(inv: Inventory, prefix: Path) -> str:
    lines = [
        f"# Fleet {inv.name}: generated security artefacts",
        "",
        f"Generated by `{NAME} generate`; paths inside configs are under `{prefix}`.",
        f"Topology: {inv.topology}" + (f" (hub {inv.hub})" if inv.topology == "hub" else ""),
        "",
        "## Router links (connecting site → listening site)",
        "",
    ]
    links = inv.links()
    lines += [
        f"- {a} → {b} ({acl.endpoint(inv.site(b).host, inv.site(b).port)})" for a, b in links
    ] or ["- none (one site)"]
    for site in inv.sites:
        lines += [
            "",
            f"## Site {site.id}",
            "",
            f"Router: `{acl.endpoint(site.host, site.port)}` "
            f"(listens on `{acl.endpoint(site.listen_host, site.port)}`), "
            f"run `python -m whyte.deploy.router --config {prefix / site.id}/router/whyte.toml`.",
            "",
            "| identity | kind | may | key expressions |",
            "|---|---|---|---|",
        ]
        lines += [
            f"| {n} | {k} | {c} | `{ks}` |"
            for n, k, c, ks in acl.acl_table(acl.identities(inv, site))
        ]
    lines += [
        "",
        "Everything else is denied (default_permission deny).",
        "`ca/ca.key` signs every identity: keep it off the fleet machines.",
        "",
    ]
    return "\n".join(lines)


# -- reading a router's access-control log -------------------------------------------------------

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DECISION = re.compile(
    r"on (?P<who>\S+) is (?P<verdict>unauthorized|authorized) to "
    r"(?P<what>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)"
)
_WHO = re.compile(r"CertCommonName\((?P<cn>[^)]*)\)(?:\+Username\((?P<user>[^)]*)\))?")


def acl_decisions(lines: Sequence[str], verdict: str = "unauthorized") -> list[str]:
    """``identity: <what> (<flow>) on <key>`` for each access-control decision in a router log.

    Input: the router's stdout with ``RUST_LOG=zenoh::net::routing::interceptor::
    access_control=trace``. zenoh lists every message type when it first sees a
    key prefix ("caching permissions for ..."): those listings are skipped, what
    remains are decisions on actual messages and declarations.
    """
    out, skip = [], 0
    for raw in lines:
        line = _ANSI.sub("", raw)
        if "caching permissions" in line:
            skip = 9  # zenoh then lists the nine message types for that prefix
            continue
        if skip:
            skip -= 1
            continue
        m = _DECISION.search(line)
        if m is None or m["verdict"] != verdict:
            continue
        who = _WHO.search(m["who"])
        name = (who["cn"] if who else "") or "?"
        out.append(f"{name}: {m['what']} ({m['flow']}) on {m['key']}")
    return out


# -- CLI ---------------------------------------------------------------------------------------


def log(message: str) -> None:
    print(f"{NAME}: {message}", file=sys.stderr, flush=True)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=NAME, description=helptext.summary(__doc__))
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="write certificates, passwords, configs and ACLs")
    gen.add_argument("--inventory", required=True, help="fleet inventory TOML")
    gen.add_argument(
        "--out",
        default="fleet",
        help="output directory, created (default: %(default)s, ignored by git)",
    )
    gen.add_argument("--prefix", help="where OUT is installed on the machines (default: OUT)")
    _add_settings_arguments(gen)
    chk = sub.add_parser("check", help="parse the inventory and print its links and identities")
    chk.add_argument("--inventory", required=True, help="fleet inventory TOML")
    ref = sub.add_parser("refusals", help="list the ACL refusals in a router log (RUST_LOG trace)")
    ref.add_argument("--log", required=True, help="router output file")
    for verb, text in (
        (
            "rotate-key",
            "a new signing key for a site's store or trainer (the old one still "
            "verifies until retired), then generate",
        ),
        ("retire-key", "stop accepting a rotated-out key (by its id), then generate"),
    ):
        rot = sub.add_parser(verb, help=text)
        rot.add_argument("--inventory", required=True, help="fleet inventory TOML")
        rot.add_argument("--out", default="fleet", help="the generated directory")
        rot.add_argument("--prefix", help="where OUT is installed on the machines (default: OUT)")
        rot.add_argument("--site", required=True, help="site id")
        rot.add_argument("--role", required=True, choices=signing.ROLES)
        _add_settings_arguments(rot)
        if verb == "retire-key":
            rot.add_argument("--key-id", required=True, help="16 hex digits (rotate-key prints it)")
    return parser


def _add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", help="whyte TOML config whose [bus] settings (max_message_bytes) they follow"
    )
    parser.add_argument(
        "--set", action="append", metavar="SECTION.KEY=VALUE", help="override a setting"
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "refusals":
        return _print_refusals(Path(args.log))
    try:
        inv = load(args.inventory)
        if args.command == "check":
            print(summary_text(inv, Path("PREFIX")))
            return 0
        bus = load_settings(args.config, overrides=parse_overrides(args.set)).bus
        if args.command in ("rotate-key", "retire-key"):
            _change_key(inv, args)
        written = generate(inv, Path(args.out), Path(args.prefix) if args.prefix else None, bus)
    except (InventoryError, ConfigError) as exc:
        log(f"error: {exc}")
        return 2
    except (FleetError, OSError) as exc:
        log(f"error: {exc}")
        return 1
    n_ids = len(bundles(inv))
    log(
        f"wrote {len(written)} files for {n_ids} identities of {len(inv.sites)} sites "
        f"into {args.out} (summary: {Path(args.out) / 'README.md'})"
    )
    return 0


def _change_key(inv: Inventory, args: argparse.Namespace) -> None:
    site = inv.site(args.site) if args.site in {s.id for s in inv.sites} else None
    if site is None:
        raise InventoryError(f"--site {args.site}: not a site of the inventory")
    directory = Path(args.out).resolve() / site.id / "keys"
    if args.command == "rotate-key":
        if not signing.private_path(directory, site.id, args.role).exists():
            raise InventoryError(
                f"no {args.role} key of site {site.id} in {directory}: generate first"
            )
        old, new = signing.rotate_key(directory, site.id, args.role)
        log(
            f"site {site.id} {args.role}: new key {new.hex()}; the old key {old.hex()} still "
            f"verifies until `retire-key --key-id {old.hex()}` (after every {args.role} restarted)"
        )
        return
    retired = directory / f"{site.id}.{args.role}.{args.key_id.lower()}.pub"
    if not re.fullmatch(r"[0-9a-fA-F]{16}", args.key_id) or not retired.exists():
        raise InventoryError(f"--key-id {args.key_id}: no rotated-out {args.role} key of that id")
    retired.unlink()
    log(f"site {site.id} {args.role}: key {args.key_id.lower()} retired")


def _print_refusals(path: Path) -> int:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as exc:
        log(f"error: cannot read {path}: {exc.strerror}")
        return 2
    counts: dict[str, int] = {}
    for refusal in acl_decisions(lines):
        counts[refusal] = counts.get(refusal, 0) + 1
    try:
        for refusal, n in sorted(counts.items()):
            print(f"{n:6d}  {refusal}")
        sys.stdout.flush()
    except BrokenPipeError:  # `| head` closed the pipe: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
    return 0


if __name__ == "__main__":
    sys.exit(main())
