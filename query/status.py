"""``whyte-query status`` and ``whyte-query fleet``: health, counters and live robots.

`status` sends one query on ``keys.all_status(site)`` (``whyte/<site>/status/**``,
or every site with ``--all``) and tables what each process answers (ingest,
store, trainer, query peers, routers and robot publishers all declare a
status queryable). `fleet` subscribes to the robots' liveliness tokens with
``history=True`` for a short window (the tokens already declared arrive at
once), then asks the robots' status queryables for their spool backlog and
last detection time.

The pure part (`status_rows`, `render_status`, `fleet_rows`, `render_fleet`,
`verdict`) turns decoded replies into rows and text; the bus part (`gather_status`,
`gather_fleet`) only collects.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime
from typing import Any

import zenoh

from whyte.core import keys

Status = dict[str, Any]
ORDER = ("router", "ingest", "store", "trainer", "query", "robot")
SERVICES = ("router", "ingest", "store", "trainer")  # what every site runs
ROBOT_RECENT_S = 86_400.0  # a robot the store heard from within a day is expected to answer


# -- key helpers ---------------------------------------------------------------------
def status_selector(site: str | None) -> str:
    """Every process's status key of one site, or of every site (None)."""
    return keys.all_status(site) if site else f"{keys.ROOT}/*/status/**"


def alive_selector(site: str | None) -> str:
    return keys.all_robots(site, "alive") if site else f"{keys.ROOT}/*/robots/*/alive"


def robot_status_selector(site: str | None) -> str:
    return f"{keys.ROOT}/{keys.check_segment(site, 'site') if site else '*'}/status/robot/*"


def parse_status_key(key: str) -> tuple[str, str, str] | None:
    """``whyte/<site>/status/<process>/<ident>`` -> (site, process, ident)."""
    parts = key.split("/")
    if len(parts) == 5 and parts[0] == keys.ROOT and parts[2] == "status":
        return parts[1], parts[3], parts[4]
    return None


def parse_alive_key(key: str) -> tuple[str, str] | None:
    """``whyte/<site>/robots/<robot>/alive`` -> (site, robot)."""
    parts = key.split("/")
    if len(parts) == 5 and parts[0] == keys.ROOT and parts[2] == "robots" and (parts[4] == "alive"):
        return parts[1], parts[3]
    return None


# -- pure: rows and text ---------------------------------------------------------------
def _n(status: Status, *names: str) -> int | None:
    """The sum of the named integer counters present, None if none is."""
    values = [status[n] for n in names if isinstance(status.get(n), int | float)]
    return int(sum(values)) if values else None


def _when(t: Any, now: float) -> str:
    if not isinstance(t, int | float):
        return "-"
    age = now - float(t)
    return (
        f"{age:.0f} s ago"
        if age < 3600
        else datetime.fromtimestamp(float(t), UTC).strftime("%Y-%m-%d %H:%M UTC")
    )


