"""`whyte-trainer run-once` from local shards, with progress, and its one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from whyte.formats import wire
from whyte.ingest.sim import BOUNDS, Simulator
from whyte.query import snapshot
from whyte.query.coverage import WeekCoverage
from whyte.store.engine import ShardStore

REPO = Path(__file__).resolve().parents[1]
MONDAY = 1772409600.0  # 2026-03-02 00:00 UTC


def closed_shards(data_dir: Path, days: int) -> None:
    sample = Simulator(seed=2, detections_per_day=3000).sample(MONDAY, days)
    shards = ShardStore(data_dir, "site1", "UTC", grace_s=0.0)
    for seq, (t0, t1) in enumerate(sample.coverage):
        keep = (sample.t >= t0) & (sample.t < t1)
        shards.append(
            wire.DetectionBatch(
                site="site1",
                robot="r1",
                frame="map",
                seq=2 * seq,
                t=sample.t[keep],
                x=sample.x[keep],
                y=sample.y[keep],
            )
        )
        shards.append(
            wire.CoverageReport(
                site="site1", robot="r1", seq=2 * seq + 1, t0=t0, t1=t1, area=BOUNDS
            )
        )
    shards.flush()
    shards.close_days_before(MONDAY + days * 86400.0)
    shards.close()


def run_once(config: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "whyte.trainer", "run-once", "--config", str(config), *extra],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )


def write_config(tmp_path: Path) -> Path:
    config = tmp_path / "whyte.toml"
    config.write_text(
        f'[site]\nkeys_dir = "{tmp_path / "keys"}"\n'
        f'[store]\ndata_dir = "{tmp_path / "data"}"\n'
        f'[trainer]\nsource = "local"\nsnapshot_dir = "{tmp_path / "snap"}"\n'
        "[model]\nmax_periods = 1\n"
    )
    return config


def test_run_once_fits_the_closed_days_and_writes_a_snapshot(tmp_path):
    closed_shards(tmp_path / "data", 3)
    done = run_once(write_config(tmp_path), "--out", str(tmp_path / "model.whyte"))
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["version"] == 1 and not summary["published"]
    assert summary["validated_days"] == ["2026-03-02", "2026-03-03"]
    assert summary["holdout_day"] == "2026-03-04"  # compared on it, then refitted with it
    assert summary["train_days"] == ["2026-03-02", "2026-03-03", "2026-03-04"]
    assert "training on 2 day(s)" in done.stderr and "period" in done.stderr  # progress lines
    model = snapshot.loads((tmp_path / "model.whyte").read_bytes())
    assert model.metadata["trained_through"] == "2026-03-04"
    # the config's site, area and zone, and the hours the two days were watched
    meta = model.metadata
    assert (meta["site"], meta["area"], meta["tz"]) == ("site1", "main", "UTC")
    assert WeekCoverage.from_plain(meta["week"]).hours()["observed"] > 0


def test_run_once_without_closed_days_says_so_in_one_line(tmp_path):
    (tmp_path / "data").mkdir()
    done = run_once(write_config(tmp_path))
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "whyte-trainer run-once: error: no closed days to train on"
    ]
