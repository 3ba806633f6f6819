"""whyte-store ls | verify | export, including bad input (exit 2, one line, no traceback)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from whyte.formats.wire import CoverageReport, DetectionBatch
from whyte.store.cli import main
from whyte.store.engine import ShardStore
from whyte.store.framing import FRAME, scan_file

TZ = "Europe/Paris"
T0 = datetime(2026, 3, 4, 9, 0, tzinfo=ZoneInfo(TZ)).timestamp()
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def data_dir(tmp_path: Path) -> Path:
    rng = np.random.default_rng(3)
    with ShardStore(tmp_path, "s1", TZ) as s:
        for seq in range(4):
            n = 25
            s.append(
                DetectionBatch(
                    "s1",
                    f"r{seq % 2}",
                    "map",
                    seq // 2,
                    T0 + seq * 86_400 // 2 + np.sort(rng.uniform(0, 60, n)),
                    rng.uniform(-8, 10, n),
                    rng.uniform(-2, 15, n),
                )
            )
        s.append(CoverageReport("s1", "r0", 2, T0, T0 + 7200, (-8, 10, -2, 15)))
    return tmp_path


def run(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    code = main(list(argv), out=out)
    return code, out.getvalue()


def common(data_dir: Path) -> list[str]:
    return ["--data-dir", str(data_dir), "--site", "s1", "--set", f"site.tz={TZ}"]


def test_ls_human_and_json(data_dir):
    code, text = run("ls", *common(data_dir))
    assert code == 0
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["day", "detections"]
    assert lines[1].split()[:5] == ["2026-03-04", "50", "2", "2.00", "no"]
    assert lines[2].split()[:2] == ["2026-03-05", "50"]
    code, text = run("ls", "--json", *common(data_dir))
    days = json.loads(text)
    assert code == 0 and [d["day"] for d in days] == ["2026-03-04", "2026-03-05"]
    assert days[0]["robots"] == ["r0", "r1"] and days[0]["coverage_s"] == 7200


def test_verify_clean_then_crc_flip_then_torn(data_dir):
    assert run("verify", *common(data_dir))[0] == 0
    shard = data_dir / "s1" / "2026-03-04.shard"
    scan, _ = scan_file(shard)
    offset, length = scan.records[1]
    raw = bytearray(shard.read_bytes())
    raw[offset + FRAME.size + length - 3] ^= 0x01
    shard.write_bytes(bytes(raw))
    code, text = run("verify", *common(data_dir))
    assert code == 1 and "2026-03-04: BAD" in text and "not a valid record" in text
    other = data_dir / "s1" / "2026-03-05.shard"
    os.truncate(other, other.stat().st_size - 5)
    code, text = run("verify", "--json", *common(data_dir))
    report = json.loads(text)
    assert code == 1 and not report["ok"]
    torn = {s["day"]: s["torn_bytes"] for s in report["shards"]}
    assert torn["2026-03-05"] > 0 and torn["2026-03-04"] == 0


def test_export_text_is_lincoln_compatible(data_dir):
    code, text = run("export", "2026-03-04", *common(data_dir))
    assert code == 0
    lines = text.splitlines()
    # the header spans what was watched (the coverage report, 09:00-11:00) and every
    # detection (a second robot's batch at 21:00 without coverage), not the whole day
    assert lines[3] == f"# coverage {T0:.6f} {T0 + 7200:.6f}"
    assert lines[1].split() == ["-8", "10"] and lines[2].split() == ["-2", "15"]
    table = np.loadtxt(io.StringIO("\n".join(lines[4:])))
    assert table.shape == (50, 3) and np.all(np.diff(table[:, 0]) >= 0)
    assert [float(v) for v in lines[0].split()] == pytest.approx(
        [T0, max(T0 + 7200, table[-1, 0])], abs=1e-6
    )


def test_export_csv_json_and_expand(data_dir):
    code, text = run("export", "2026-03-04", "--format", "csv", *common(data_dir))
    lines = text.splitlines()
    assert code == 0 and lines[0] == f"# coverage {T0:.6f} {T0 + 7200:.6f}"
    assert lines[1] == "t,x,y,robot,confidence" and len(lines) == 52
    assert {line.split(",")[3] for line in lines[2:]} == {"r0", "r1"}
    code, text = run("export", "2026-03-04", "--json", *common(data_dir))
    doc = json.loads(text)
    assert code == 0 and len(doc["t"]) == 50 and doc["coverage"]["t1"] == [T0 + 7200]
    assert doc["tz"] == TZ  # the site's zone: evaluate's default --tz for this file
    code, text = run("export", "2026-03-04", "--expand", "0.5", *common(data_dir))
    table = np.loadtxt(io.StringIO(text), skiprows=3)  # loadtxt skips '# coverage' lines
    assert code == 0 and table.shape[1] == 4 and np.isclose(table[:, 3].sum(), 50, rtol=1e-4)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["ls", "--data-dir", "/nonexistent/whyte"], "does not exist"),
        (["export", "2026-13-01"], "bad day"),
        (["export", "2026-01-01"], "no shard"),
        (["export", "2026-03-04", "--expand", "-1"], "--expand"),
        (["ls", "--config", "/nonexistent/whyte.toml"], "config file not found"),
        (["ls", "--site", "../etc"], "site.id must be"),
        (["ls", "--set", "nonsense"], "--set expects"),
    ],
)
def test_user_errors_exit_2_with_one_line(data_dir, capsys, argv, words):
    extra = [] if "--data-dir" in argv else ["--data-dir", str(data_dir)]
    code, _ = run(*argv, *extra)
    err = capsys.readouterr().err
    assert code == 2 and words in err and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_console_script_process(data_dir):
    env = {**os.environ, "WHYTE_STORE_DATA_DIR": str(data_dir), "WHYTE_SITE_ID": "s1"}
    done = subprocess.run(
        [sys.executable, "-m", "whyte.store", "export", "2026-03-99"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and done.stderr.startswith("whyte-store: error: bad day")
    done = subprocess.run(
        [sys.executable, "-m", "whyte.store", "ls", "--json"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0 and len(json.loads(done.stdout)) == 2


def test_export_reads_back_with_the_trainer_text_reader(data_dir):
    from whyte.formats import files as readers

    code, text = run("export", "2026-03-04", *common(data_dir))
    parsed = readers.parse_lines(text.splitlines(), "export")
    assert code == 0 and parsed.t.size == 50 and parsed.span[0] == pytest.approx(T0)
    assert parsed.coverage.tolist() == [[T0, T0 + 7200]]
    code, text = run("export", "2026-03-04", "--expand", "0.5", *common(data_dir))
    assert code == 0
    weighted = readers.parse_lines(text.splitlines(), "export", weighted=True)
    assert np.isclose(weighted.w.sum(), 50.0, rtol=1e-4)


LINCOLN = REPO.parent / "shared" / "data" / "lincoln" / "2017-05-25.txt"


@pytest.mark.lincoln
def test_lincoln_day_round_trips_through_a_shard(tmp_path):
    if not LINCOLN.exists():
        pytest.skip(f"Lincoln sample data not found at {LINCOLN}")
    table = np.loadtxt(LINCOLN, usecols=(0, 1, 2))
    with ShardStore(tmp_path, "lincoln", "Europe/London") as s:
        for seq, lo in enumerate(range(0, len(table), 1000)):
            part = table[lo : lo + 1000]
            s.append(
                DetectionBatch("lincoln", "robot1", "map", seq, part[:, 0], part[:, 1], part[:, 2])
            )
    code, text = run(
        "export",
        "2017-05-25",
        "--data-dir",
        str(tmp_path),
        "--site",
        "lincoln",
        "--set",
        "site.tz=Europe/London",
    )
    exported = np.loadtxt(io.StringIO(text), skiprows=3)
    assert code == 0 and exported.shape == (len(table), 3)
    order = np.lexsort((table[:, 2], table[:, 1], table[:, 0]))
    again = np.lexsort((exported[:, 2], exported[:, 1], exported[:, 0]))
    assert np.allclose(exported[again], table[order], atol=1e-5, rtol=0)
