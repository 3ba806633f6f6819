"""The local zenoh router of a whyte stack (the Python package ships no zenohd).

``python -m whyte.deploy.router --listen tcp/127.0.0.1:7447 [--config whyte.toml]``
opens a session in router mode and relays pub/sub, queries and liveliness
between the clients of the site until SIGINT/SIGTERM. With ``router.keep_models``
it also keeps the latest sample of every ``whyte/*/models/*`` key and answers
queries for them (``complete=True``), so a query peer that joins after the
trainer exited still gets the latest snapshot. ``--connect ENDPOINT`` links it
to another site's router (the fleet's router mesh); it answers its health on
``keys.status(site, "router", ident)``.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import zenoh

from whyte.core import helptext, keys
from whyte.core.bus import (
    DEFAULT_MAX_MESSAGE_BYTES,
    build_config,
    open_session,
    stop_event_on_signals,
)
from whyte.core.processes import peak_rss_bytes, supervisor_restarts
from whyte.core.settings import ConfigError, add_set_argument, load_for
from whyte.core.signing import SignatureError, Verifier, attachment_bytes
from whyte.query import snapshot
from whyte.query.floor import VersionFloor

NAME = "whyte-router"


INSECURE = "INSECURE (--insecure: reachable beyond loopback without TLS and authentication)"


@dataclass(frozen=True)
class RouterLog:
    """The router's stderr lines; an insecure router (``--insecure``) says so in every one."""

    insecure: bool = False

    def __call__(self, message: str) -> None:
        tag = f" [{INSECURE}]" if self.insecure else ""
        print(f"{NAME}: {message}{tag}", file=sys.stderr, flush=True)


def router_config(
    listen: Sequence[str],
    zenoh_config: str = "",
    connect: Sequence[str] = (),
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> zenoh.Config:
    """A router-mode zenoh config listening on `listen` (and linked to the routers of
    `connect`, retried forever), multicast scouting off, messages bounded."""
    return build_config(zenoh_config, "router", listen, connect, False, max_message_bytes)


def is_loopback(endpoint: str) -> bool:
    """True if a zenoh endpoint (``tcp/127.0.0.1:7447``, ``tls/[::1]:7447#…``) binds loopback."""
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    _, _, address = locator.partition("/")
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name may resolve to anything


def _json(conf: zenoh.Config, key: str) -> object:
    try:
        return json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def exposure(listen: Sequence[str], conf: zenoh.Config) -> str | None:
    """Why listening on `listen` with `conf` is unsafe, or None.

    Beyond loopback a router must use TLS on every endpoint and authenticate
    its clients (a user/password dictionary or mutual TLS): otherwise anyone who
    can reach it may put, delete and subscribe anything of the site. Without
    `listen`, the endpoints are the config's (zenoh's default: every interface).
    """
    if not listen:
        configured = _json(conf, "listen/endpoints")
        if isinstance(configured, dict):
            configured = configured.get("router", [])
        listen = [str(e) for e in configured or []]
    exposed = [e for e in listen if not is_loopback(e)]
    if not exposed:
        return None
    plain = [e for e in exposed if not e.startswith(("tls/", "quic/"))]
    if plain:
        return f"listens on {', '.join(plain)} beyond loopback without TLS"
    if not (
        _json(conf, "transport/auth/usrpwd/dictionary_file")
        or _json(conf, "transport/link/tls/enable_mtls") is True
    ):
        return f"listens on {', '.join(exposed)} without authentication (usrpwd or mTLS)"
    return None


class LatestModels:
    """The highest valid, signed snapshot version per model key; callbacks only touch a dict.

    A snapshot that is unsigned or not signed by the site's trainer key, a
    corrupted one, or an older version replayed after a newer one is not
    cached: a late joiner must get the best genuine model there is. The
    highest version accepted per key is remembered (`floor`, on disk with
    ``site.state_dir``): after a restart a genuine but older snapshot is
    refused (counted `rolled_back`). A DELETE on a model key is refused
    (counted): nobody may clear the cached model without a signature, and the
    trainer never deletes.
    """

    def __init__(
        self,
        verifier: Verifier | None = None,
        log: RouterLog | None = None,
        floor: VersionFloor | None = None,
    ) -> None:
        self.log = log or RouterLog()
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[int, bytes, zenoh.Encoding, bytes | None]] = {}
        self.verifier = verifier or Verifier(None, "trainer", required=False)
        self.floor = floor or VersionFloor(None)
        self.errors = 0
        self.refused = 0  # invalid snapshots
        self.forged = 0  # unsigned or badly signed snapshots
        self.rolled_back = 0  # genuine snapshots older than one accepted before
        self.deletes_refused = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.DELETE:
                self.deletes_refused += 1
                self.log(f"refused a DELETE on {key}: the cached model is kept")
                return
            payload = sample.payload.to_bytes()
            attachment = attachment_bytes(sample)
            try:
                self.verifier.check(key, payload, attachment)
            except SignatureError as exc:
                self.forged += 1
                self.log(f"refused a snapshot on {key} ({len(payload)} bytes): {exc}")
                return
            try:
                version = snapshot.snapshot_version(payload)
            except snapshot.SnapshotError as exc:
                self.refused += 1
                self.log(f"not caching an invalid snapshot on {key}: {exc}")
                return
            if not self.floor.admits(key, version):
                self.rolled_back += 1
                self.log(
                    f"refused snapshot v{version} on {key}: v{self.floor.floor(key)} was "
                    "accepted before (no rollback)"
                )
                return
            self.floor.raise_to(key, version)  # durable before it is served: a kill -9 after
            with self._lock:  # a late joiner got it cannot let an older one back in
                held = self._latest.get(key)
                if held is None or version > held[0]:
                    self._latest[key] = (version, payload, sample.encoding, attachment)
        except Exception as exc:  # callbacks must not raise into zenoh
            self.errors += 1
            self.log(f"model cache error: {exc!r}")

    def __len__(self) -> int:
        """How many model keys have a cached snapshot."""
        with self._lock:
            return len(self._latest)

    def on_query(self, query: zenoh.Query) -> None:
        try:
            with self._lock:
                items = list(self._latest.items())
            for key, (_version, payload, enc, attachment) in items:
                if zenoh.KeyExpr(key).intersects(query.key_expr):
                    query.reply(key, payload, encoding=enc, attachment=attachment)
        except Exception as exc:
            self.errors += 1
            self.log(f"model query error: {exc!r}")


