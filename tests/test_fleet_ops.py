"""`whyte-query status` and `whyte-query fleet`: pure rows and text, then real processes."""

from __future__ import annotations

import json

import pytest
from bus_stack import SITE, Stack, wait_until

from whyte.core import keys
from whyte.query import status

NOW = 1_800_000_000.0


def test_status_rows_cover_every_process_kind_and_the_failing_store():
    replies = {
        keys.status(SITE, "store", "s1"): {
            "process": "store",
            "received": 10,
            "stored": 9,
            "stored_detections": 9000,
            "duplicates": 1,
            "store_errors": 4,
            "queue": 0,
            "peak_rss": 80_000_000,
            "failing_s": 3.2,
            "last_error": "No space left",
        },
        keys.status(SITE, "robot", "r1"): {
            "process": "robot",
            "published": 12,
            "acked": 9,
            "detections": 12000,
            "backlog": 3,
        },
        keys.status(SITE, "ingest", "i1"): {
            "process": "ingest",
            "received": 12,
            "rejected": 2,
            "duplicates": 0,
            "forwarded_detections": 10000,
        },
        keys.status(SITE, "trainer", "t1"): {
            "process": "trainer",
            "latest_version": 4,
            "latest_at": NOW - 30,
            "failed": 0,
        },
    }
    rows = status.status_rows(replies, now=NOW)
    assert [r["process"] for r in rows] == ["ingest", "store", "trainer", "robot"]
    store = rows[1]
    assert (store["stored"], store["errors"], store["peak_rss_mb"]) == (9, 4, 80)
    assert store["note"].startswith("FAILING 3 s")
    robot = rows[3]
    assert (robot["received"], robot["stored"], robot["backlog"]) == (12, 9, 3)
    assert rows[2]["snapshot"] == "v4 (30 s ago)"
    text = status.render_status(rows, "whyte/site1/status/**")
    assert "FAILING" in text and "4 processes answered" in text
    assert status.verdict(replies) == (
        1,
        f"store writes failing: {keys.status(SITE, 'store', 's1')}",
    )
    assert status.verdict({})[0] == 1


def test_a_store_with_quarantined_shards_is_not_healthy():
    key = keys.status(SITE, "store", "s1")
    damaged = {"process": "store", "stored": 3, "failing_s": None}
    damaged["quarantined"] = [{"day": "2026-03-04", "path": "q", "findings": ["bytes 0..4096"]}]
    (row,) = status.status_rows({key: damaged}, now=NOW)
    assert row["note"] == "QUARANTINED 2026-03-04 (whyte-store repair)"
    code, reason = status.verdict({key: damaged})
    assert code == 1 and "quarantined shards" in reason and key in reason
    assert status.verdict({key: {**damaged, "quarantined": []}}) == (0, "ok")


def test_status_knows_what_a_site_should_have_and_says_what_is_missing():
    heard = {"robot1": NOW - 60, "robot2": NOW - 2 * 86_400, "../x": NOW}  # hostile names skipped
    replies = {
        keys.status(SITE, "router", "r"): {"process": "router"},
        keys.status(SITE, "store", "s"): {"process": "store", "robots_heard": heard},
        keys.status(SITE, "trainer", "t"): {"process": "trainer", "restarts": 2},
    }
    absent = status.missing(replies, [SITE], NOW)
    assert absent == [f"{SITE} ingest", f"{SITE} robot robot1 (last heard 60 s ago)"]
    code, reason = status.verdict(replies, absent)
    assert code == 1 and reason == f"missing: {', '.join(absent)}"
    replies[keys.status(SITE, "ingest", "i")] = {"process": "ingest"}
    replies[keys.status(SITE, "robot", "robot1")] = {"process": "robot"}
    assert status.missing(replies, [SITE], NOW) == []
    assert status.verdict(replies, []) == (0, "ok")
    assert status.missing(replies, ["other"], NOW, expect=["store"]) == ["other store"]
    trainer = next(r for r in status.status_rows(replies, NOW) if r["process"] == "trainer")
    assert trainer["restarts"] == 2 and trainer["note"].startswith("RESTARTED 2x")


