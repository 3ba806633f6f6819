"""Settings read by ingest (validation limits, dead letters).

Registered in the shared registry of `query.settings`; `[ingest] max_batch = …`
in TOML, `WHYTE_INGEST_MAX_BATCH` in the environment.
"""

from __future__ import annotations

from whyte.query.core.settings import register

register(
    "ingest.max_future_s",
    3600.0,
    "Reject detections/coverage stamped more than this many seconds after the ingest clock.",
)
register(
    "ingest.max_past_s",
    400 * 86_400.0,
    "Reject detections/coverage stamped more than this many seconds before the ingest clock.",
)
register("ingest.max_batch", 100_000, "Most detections accepted in one batch.")
register("ingest.max_bytes", 4 * 1024 * 1024, "Largest message accepted, in bytes.")
register("ingest.max_span_s", 86_400.0, "Longest coverage report (t1 - t0) accepted, seconds.")
register(
    "ingest.dead_letter_dir",
    "dead-letters",
    "Directory of the dead-letter files (rejected messages, raw bytes + reason).",
)
register(
    "ingest.dead_letter_max_raw_bytes",
    65_536,
    "Raw bytes kept per dead letter (the rest is cut; the original length is recorded).",
)
register(
    "ingest.dead_letter_max_total_bytes",
    256 * 1024 * 1024,
    "Dead-letter bytes one ingest process writes at most; beyond, letters are only counted.",
)

# -- bus processes: the robot publisher and `whyte-ingest serve` (docs/datapath-bus.md) ------
register("ingest.robot", "robot1", "Robot name of `whyte-ingest publish` (one key segment).")
register("ingest.frame", "map", "Frame name written into published detection batches.")
register("ingest.batch_size", 1000, "Publisher: most detections per batch.")
register(
    "ingest.batch_age_s",
    1.0,
    "Publisher: a batch spans at most this much event time before it is sent (latency).",
)
register(
    "ingest.coverage_interval_s",
    300.0,
    "Publisher: watched spans are reported in chunks cut at multiples of this (event s).",
)
register(
    "ingest.spool_dir",
    "spool",
    "Publisher: root of the disk spools (one directory per site and robot below it).",
)
register(
    "ingest.spool_max_bytes",
    64 * 1024 * 1024,
    "Publisher: unacknowledged bytes kept at most; the publisher waits when full.",
)
register(
    "ingest.window_bytes",
    8 * 1024 * 1024,
    "Publisher: sent but unacknowledged bytes at most (flow control; the rest waits in the spool).",
)
register(
    "ingest.spool_segment_bytes", 4 * 1024 * 1024, "Publisher: size of one spool segment file."
)
register(
    "ingest.spool_fsync",
    True,
    "Publisher: fsync the spool after each message (off: survives a process kill, not a "
    "power cut).",
)
register(
    "ingest.retransmit_s",
    5.0,
    "Publisher: resend a spooled message unacknowledged this long (doubling, up to 16x).",
)
register("ingest.cache_samples", 256, "Publisher: advanced-publisher cache (samples per key).")
register(
    "ingest.ack_timeout_s",
    120.0,
    "Publisher: after the last message, wait this long for acks before exiting 1.",
)
register("ingest.progress_s", 2.0, "Publisher and ingest: seconds between progress lines.")
register("ingest.ident", "", "Ingest process id in its status key; empty = <host>-<pid>.")
register(
    "ingest.history_samples",
    256,
    "Ingest: history fetched per publisher when it (or ingest) joins late.",
)
register("ingest.queue", 256, "Ingest: bounded queue between the zenoh callback and the worker.")
register(
    "ingest.dedup_size",
    16_384,
    "Ingest: (robot, seq, attempt) ids remembered to drop zenoh-level replays.",
)
