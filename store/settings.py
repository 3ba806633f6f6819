"""Settings read by the store (data directory, sync policy, day closing).

Registered in the shared registry of `query.settings`; `[store] data_dir = …`
in TOML, `WHYTE_STORE_DATA_DIR` in the environment.
"""

from __future__ import annotations

from whyte.query.core.settings import register

register(
    "store.data_dir", "data", "Directory of the shards (`<data_dir>/<site>/<YYYY-MM-DD>.shard`)."
)
register(
    "store.sync_every_records",
    500,
    "Flush and fsync after this many appended records (a record = one message part).",
)
register(
    "store.sync_every_bytes", 16 * 1024 * 1024, "Flush and fsync when this many bytes are buffered."
)
register(
    "store.sync_every_s",
    0.2,
    "Flush and fsync when the oldest buffered record is this old (seconds).",
)
register(
    "store.fsync",
    True,
    "fsync shard files on flush (off: data survives a process kill, not a power cut).",
)
register(
    "store.close_grace_s",
    3600.0,
    "A day closes when event time passes its local end by this many seconds.",
)

# -- `whyte-store serve` on the bus (docs/datapath-bus.md) ------------------------------------
register(
    "store.queue", 512, "Serve: bounded queue between the zenoh callback and the writer (messages)."
)
register(
    "store.ack_repeat_s",
    2.0,
    "Serve: every robot's ack is republished this often (restarted robots learn their state).",
)
register("store.progress_s", 5.0, "Serve: seconds between progress lines on stderr.")
register(
    "store.error_exit_s",
    30.0,
    "Serve: exit 1 when shard writes keep failing this long (a restart recovers).",
)
register("store.ident", "", "Store process id in its status key; empty = <host>-<pid>.")