def test_status_says_which_days_wait_and_for_whom():
    key = keys.status(SITE, "store", "s")
    days = [{"day": "2026-03-02", "robots_connected": ["robot1"]}, {"day": "2026-03-03"}, 7]
    (row,) = status.status_rows({key: {"process": "store", "open_days": days}}, NOW)
    assert row["note"] == "open: 2026-03-02 (robot1 connected); 2026-03-03 (watermark or idle)"


def test_a_trainer_waiting_for_its_store_is_not_healthy():
    key = keys.status(SITE, "trainer", "t")
    waiting = {"process": "trainer", "waiting_for": "the store: no store answered"}
    code, reason = status.verdict({key: waiting})
    assert code == 1 and "waiting for the store" in reason
    (row,) = status.status_rows({key: waiting}, NOW)
    assert row["note"] == "WAITING for the store: no store answered"
    with pytest.raises(ValueError, match="unknown process 'stroe'"):
        status.expected_services("store,stroe")
    assert status.expected_services("") == []


def test_fleet_rows_join_liveliness_and_robot_status():
    statuses = {
        keys.status("a", "robot", "r1"): {
            "backlog": 2,
            "last_detection_t": NOW - 5,
            "last_publish_at": NOW - 1,
            "published": 7,
        }
    }
    rows = status.fleet_rows({("a", "r1"), ("b", "r9")}, statuses, now=NOW)
    assert [(r["site"], r["robot"], r["backlog"], r["answered"]) for r in rows] == [
        ("a", "r1", 2, True),
        ("b", "r9", None, False),
    ]
    assert rows[0]["last_publish"] == "1 s ago"
    text = status.render_fleet(rows, "whyte/*/robots/*/alive")
    assert "2 robots alive (a: 1, b: 1); no status from r9" in text


def test_key_parsing():
    assert status.parse_status_key("whyte/s/status/store/x") == ("s", "store", "x")
    assert status.parse_status_key("whyte/s/models/main") is None
    assert status.parse_alive_key("whyte/s/robots/r1/alive") == ("s", "r1")
    assert status.status_selector(None) == "whyte/*/status/**"


# -- real processes --------------------------------------------------------------------


def query(stack: Stack, *argv: str) -> tuple[int, str, str]:
    done = stack.whyte_query(*argv, "--reply-timeout", "3")
    return done.returncode, done.stdout, done.stderr


def query_json(stack: Stack, *argv: str) -> dict:
    code, out, err = query(stack, *argv, "--json")
    assert out.strip(), f"exit {code}: {err}\n{stack.logs()}"
    return json.loads(out)


@pytest.mark.bus
def test_status_and_fleet_with_real_processes(stack):
    stack.router()
    stack.store()
    stack.ingest()
    trainer = stack.start("trainer", "-m", "whyte.trainer", "serve", "--config", str(stack.config))
    wait_until(
        lambda: "serving site" in trainer.log() or not trainer.alive(),
        30,
        "the trainer to serve",
        trainer.log,
    )
    try:
        check_status_and_fleet(stack)
    finally:
        trainer.terminate(20)  # SIGTERM: the trainer also stops its fit worker