def _event_time(t: Any) -> str:
    if not isinstance(t, int | float):
        return "-"
    return datetime.fromtimestamp(float(t), UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _snapshot(status: Status, now: float) -> str:
    process = status.get("process")
    if process == "trainer":
        version = status.get("latest_version")
        return "-" if version is None else f"v{version} ({_when(status.get('latest_at'), now)})"
    if process == "query":
        version = status.get("version")
        return "-" if version is None else f"v{version}"
    if process == "router":
        return f"{status.get('models', 0)} cached"
    return ""


def _note(status: Status) -> str:
    process = status.get("process")
    if process == "store" and status.get("failing_s") is not None:
        return f"FAILING {status['failing_s']:.0f} s: {status.get('last_error', '')}"[:90]
    if process == "store" and status.get("quarantined"):
        days = ", ".join(q.get("day", "?") for q in status["quarantined"])
        return f"QUARANTINED {days} (whyte-store repair)"[:90]
    if process == "store" and isinstance(status.get("open_days"), list):
        return _open_days(status["open_days"])
    if process == "ingest" and status.get("misses"):
        return f"{status['misses']} zenoh misses (resent)"
    if process == "router":
        links = f"{status.get('routers', 0)} routers, {status.get('peers', 0)} peers linked"
        refused = _n(status, "models_forged", "model_deletes_refused")
        if refused:
            links += f"; {refused} forged models/deletes refused"
        return ("INSECURE (--insecure); " if status.get("insecure") else "") + links
    if process == "robot" and status.get("acks_forged"):
        return f"{status['acks_forged']} forged acks refused"
    if process == "robot" and status.get("retransmitted"):
        return f"{status['retransmitted']} retransmitted"
    if process == "query" and status.get("forged"):
        return f"{status['forged']} forged snapshots refused"
    return _waiting(status)


def _open_days(days: list[Any]) -> str:
    """'open: 2026-03-02 (robot1 connected)': the days that wait, and for whom."""
    parts = []
    for day in days:
        if not isinstance(day, dict) or not isinstance(day.get("day"), str):
            continue
        robots = [r for r in day.get("robots_connected") or () if isinstance(r, str)]
        why = f"{', '.join(robots)} connected" if robots else "watermark or idle"
        parts.append(f"{day['day'][:10]} ({why})")
    return f"open: {'; '.join(parts)}"[:90] if parts else ""


def _restarted(status: Status) -> str:
    restarts = _n(status, "restarts")
    return f"RESTARTED {restarts}x; " if restarts else ""


def _waiting(status: Status) -> str:
    return f"WAITING for {status['waiting_for']}"[:90] if status.get("waiting_for") else ""


def status_rows(replies: Mapping[str, Status], now: float | None = None) -> list[dict[str, Any]]:
    """One row per process, ordered by site, process kind and ident.

    Columns: received (messages in: ingest, store; robots: messages published),
    stored (store: messages; robots: messages acked), detections (stored or
    published), rejected, duplicates, backlog (robot spool; services: queue),
    errors, snapshot (trainer/query version, router cache), peak RSS, note.
    """
    now = time.time() if now is None else now
    rows = []
    for key, status in replies.items():
        parsed = parse_status_key(key)
        site, process, ident = parsed if parsed else ("?", str(status.get("process", "?")), key)
        robot = process == "robot"
        rows.append(
            {
                "site": site,
                "process": process,
                "ident": ident,
                "received": _n(status, "published") if robot else _n(status, "received"),
                "stored": _n(status, "acked") if robot else _n(status, "stored"),
                "detections": _n(status, "detections")
                if robot
                else _n(status, "stored_detections", "forwarded_detections"),
                "rejected": _n(status, "rejected"),
                "duplicates": _n(status, "duplicates"),
                "backlog": _n(status, "backlog") if robot else _n(status, "queue"),
                "errors": _n(
                    status,
                    "store_errors",
                    "callback_errors",
                    "internal_errors",
                    "invalid",
                    "ack_errors",
                    "errors",
                    "failed",
                    "model_errors",
                ),
                "snapshot": _snapshot(status, now),
                "peak_rss_mb": None
                if not isinstance(status.get("peak_rss"), int)
                else round(status["peak_rss"] / 1e6),
                "restarts": _n(status, "restarts"),
                "note": _restarted(status) + _note(status),
            }
        )
    rank = {p: i for i, p in enumerate(ORDER)}
    rows.sort(key=lambda r: (r["site"], rank.get(r["process"], len(ORDER)), r["ident"]))
    return rows


def _table(rows: list[dict[str, Any]], columns: list[tuple[str, str]]) -> str:
    cells = [[("-" if row[k] is None else str(row[k])) for k, _ in columns] for row in rows]
    heads = [h for _, h in columns]
    widths = [max([len(h)] + [len(c[i]) for c in cells]) for i, h in enumerate(heads)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(heads, widths, strict=True)).rstrip()]
    lines += [
        "  ".join(c.ljust(w) for c, w in zip(cell, widths, strict=True)).rstrip() for cell in cells
    ]
    return "\n".join(lines)


