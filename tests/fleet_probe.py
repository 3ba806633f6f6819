"""Test helper process: one zenoh client session with a generated config, doing one thing.

    python tests/fleet_probe.py CONFIG open
    python tests/fleet_probe.py CONFIG listen --out FILE KEY...     (until SIGTERM)
    python tests/fleet_probe.py CONFIG put KEY... [--file F] [--count N] [--wait-matching]
    python tests/fleet_probe.py CONFIG get KEY [--timeout S]

``CONFIG`` is a zenoh JSON5 file (a generated client config) or ``none:ENDPOINT``
for a bare client without credentials. Prints one line per event on stdout
(``opened``, ``ready``, ``got <key> <n bytes>``, ``reply <key> <n bytes>``,
``put <n>``); exit 3 with ``open failed: ...`` when the session cannot be opened.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import zenoh

from whyte.core import signing
from whyte.core.bus import stop_event_on_signals
from whyte.core.processes import wait_until


def config(spec: str) -> zenoh.Config:
    if spec.startswith("none:"):
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("connect/endpoints", json.dumps([spec[5:]]))
    else:
        conf = zenoh.Config.from_file(spec)
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def signature(spec: str, key: str, payload: bytes) -> bytes | None:
    """A model put by an identity whose bundle holds its site's trainer key is signed with it
    (as `whyte-trainer` signs); anyone else's goes unsigned."""
    if spec.startswith("none:") or "/models/" not in key:
        return None
    private = signing.private_path(Path(spec).parent / "keys", key.split("/")[1], "trainer")
    if not private.exists():
        return None
    return signing.Signer(signing.load_private(private), "trainer").attachment(key, payload)


def put_when_matched(
    session: zenoh.Session, keys: list[str], payload: bytes, count: int, spec: str
) -> int:
    """Declared publishers (as whyte's processes use): zenoh sends only once they match."""
    pubs = [
        session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys
    ]
    try:
        try:
            wait_until(
                lambda: all(p.matching_status.matching for p in pubs),
                10,
                "matching subscribers",
                interval_s=0.02,
            )
        except TimeoutError:
            print("no matching subscriber", flush=True)
            return 4
        print("matched", flush=True)
        for _ in range(count):
            for key, pub in zip(keys, pubs, strict=True):
                pub.put(payload, attachment=signature(spec, key, payload))
        time.sleep(0.3)
        print(f"put {count * len(pubs)}", flush=True)
        return 0
    finally:
        for pub in pubs:
            pub.undeclare()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("config")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("open")
    listen = sub.add_parser("listen")
    listen.add_argument("--out", required=True)
    listen.add_argument("keys", nargs="+")
    put = sub.add_parser("put")
    put.add_argument("keys", nargs="+", help="put on each, in order")
    put.add_argument("--file")
    put.add_argument("--count", type=int, default=1)
    put.add_argument(
        "--wait-matching",
        action="store_true",
        help="declare a publisher per key and wait (10 s) until it sees a matching "
        "subscriber; exit 4 if it never does",
    )
    get = sub.add_parser("get")
    get.add_argument("key")
    get.add_argument("--timeout", type=float, default=3.0)
    args = parser.parse_args(argv)
    stop = stop_event_on_signals()
    try:
        session = zenoh.open(config(args.config))
    except zenoh.ZError as exc:
        print(f"open failed: {exc}", flush=True)
        return 3
    with session:
        print("opened", flush=True)
        if args.command == "listen":
            out = Path(args.out).open("a")  # noqa: SIM115 (closed after the subscribers)

            def on_sample(sample: zenoh.Sample) -> None:
                out.write(f"got {sample.key_expr} {len(sample.payload.to_bytes())}\n")
                out.flush()

            subs = [session.declare_subscriber(k, on_sample) for k in args.keys]
            print("ready", flush=True)
            while not stop.wait(0.1):
                pass
            for s in subs:
                s.undeclare()
            out.close()
        elif args.command == "put":
            payload = Path(args.file).read_bytes() if args.file else b"probe"
            if args.wait_matching:
                return put_when_matched(session, args.keys, payload, args.count, args.config)
            for _ in range(args.count):
                for key in args.keys:
                    session.put(
                        key,
                        payload,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        attachment=signature(args.config, key, payload),
                    )
            time.sleep(0.3)  # let the batch leave before the session closes
            print(f"put {args.count * len(args.keys)}", flush=True)
        elif args.command == "get":
            for reply in session.get(args.key, timeout=args.timeout):
                if reply.ok is not None:
                    print(
                        f"reply {reply.ok.key_expr} {len(reply.ok.payload.to_bytes())}", flush=True
                    )
                else:
                    print(f"error {reply.err.payload.to_string()}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
