"""Smoke variant of bench/soak_fleet.py: 4 robots over 2 sites, 2 faults, ~25 s.

Opt-in (keeps the default suite fast): ``WHYTE_SOAK=1 pytest tests/test_fleet_ops_soak.py``.
The full soak (20 robots, 250,000 detections/s, every fault) is ``python bench/soak_fleet.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = [
    pytest.mark.bus,
    pytest.mark.skipif(
        not os.environ.get("WHYTE_SOAK"), reason="opt-in: set WHYTE_SOAK=1 (about 25 s)"
    ),
]


def test_soak_smoke_loses_and_duplicates_nothing(tmp_path):
    out = tmp_path / "soak.json"
    env = {k: v for k, v in os.environ.items() if not k.startswith("WHYTE_")}
    done = subprocess.run(
        [
            sys.executable,
            "bench/soak_fleet.py",
            "--robots",
            "4",
            "--seconds",
            "10",
            "--rate",
            "20000",
            "--faults",
            "store,router",
            "--seed",
            "3",
            "--json",
            str(out),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert doc["detections"] == 200_000 and doc["lost"] == 0 and doc["duplicated"] == 0
    assert sorted(f["fault"] for f in doc["faults"]) == ["router", "store"]
    assert all(f["recover_s"] is not None for f in doc["faults"]), doc["faults"]
    assert doc["robot_exit_codes"] == [0]