STATUS_COLUMNS = [
    ("site", "SITE"),
    ("process", "PROCESS"),
    ("ident", "IDENT"),
    ("received", "RECEIVED"),
    ("stored", "STORED"),
    ("detections", "DETECTIONS"),
    ("rejected", "REJECTED"),
    ("duplicates", "DUPS"),
    ("backlog", "BACKLOG"),
    ("errors", "ERRORS"),
    ("snapshot", "SNAPSHOT"),
    ("peak_rss_mb", "RSS_MB"),
    ("note", "NOTE"),
]


def render_status(rows: list[dict[str, Any]], selector: str) -> str:
    if not rows:
        return f"no process answered on {selector}"
    return _table(rows, STATUS_COLUMNS) + f"\n{len(rows)} processes answered on {selector}"


def missing(
    replies: Mapping[str, Status],
    sites: Iterable[str],
    now: float,
    expect: Iterable[str] = SERVICES,
) -> list[str]:
    """What the sites should have and did not answer: each expected service, and each
    robot a store heard from within `ROBOT_RECENT_S` (wall clock) that gave no status."""
    answered = {parsed[:2] for key in replies if (parsed := parse_status_key(key))}
    robots = {(p[0], p[2]) for key in replies if (p := parse_status_key(key)) and p[1] == "robot"}
    absent = []
    for site in sorted(set(sites)):
        absent += [f"{site} {kind}" for kind in expect if (site, kind) not in answered]
        for robot, seen in sorted(_robots_heard(replies, site).items()):
            if now - seen <= ROBOT_RECENT_S and (site, robot) not in robots:
                absent.append(f"{site} robot {robot} (last heard {_when(seen, now)})")
    return absent


def _robots_heard(replies: Mapping[str, Status], site: str) -> dict[str, float]:
    """robot -> when (wall clock) any store of `site` last heard from it; hostile input skipped."""
    heard: dict[str, float] = {}
    for key, status in replies.items():
        parsed = parse_status_key(key)
        seen = status.get("robots_heard")
        if not (parsed and parsed[:2] == (site, "store") and isinstance(seen, dict)):
            continue
        for robot, t in seen.items():
            if isinstance(robot, str) and keys.is_segment(robot) and isinstance(t, int | float):
                heard[robot] = max(float(t), heard.get(robot, float("-inf")))
    return heard


def verdict(replies: Mapping[str, Status], absent: Iterable[str] = ()) -> tuple[int, str]:
    """Exit code and reason: 1 when nothing answered, a store's writes are failing or it holds
    quarantined shards (damage waits for an operator: `whyte-store repair`), a trainer waits
    for its store, or something expected is missing (`absent`, from `missing`); every reason
    found, failures first."""
    if not replies:
        return 1, "no process answered"

    def keys_of(process: str, test) -> list[str]:
        return [k for k, s in replies.items() if s.get("process") == process and test(s)]

    failing = keys_of("store", lambda s: s.get("failing_s") is not None)
    damaged = keys_of("store", lambda s: s.get("quarantined"))
    waiting = [
        f"{k} (waiting for {replies[k]['waiting_for']})"
        for k in keys_of("trainer", lambda s: s.get("waiting_for"))
    ]
    absent = list(absent)
    reasons = [
        f"{label}: {', '.join(found)}"
        for label, found in (
            ("store writes failing", failing),
            ("store has quarantined shards (run whyte-store repair)", damaged),
            ("trainer not training", waiting),
            ("missing", absent),
        )
        if found
    ]
    return (1, "; ".join(reasons)) if reasons else (0, "ok")