class RouterStatus:
    """The router's health queryable: links, cached models, memory."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        cache: LatestModels | None,
        listen: Sequence[str],
        connect: Sequence[str],
        log: RouterLog,
    ) -> None:
        self.session, self.key, self.cache, self.log = session, key, cache, log
        self.listen, self.connect = list(listen), list(connect)
        self.started = time.time()

    def status(self) -> dict:
        info = self.session.info
        cache = self.cache
        return {
            "process": "router",
            "ident": self.key.rsplit("/", 1)[-1],
            "zid": str(self.session.zid()),
            "pid": os.getpid(),
            "listen": self.listen,
            "connect": self.connect,
            "routers": len(list(info.routers_zid())),
            "peers": len(list(info.peers_zid())),
            "up_s": round(time.time() - self.started),
            "models": 0 if cache is None else len(cache),
            "model_errors": 0 if cache is None else cache.errors + cache.refused,
            "models_forged": 0 if cache is None else cache.forged,
            "models_rolled_back": 0 if cache is None else cache.rolled_back,
            "model_deletes_refused": 0 if cache is None else cache.deletes_refused,
            "insecure": self.log.insecure,
            "peak_rss": peak_rss_bytes(),
            "restarts": supervisor_restarts(),
        }

    def on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(
                self.key,
                json.dumps(self.status()).encode(),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        except Exception as exc:  # callbacks must not raise into zenoh
            self.log(f"status query error: {exc!r}")


def run(
    listen: Sequence[str],
    zenoh_config: str,
    keep_models: bool,
    stop: threading.Event,
    connect: Sequence[str] = (),
    site: str = "",
    ident: str = "",
    verifier: Verifier | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    insecure: bool = False,
    floor: VersionFloor | None = None,
) -> int:
    conf = router_config(listen, zenoh_config, connect, max_message_bytes)
    unsafe = exposure(listen, conf)
    if unsafe and not insecure:
        raise ConfigError(f"refusing to start: the router {unsafe}; pass --insecure to run anyway")
    log = RouterLog(insecure=bool(unsafe))
    try:
        opened = open_session(conf)
    except ConfigError as exc:
        log(f"error: {exc}")  # said here, so that an insecure router's last line says so too
        return 2
    with opened as session:
        entities = []
        cache = None
        if keep_models:
            cache = LatestModels(verifier, log, floor)
            entities.append(session.declare_subscriber(keys.all_models("*"), cache.on_sample))
            entities.append(
                session.declare_queryable(keys.all_models("*"), cache.on_query, complete=True)
            )
        if site:
            status = RouterStatus(
                session, keys.status(site, "router", ident), cache, listen, connect, log
            )
            entities.append(session.declare_queryable(status.key, status.on_query))
        log(
            f"listening on {', '.join(listen)} (zid {session.zid()})"
            + (f", linked to {', '.join(connect)}" if connect else "")
        )
        try:
            while not stop.wait(0.5):
                pass
        finally:
            for entity in entities:
                entity.undeclare()
    log("stopped")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m whyte.deploy.router", description=helptext.summary(__doc__)
    )
    parser.add_argument("--config", help="whyte TOML config (router.*, bus.zenoh_config)")
    add_set_argument(parser)
    parser.add_argument(
        "--listen",
        action="append",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    parser.add_argument("--zenoh-config", help="zenoh JSON5 file loaded first")
    parser.add_argument("--no-models", action="store_true", help="do not keep model snapshots")
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another site's router to link to, e.g. tcp/10.0.2.1:7447 "
        "(repeatable; retried until it answers)",
    )
    parser.add_argument("--ident", help="id in the status key (default <host>-<pid>)")
    parser.add_argument(
        "--insecure",
        action="store_true",
        help="listen beyond loopback without TLS and authentication anyway (said in every "
        "log line and in the status)",
    )
    args = parser.parse_args(argv)
    stop = stop_event_on_signals()
    try:
        settings = load_for(args)
        router = settings.router
        listen = args.listen or router.listen
        zconf = args.zenoh_config if args.zenoh_config is not None else router.zenoh_config
        ident = keys.check_segment(args.ident or f"{socket.gethostname()}-{os.getpid()}", "--ident")
        return run(
            listen,
            zconf,
            router.keep_models and not args.no_models,
            stop,
            connect=args.connect,
            site=settings.site.id,
            ident=ident,
            verifier=Verifier.for_site(settings.site, "trainer"),
            max_message_bytes=settings.bus.max_message_bytes,
            insecure=args.insecure,
            floor=VersionFloor.for_site(settings.site, "router"),
        )
    except (ConfigError, ValueError) as exc:
        RouterLog()(f"error: {exc}")
        return 2


if __name__ == "__main__":
    sys.exit(main())
