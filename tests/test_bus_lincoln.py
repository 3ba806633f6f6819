"""Replay of a real Lincoln file through the bus, re-timed: the shards hold its rows."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from bus_stack import sorted_rows, stored_detections

pytestmark = [pytest.mark.bus, pytest.mark.lincoln]

LINCOLN = Path(__file__).resolve().parents[2] / "shared" / "data" / "lincoln" / "2017-05-25.txt"


STACK_SETTINGS = {"site": {"bounds": [-8.0, 12.0, -4.0, 17.0]}}


def test_lincoln_file_replayed_exactly_once(stack):
    if not LINCOLN.exists():
        pytest.skip(f"Lincoln sample data absent: {LINCOLN} (see ../shared/data/lincoln)")
    part = stack.root / "lincoln-part.txt"
    lines = LINCOLN.read_text().splitlines()[:4000]
    part.write_text("\n".join(lines) + "\n")
    raw = np.loadtxt(part, usecols=(0, 1, 2))
    stack.router()
    stack.store()
    stack.ingest()
    pub = stack.start(
        "pub-lincoln",
        "-m",
        "whyte.ingest",
        "publish",
        "--config",
        str(stack.config),
        "--robot",
        "lincoln1",
        "--file",
        str(part),
        "--start",
        "2026-03-05",
        "--speed",
        "0",
    )
    assert pub.wait(60) == 0, stack.logs()
    for name in ("ingest", "store", "router"):
        assert stack.procs[name].terminate(10) == 0
    first_day = datetime.fromtimestamp(raw[0, 0], UTC).replace(
        hour=0, minute=0, second=0, microsecond=0
    )
    offset = datetime(2026, 3, 5, tzinfo=UTC).timestamp() - first_day.timestamp()
    want = raw + np.array([offset, 0.0, 0.0])
    have = stored_detections(stack.root / "data")["lincoln1"]
    assert have.shape == want.shape
    assert np.allclose(sorted_rows(have), sorted_rows(want), rtol=0, atol=1e-6)