def fleet_rows(
    alive: Iterable[tuple[str, str]], robot_status: Mapping[str, Status], now: float | None = None
) -> list[dict[str, Any]]:
    """One row per live robot (site, robot), with what its status queryable said."""
    now = time.time() if now is None else now
    rows = []
    for site, robot in sorted(set(alive)):
        status = robot_status.get(keys.status(site, "robot", robot), {})
        rows.append(
            {
                "site": site,
                "robot": robot,
                "alive": True,
                "last_detection": _event_time(status.get("last_detection_t")),
                "last_detection_t": status.get("last_detection_t"),
                "last_publish": _when(status.get("last_publish_at"), now),
                "last_publish_at": status.get("last_publish_at"),
                "backlog": status.get("backlog"),
                "backlog_bytes": status.get("backlog_bytes"),
                "published": status.get("published"),
                "acked": status.get("acked"),
                "answered": bool(status),
            }
        )
    return rows


FLEET_COLUMNS = [
    ("site", "SITE"),
    ("robot", "ROBOT"),
    ("last_detection", "LAST DETECTION"),
    ("last_publish", "PUBLISHED"),
    ("backlog", "BACKLOG"),
    ("published", "SENT"),
    ("acked", "ACKED"),
]


def render_fleet(rows: list[dict[str, Any]], selector: str) -> str:
    if not rows:
        return f"no robot alive on {selector}"
    sites = sorted({r["site"] for r in rows})
    per_site = ", ".join(f"{s}: {sum(r['site'] == s for r in rows)}" for s in sites)
    silent = [r["robot"] for r in rows if not r["answered"]]
    tail = f"\n{len(rows)} robots alive ({per_site})"
    if silent:
        tail += f"; no status from {', '.join(silent)}"
    return _table(rows, FLEET_COLUMNS) + tail


# -- bus: collect -------------------------------------------------------------------------
def gather_status(session: zenoh.Session, selector: str, timeout_s: float) -> dict[str, Status]:
    """Every reply to one status query (key -> decoded JSON); undecodable ones are noted."""
    replies: dict[str, Status] = {}
    for reply in session.get(
        selector, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE
    ):
        if reply.ok is None:
            continue
        key = str(reply.ok.key_expr)
        try:
            value = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            value = {"process": "?", "note": "undecodable status"}
        replies[key] = value if isinstance(value, dict) else {"value": value}
    return replies


def by_process(session: zenoh.Session, site: str, timeout_s: float = 2.0) -> dict[str, Status]:
    """One status per process kind of a site (`store`, `trainer`, ...): for tools and tests
    that run one process of each kind."""
    return {
        status.get("process", "?"): status
        for status in gather_status(session, status_selector(site), timeout_s).values()
    }


