"""Test helper process: publishes snapshot files on a model key, then answers its queryable.

    python tests/query_publisher.py --connect tcp/127.0.0.1:PORT --key KEY
        [--serve FILE] [--subscribers N] [--keys DIR|none] FILE...

Waits until N subscribers match the key (so nothing is published into the
void), publishes each FILE in order (raw bytes, corrupted ones included),
prints ``published <count>``, then keeps a queryable on KEY answering with
the bytes of ``--serve`` (the latest valid snapshot, as a trainer would)
until stdin is closed or SIGTERM. Each snapshot is signed as the site's
trainer with the key in ``--keys DIR`` (made there if absent), or not at all
with ``--keys none``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path

import zenoh

from whyte.core.bus import encoding, stop_event_on_signals
from whyte.core.processes import wait_until
from whyte.core.signing import Signer, ensure_key, site_of


def matched(publisher: zenoh.Publisher, stop: threading.Event, timeout_s: float = 15.0) -> bool:
    """Whether a subscriber matches the key within `timeout_s` (and before a stop)."""
    try:
        wait_until(
            lambda: publisher.matching_status.matching or stop.is_set(),
            timeout_s,
            "a matching subscriber",
            interval_s=0.02,
        )
    except TimeoutError:
        return False
    return not stop.is_set()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--connect", required=True)
    parser.add_argument("--key", required=True)
    parser.add_argument("--serve", help="snapshot file the queryable answers with")
    parser.add_argument(
        "--subscribers",
        type=int,
        default=1,
        help="wait for a matching subscriber before publishing (0: do not)",
    )
    parser.add_argument("--keys", default="none", help="keys directory to sign with, or none")
    parser.add_argument("files", nargs="*")
    args = parser.parse_args(argv)
    stop = stop_event_on_signals()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    served = Path(args.serve).read_bytes() if args.serve else None
    enc = encoding("whyte-model/1")
    signer = Signer(
        None
        if args.keys == "none"
        else ensure_key(Path(args.keys), site_of(args.key), "trainer")[0],
        "trainer",
    )

    def on_query(query: zenoh.Query) -> None:
        if served is not None:
            query.reply(
                args.key, served, encoding=enc, attachment=signer.attachment(args.key, served)
            )

    with zenoh.open(conf) as session:
        queryable = session.declare_queryable(args.key, on_query, complete=True)
        publisher = session.declare_publisher(
            args.key, encoding=enc, congestion_control=zenoh.CongestionControl.BLOCK
        )
        if args.subscribers and not matched(publisher, stop):
            print("no subscriber matched", flush=True)
            return 1
        for name in args.files:
            data = Path(name).read_bytes()
            publisher.put(data, attachment=signer.attachment(args.key, data))
        print(f"published {len(args.files)}", flush=True)
        stop.wait()
        publisher.undeclare()
        queryable.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
