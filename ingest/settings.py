"""Settings read by ingest (validation limits, dead letters).

Registered in the shared registry of `query.settings`; `[ingest] max_batch = …`
in TOML, `WHYTE_INGEST_MAX_BATCH` in the environment.
"""

from __future__ import annotations

from query.settings import register

register("ingest.max_future_s", 3600.0,
         "Reject detections/coverage stamped more than this many seconds after the ingest clock.")
register("ingest.max_past_s", 400 * 86_400.0,
         "Reject detections/coverage stamped more than this many seconds before the ingest clock.")
register("ingest.max_batch", 100_000, "Most detections accepted in one batch.")
register("ingest.max_bytes", 4 * 1024 * 1024, "Largest message accepted, in bytes.")
register("ingest.max_span_s", 86_400.0, "Longest coverage report (t1 - t0) accepted, seconds.")
register("ingest.dead_letter_dir", "dead-letters",
         "Directory of the dead-letter files (rejected messages, raw bytes + reason).")
register("ingest.dead_letter_max_raw_bytes", 65_536,
         "Raw bytes kept per dead letter (the rest is cut; the original length is recorded).")
register("ingest.dead_letter_max_total_bytes", 256 * 1024 * 1024,
         "Dead-letter bytes one ingest process writes at most; beyond, letters are only counted.")