class _Alive:
    """Robots whose liveliness token is declared (PUT) and not yet gone (DELETE)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.robots: set[tuple[str, str]] = set()

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            parsed = parse_alive_key(str(sample.key_expr))
            if parsed is None:
                return
            with self.lock:
                if sample.kind == zenoh.SampleKind.DELETE:
                    self.robots.discard(parsed)
                else:
                    self.robots.add(parsed)
        except Exception:  # never raise into zenoh
            pass


def gather_fleet(
    session: zenoh.Session, site: str | None, window_s: float, timeout_s: float
) -> tuple[set[tuple[str, str]], dict[str, Status]]:
    alive = _Alive()
    sub = session.liveliness().declare_subscriber(
        alive_selector(site), alive.on_sample, history=True
    )
    try:
        time.sleep(window_s)  # history arrives at once; the window catches slow links
        statuses = gather_status(session, robot_status_selector(site), timeout_s)
    finally:
        sub.undeclare()
    with alive.lock:
        return set(alive.robots), statuses


# -- command line (registered in query.cli) -------------------------------------------------
PROG = "whyte-query"


def add_status_arguments(parser: Any) -> None:
    add_site_arguments(parser)
    parser.add_argument(
        "--expect",
        default=",".join(SERVICES),
        metavar="LIST",
        help="services every site must have answering, comma-separated (default "
        f"{','.join(SERVICES)}; empty: none); robots the store heard from in the last day "
        "are expected too",
    )


def add_site_arguments(parser: Any) -> None:
    parser.add_argument("--all", action="store_true", help="every site, not only --site")


def add_fleet_arguments(parser: Any) -> None:
    add_site_arguments(parser)
    parser.add_argument(
        "--window",
        type=float,
        default=1.0,
        metavar="SECONDS",
        help="how long to collect liveliness tokens (default 1 s)",
    )


def _session_and_site(args: Any) -> tuple[zenoh.Config, str | None, float]:
    """zenoh config, site (None = every site) and timeout from the common options."""
    from whyte.core.bus import zenoh_config
    from whyte.core.settings import load_for

    settings = load_for(args, {"site.id": getattr(args, "site", None)})
    site = None if getattr(args, "all", False) else settings.site.id
    timeout = getattr(args, "timeout", None)
    timeout = 3.0 if timeout is None else float(timeout)
    if not 0 < timeout < 3600:
        raise ValueError(f"--reply-timeout must be a positive number of seconds, got {timeout:g}")
    return zenoh_config(settings.bus, connect=getattr(args, "connect", None)), site, timeout


def _fail(message: str) -> int:
    import sys

    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def expected_services(text: str) -> list[str]:
    """`--expect`: process kinds, comma-separated (ValueError for an unknown one)."""
    kinds = [kind.strip() for kind in text.split(",") if kind.strip()]
    unknown = sorted(set(kinds) - set(ORDER))
    if unknown:
        raise ValueError(f"--expect: unknown process {unknown[0]!r} (one of {', '.join(ORDER)})")
    return kinds


def run_status(args: Any) -> int:
    """Print the status table (or JSON); exit 1 when something expected is missing or failing."""
    from whyte.core.bus import open_session
    from whyte.core.settings import ConfigError

    try:
        expect = expected_services(getattr(args, "expect", ",".join(SERVICES)))
        conf, site, timeout = _session_and_site(args)
        with open_session(conf) as session:
            replies = gather_status(session, status_selector(site), timeout)
    except (ConfigError, ValueError) as exc:
        return _fail(str(exc))
    sites = [site] if site else [p[0] for key in replies if (p := parse_status_key(key))]
    absent = missing(replies, sites, time.time(), expect)
    code, reason = verdict(replies, absent)
    rows = status_rows(replies)
    if getattr(args, "json", False):
        print(
            json.dumps(
                {
                    "selector": status_selector(site),
                    "ok": code == 0,
                    "reason": reason,
                    "missing": absent,
                    "rows": rows,
                    "status": replies,
                }
            )
        )
    else:
        print(render_status(rows, status_selector(site)))
        for what in absent:
            print(f"MISSING {what}")
        if code:
            print(f"not healthy: {reason}")
    return code


def run_fleet(args: Any) -> int:
    """Print the robots alive per site; exit 1 when none is."""
    from whyte.core.bus import open_session
    from whyte.core.settings import ConfigError

    window = float(args.window)
    if not 0 < window <= 60:
        return _fail(f"--window must be in (0, 60] seconds, got {window:g}")
    try:
        conf, site, timeout = _session_and_site(args)
        with open_session(conf) as session:
            alive, statuses = gather_fleet(session, site, window, timeout)
    except (ConfigError, ValueError) as exc:
        return _fail(str(exc))
    rows = fleet_rows(alive, statuses)
    if getattr(args, "json", False):
        sites: dict[str, int] = {}
        for row in rows:
            sites[row["site"]] = sites.get(row["site"], 0) + 1
        print(json.dumps({"selector": alive_selector(site), "sites": sites, "robots": rows}))
    else:
        print(render_fleet(rows, alive_selector(site)))
    return 0 if rows else 1


COMMANDS = {
    "status": (
        add_status_arguments,
        run_status,
        "health and counters of every process of the site (ingest, store, trainer, "
        "routers, query peers, robots)",
    ),
    "fleet": (
        add_fleet_arguments,
        run_fleet,
        "robots alive per site, with their last detection and spool backlog",
    ),
}
