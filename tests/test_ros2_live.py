"""whyte-ingest ros2 over a real zenoh router: rosbags-encoded CDR on rmw_zenoh keys."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
import ros2_helpers as rh
import zenoh
from bus_stack import sorted_rows, stored_detections, wait_until

from whyte.formats.dead_letters import DeadLetter, read_dead_letters
from whyte.ros import bags, rmw

pytestmark = pytest.mark.bus

STACK_SETTINGS = {
    "site": {"bounds": [-8.0, 12.0, -4.0, 17.0]},
    "ingest": {"batch_size": 50, "batch_age_s": 0.2},
}
PEOPLE_HASH = "RIHS01_" + "ab" * 32  # any hash: the subscription matches it by wildcard


def _put(session, key: str, raw: bytes, seq: int, gid: bytes, attachment: bytes | None = None):
    att = rmw.encode_attachment(rmw.Attachment(seq, time.time_ns(), gid))
    session.put(
        key,
        bytes(raw),
        attachment=att if attachment is None else attachment,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


def test_live_people_stored_exactly_once_bad_ones_dead_lettered(stack):
    store = rh.typestore()
    stack.router()
    stack.store()
    stack.ingest()
    proc = stack.start(
        "ros2",
        "-m",
        "whyte.ingest",
        "ros2",
        "--config",
        str(stack.config),
        "--robot",
        "rosbot",
        "--topic",
        "/people",
        "--type",
        bags.PEOPLE,
    )
    key = f"0/people/people_msgs::msg::dds_::People_/{PEOPLE_HASH}"
    rng = np.random.default_rng(11)
    t0 = time.time() - 60.0
    want, tokens = [], []
    with zenoh.open(stack.client_config()) as session:
        watcher = session.liveliness().declare_subscriber(
            "@ros2_lv/0/**", lambda s: tokens.append(str(s.key_expr)), history=True
        )
        try:
            wait_until(lambda: any("/MS/" in k for k in tokens), 30, "the MS liveliness token")
            gid_a, gid_b = bytes(range(16)), bytes(range(16, 32))
            for i in range(120):
                t = t0 + 0.5 * i
                xy = [tuple(rng.uniform(-3, 3, 2)) for _ in range(i % 5)]
                raw = store.serialize_cdr(rh.people(store, t, xy), bags.PEOPLE)
                gid = gid_a if i % 2 else gid_b
                _put(session, key, raw, i // 2 + 1, gid)
                want += [(t, x, y) for x, y in xy]
                if i == 40:  # a zenoh-level repeat of that message: dropped once
                    _put(session, key, raw, i // 2 + 1, gid)
            bad_frame = store.serialize_cdr(rh.people(store, t0, [(1, 1)], "laser"), bags.PEOPLE)
            _put(session, key, bad_frame, 500, gid_a)
            poses = store.serialize_cdr(rh.pose_array(store, t0, [(1, 1)]), bags.POSE_ARRAY)
            _put(
                session,
                f"0/people/geometry_msgs::msg::dds_::PoseArray_/{PEOPLE_HASH}",
                poses,
                501,
                gid_a,
            )
            _put(session, key, b"\x00\x01\x00\x00garbage", 502, gid_a)
            _put(session, key, raw, 503, gid_a, attachment=b"\x05hello")
            far = store.serialize_cdr(rh.people(store, t0, [(50.0, 1.0)]), bags.PEOPLE)
            _put(session, key, far, 504, gid_a)
            wait_until(lambda: _stored(stack) >= len(want), 30, "every detection stored")
            wait_until(
                lambda: len(_letters(stack)) >= 5, 30, "the bad ones dead-lettered", stack.logs
            )
        finally:
            watcher.undeclare()
    assert proc.terminate(30) == 0, stack.logs()
    log = proc.log()
    assert f"positions {len(want)}" in log, log
    for counter, n in (
        ("duplicates", 1),
        ("wrong_type", 1),
        ("wrong_frame", 1),
        ("undecodable", 1),
        ("bad_attachment", 1),
        ("outside", 1),
        ("rejected", 5),
        ("queue_full", 0),
    ):
        assert re.search(rf"\b{counter} {n}\b", log), (counter, log)
    letters = _letters(stack)
    assert len(letters) == 5, letters
    assert any("frame 'laser'" in str(letter.reason) for letter in letters)
    for name in ("ingest", "store", "router"):
        assert stack.procs[name].terminate(10) == 0
    have = stored_detections(stack.root / "data")["rosbot"]
    assert have.shape == (len(want), 3)
    assert np.allclose(sorted_rows(have), sorted_rows(np.array(want)), rtol=0, atol=1e-6)


def _stored(stack) -> int:
    try:
        return len(stored_detections(stack.root / "data").get("rosbot", ()))
    except Exception:  # a shard being written
        return 0


def _letters(stack) -> list[DeadLetter]:
    return list(read_dead_letters(stack.root / "dead"))
