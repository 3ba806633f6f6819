"""zenoh plumbing shared by every whyte process: session config, encodings, shutdown.

Rules this module enforces (docs/design.md, "Bus rules"): sessions are opened with
``with open_session(config)`` so they are always closed; multicast scouting is
off unless configured; SIGINT/SIGTERM set a stop event that the process loop
waits on, so the ``with`` block is left and the session closed.
"""

from __future__ import annotations

import json
import queue
import re
import signal
import threading
import time
from collections.abc import Callable, Sequence

import zenoh

from whyte.core.processes import Backoff
from whyte.core.settings import BusSettings, ConfigError

MSGPACK = "application/msgpack"


def encoding(schema: str) -> zenoh.Encoding:
    """The msgpack encoding tagged with a schema name and version, e.g. ``detections/1``."""
    return zenoh.Encoding(MSGPACK).with_schema(schema)


def zenoh_config(
    bus: BusSettings,
    mode: str | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
) -> zenoh.Config:
    """A zenoh config from the `[bus]` settings; arguments override them."""
    return build_config(
        bus.zenoh_config,
        mode or bus.mode,
        bus.listen if listen is None else listen,
        bus.connect if connect is None else connect,
        bus.multicast,
        bus.max_message_bytes,
    )


DEFAULT_MAX_MESSAGE_BYTES = BusSettings().max_message_bytes  # checked by the setting's rule


def build_config(
    path: str,
    mode: str,
    listen: Sequence[str],
    connect: Sequence[str],
    multicast: bool = False,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> zenoh.Config:
    """The JSON5 file at `path` (if any) with mode, scouting, endpoints and the
    message size bound laid over it.

    zenoh reassembles a fragmented message in a buffer of at most
    ``transport/link/rx/max_message_size`` bytes and drops what does not fit
    (default 1 GiB: two 900 MB puts cost a router and ingest 1.8 GB each), so
    every session, router or client, gets `max_message_bytes` there.
    """
    try:
        conf = zenoh.Config.from_file(path) if path else zenoh.Config()
        conf.insert_json5("transport/link/rx/max_message_size", json.dumps(max_message_bytes))
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    except zenoh.ZError as exc:
        raise ConfigError(f"bad zenoh configuration: {zenoh_error_text(exc)}") from None
    return conf


_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+(:\d+)?\.?")


def zenoh_error_text(exc: BaseException) -> str:
    """zenoh's error message without the Rust source path it appends (`at /root/.cargo/…rs:98.`)."""
    return _RUST_LOCATION.sub("", str(exc)).strip()


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a session, turning zenoh's error into a one-line ConfigError.

    With ``RUST_LOG`` set, zenoh's own log goes to stdout first: e.g.
    ``RUST_LOG=zenoh::net::routing::interceptor::access_control=trace`` on a
    router prints every access-control refusal ("... is unauthorized to Put").
    """
    zenoh.try_init_log_from_env()
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConfigError(f"cannot open zenoh session: {zenoh_error_text(exc)}") from None


UNREACHABLE = "Unable to connect"  # zenoh's words when no connect endpoint answers


def open_when_reachable(
    conf: zenoh.Config,
    stop: threading.Event,
    wait_s: float,
    say: Callable[[str], None],
    what: str = "the router",
) -> zenoh.Session | None:
    """Open a service's session, waiting for an unreachable router with backoff.

    Services may start in any order (a reboot, systemd, `whyte-stack up`):
    while no connect endpoint answers, each try is logged with what is awaited
    and the next delay (0.5 s doubling to 10 s). `wait_s` bounds the wait (0:
    forever); any other error (a bad certificate, a bad config) is raised at
    once, since waiting would not cure it. None when `stop` is set first.
    """
    backoff = Backoff()
    started = time.monotonic()
    while True:
        try:
            return open_session(conf)
        except ConfigError as exc:
            waited = time.monotonic() - started
            if UNREACHABLE not in str(exc) or (wait_s and waited >= wait_s):
                suffix = f" (waited {waited:.0f} s for {what})" if waited >= 1 else ""
                raise ConfigError(f"{exc}{suffix}") from None
            delay = backoff.next_delay()
            say(f"waiting for {what}: {exc}; next try in {delay:g} s")
            if stop.wait(delay):
                return None


def open_service_session(
    bus: BusSettings, stop: threading.Event, say: Callable[[str], None]
) -> zenoh.Session | None:
    """A service's session from the `[bus]` settings, waiting `bus.router_wait_s` for its
    router."""
    what = f"the router at {', '.join(bus.connect) or '(no endpoint)'}"
    return open_when_reachable(zenoh_config(bus), stop, bus.router_wait_s, say, what)


def stop_event_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (main thread only), for clean shutdown."""
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def enqueue_until_stopped(
    items: queue.Queue, item: object, stop: threading.Event, poll_s: float = 0.2
) -> bool:
    """Put into a bounded queue from a zenoh callback: block while it is full
    (back-pressure, never a drop); False if `stop` was set first."""
    while not stop.is_set():
        try:
            items.put(item, timeout=poll_s)
            return True
        except queue.Full:
            continue
    return False
