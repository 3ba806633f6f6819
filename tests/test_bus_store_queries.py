"""The store over the bus: day closing, shard list and day contents for remote trainers;
the router's latest-model cache for late joiners."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh
from bus_stack import SITE, wait_until
from query_helpers import corrupt, handmade_model

from whyte.core import keys
from whyte.formats import day as day_format
from whyte.formats import day_list
from whyte.query import snapshot
from whyte.store.reader import ShardReader

pytestmark = pytest.mark.bus


def test_days_close_and_shards_are_served_over_the_bus(stack):
    stack.router()
    stack.store()
    stack.ingest()
    closed: list[str] = []
    with zenoh.open(stack.client_config()) as session:
        sub = session.declare_subscriber(
            keys.all_days_closed(SITE), lambda s: closed.append(str(s.key_expr))
        )
        alive: list[tuple[str, str]] = []
        token_sub = session.liveliness().declare_subscriber(
            keys.all_robots(SITE, "alive"),
            lambda s: alive.append((str(s.key_expr), str(s.kind))),
            history=True,
        )
        pub = stack.publisher("robot1", robots=1, per_day=3000.0, days=2.0)
        assert pub.wait(60) == 0, stack.logs()  # Tuesday's detections close Monday
        wait_until(lambda: len(alive) >= 2, 10, "the robot's token to come and go")
        assert [kind for _, kind in alive][:2] == ["SampleKind.PUT", "SampleKind.DELETE"]
        assert alive[0][0] == keys.alive(SITE, "robot1")
        token_sub.undeclare()
        # Monday closes on the watermark (Tuesday's detections), Tuesday, the robot's last
        # day, once the robot that watched it has left (its token gone); a sample may be
        # repeated when late records of a closed day were compacted in (detections and
        # coverage travel on separate keys, so their order is not kept across the two)
        both = {keys.day_closed(SITE, "2026-03-02"), keys.day_closed(SITE, "2026-03-03")}
        wait_until(lambda: set(closed) == both, 20, "both days to close", stack.logs)
        listing = [r.ok for r in session.get(keys.shards(SITE), timeout=5.0) if r.ok]
        days = day_list.decode(listing[0].payload.to_bytes())
        assert [d.day for d in days] == ["2026-03-02", "2026-03-03"]
        assert days[0].closed and days[1].closed
        replies = [
            r.ok for r in session.get(keys.shards(SITE) + "/2026-03-02", timeout=10.0) if r.ok
        ]
        assert len(replies) == 1
        remote = day_format.decode(replies[0].payload.to_bytes())
        sub.undeclare()
    local = ShardReader(stack.root / "data", SITE).read_day("2026-03-02")
    assert len(remote) == len(local) > 0
    assert np.array_equal(remote.t, local.t) and np.array_equal(remote.x, local.x)
    assert remote.robots == local.robots
    assert len(remote.coverage.t0) == len(local.coverage.t0) > 0


def test_router_keeps_the_highest_valid_model_for_late_joiners(stack):
    stack.router()
    key = keys.model(SITE, "main")
    model = handmade_model()
    v = {n: snapshot.dumps(model, n) for n in (1, 2, 3)}
    signer = stack.signer()
    with zenoh.open(stack.client_config()) as trainer:  # v3, then a corrupted one and a stale v1
        for payload in (v[1], v[2], v[3], corrupt(v[3]), v[1]):
            trainer.put(
                key,
                payload,
                congestion_control=zenoh.CongestionControl.BLOCK,
                attachment=signer.attachment(key, payload),
            )
    with zenoh.open(stack.client_config()) as late:  # the trainer is gone

        def latest():
            got = [r.ok for r in late.get(keys.all_models(SITE), timeout=2.0) if r.ok]
            return got and snapshot.snapshot_version(got[0].payload.to_bytes()) == 3

        wait_until(latest, 10, "the router to answer with version 3")
    assert stack.procs["router"].terminate(10) == 0