def check_status_and_fleet(stack: Stack) -> None:
    for robot in ("robot1", "robot2"):  # ~9 h of watched event time in ~18 s
        stack.publisher(robot, "--speed", "1800")

    def everyone() -> dict | None:
        doc = query_json(stack, "status")
        kinds = sorted(r["process"] for r in doc["rows"])
        robots_sent = all(r["received"] for r in doc["rows"] if r["process"] == "robot")
        stored = any(r["process"] == "store" and r["stored"] for r in doc["rows"])
        full = kinds == ["ingest", "robot", "robot", "router", "store", "trainer"]
        return doc if full and robots_sent and stored else None

    doc = wait_until(everyone, 40, "every process to answer with counters", stack.logs)
    assert doc["ok"] and doc["selector"] == f"whyte/{SITE}/status/**"
    store = next(s for s in doc["status"].values() if s["process"] == "store")
    assert store["store_errors"] == 0 and store["failing_s"] is None and store["peak_rss"] > 0
    ingest_status = doc["status"][keys.status(SITE, "ingest", "ingest")]
    assert ingest_status["received"] >= 1 and ingest_status["rejected"] == 0
    code, text, _ = query(stack, "status")
    assert code == 0 and "6 processes answered" in text and "robot1" in text

    fleet = query_json(stack, "fleet")
    assert fleet["sites"] == {SITE: 2}, fleet
    for row in fleet["robots"]:
        assert row["answered"] and row["last_detection_t"] > 1.7e9
        assert isinstance(row["backlog"], int)
    code, text, _ = query(stack, "fleet", "--all")
    assert code == 0 and "2 robots alive (site1: 2)" in text

    stack.procs["pub-robot2"].kill9()  # liveliness DELETE arrives at once on a kill
    fleet = wait_until(
        lambda: (d := query_json(stack, "fleet"))["sites"] == {SITE: 1} and d,
        15,
        "robot2 to leave the fleet",
        stack.logs,
    )
    assert [r["robot"] for r in fleet["robots"]] == ["robot1"]


@pytest.mark.bus
def test_status_says_so_when_nothing_answers(stack):
    stack.router()
    code, out, _ = query(stack, "status")
    assert code == 1 and "1 processes answered" in out  # the router itself, and no more
    assert f"MISSING {SITE} store" in out and "not healthy: missing: site1 ingest," in out
    code, out, _ = query(stack, "status", "--expect", "router")
    assert code == 0, out
    code, out, _ = query(stack, "status", "--site", "elsewhere")
    assert code == 1 and "no process answered on whyte/elsewhere/status/**" in out
    code, out, _ = query(stack, "fleet", "--window", "0.3")
    assert code == 1 and "no robot alive" in out
    code, _, err = query(stack, "fleet", "--window", "-1")
    assert code == 2 and err.count("\n") == 1 and "--window" in err


@pytest.mark.bus
def test_two_linked_site_routers_show_the_whole_fleet(stack, tmp_path):
    """A second site's router linked with --connect: its robots and router are listed through
    the first site's router (`fleet --all`, `status --all`)."""
    from bus_stack import free_port

    stack.router()
    port = free_port()
    other = tmp_path / "other.toml"
    other.write_text(
        stack.config.read_text()
        .replace(stack.endpoint, f"tcp/127.0.0.1:{port}")
        .replace('id = "site1"', 'id = "site2"')
    )
    router2 = stack.start(
        "router2",
        "-m",
        "whyte.deploy.router",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--config",
        str(other),
        "--connect",
        stack.endpoint,
        "--ident",
        "r2",
    )
    wait_until(
        lambda: "linked to" in router2.log() or not router2.alive(),
        20,
        "the second router",
        router2.log,
    )
    robot = stack.start(
        "pub-far",
        "-m",
        "whyte.ingest",
        "publish",
        "--config",
        str(other),
        "--robot",
        "robot1",
        "--sim",
        "--robots",
        "1",
        "--start",
        "2026-03-02",
        "--speed",
        "600",
        "--per-day",
        "3000",
    )

    def both() -> dict | None:
        assert robot.alive(), robot.log()
        doc = query_json(stack, "fleet", "--all")
        return doc if doc["sites"] == {"site2": 1} else None

    fleet = wait_until(both, 30, "the far robot through the router link", stack.logs)
    assert fleet["robots"][0]["robot"] == "robot1" and fleet["robots"][0]["answered"]
    doc = query_json(stack, "status", "--all")
    kinds = sorted((r["site"], r["process"]) for r in doc["rows"])
    assert kinds == [("site1", "router"), ("site2", "robot"), ("site2", "router")], kinds
    far = doc["status"][keys.status("site2", "router", "r2")]
    assert far["connect"] == [stack.endpoint] and far["routers"] == 1
    robot.kill9()
