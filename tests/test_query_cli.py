"""whyte-query against a snapshot of a model fitted on the simulator, and over the bus."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from datetime import datetime, time, timedelta
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from query_helpers import (
    KEYS,
    REPO,
    corrupt,
    finish,
    free_port,
    start_publisher,
    start_router,
    stop,
    wait_port,
)

from whyte.core import keys
from whyte.ingest.sim import BOUNDS, Simulator
from whyte.query import snapshot
from whyte.query.cli import main
from whyte.query.levels import WEEKDAYS, WeekdayLevels
from whyte.trainer.domain import Domain
from whyte.trainer.fit import FitOptions, fit

TZ = "Europe/Prague"
ZONE = ZoneInfo(TZ)
START = datetime(2026, 11, 30, tzinfo=ZONE)  # a Monday; two weeks of training
DAY = "2026-12-15"  # the Tuesday after


@pytest.fixture(scope="module")
def fitted():
    """A model fitted by the trainer on two simulated weeks (mornings to evenings watched)."""
    sim = Simulator(seed=3, detections_per_day=3000.0, tz=TZ)
    data = sim.sample(START.timestamp(), 14, watch=(6.0, 21.0))
    domain = Domain.from_coverage(data.coverage, BOUNDS)
    options = FitOptions(select=False, clusters=3, periods_s=(86_400.0, 604_800.0), seed=0)
    return fit(data.t, data.x, data.y, domain=domain, options=options)


@pytest.fixture(scope="module")
def snap(fitted, tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "model.snap"
    span = [START.timestamp() + 6.5 * 3600, START.timestamp() + 11 * 86400 + 20 * 3600]
    path.write_bytes(
        snapshot.dumps(
            fitted, 7, trainer="test", training_span=span, holdout="2026-12-11", holdout_rmsd=0.25
        )
    )
    return path


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def run_json(capsys, snap, *argv: str) -> dict:
    code, out, err = run(capsys, "--snapshot", str(snap), "--tz", TZ, *argv, "--json")
    assert code == 0, err
    return json.loads(out)


def local(text: str) -> datetime:
    return datetime.fromisoformat(text).astimezone(ZONE)


# -- info -------------------------------------------------------------------------
def test_info_text(capsys, snap):
    code, out, err = run(capsys, "--snapshot", str(snap), "--tz", TZ, "info")
    assert code == 0, err
    assert "version 7" in out
    assert "24 h (1 d), 168 h (7 d)" in out
    assert f"{snap.stat().st_size} bytes" in out
    assert "trained on 2026-11-30T06:30:00+01:00 → 2026-12-11T20:00:00+01:00" in out
    assert "rmsd" in out and "clusters   3" in out


SELECTION = {
    "folds": 2,
    "test_days": ["2026-12-10", "2026-12-11"],
    "tried_n": 9,
    "stages": "pcfp",
    "tried": ["k3 static 0.62/0.6", "k3 24h 0.36/0.18", "k3 24h+168h 0.35/0.16"],
    "chosen": "k3 24h+168h",
    "why": "held-out deviance 0.16 vs 0.6",
    "s": 4.2,
}


def test_info_shows_the_structure_selection(capsys, fitted, tmp_path):
    path = tmp_path / "selected.snap"
    path.write_bytes(snapshot.dumps(fitted, 3, selection=SELECTION))
    code, out, err = run(capsys, "--snapshot", str(path), "--tz", TZ, "info")
    assert code == 0, err
    assert "structure  k3 24h+168h, chosen on held-out day(s) 2026-12-10, 2026-12-11" in out
    assert "why: held-out deviance 0.16 vs 0.6" in out
    assert "k3 24h+168h 0.35/0.16" in out.split("3 of 9 shown")[1]
    assert "selection:" not in out  # not repeated among the raw metadata
    info = run_json(capsys, path, "info")
    assert info["selection"] == SELECTION


def test_info_says_when_no_selection_is_recorded(capsys, snap):
    code, out, _ = run(capsys, "--snapshot", str(snap), "--tz", TZ, "info")
    assert code == 0 and "structure  (no selection recorded" in out


def test_info_json(capsys, snap, fitted):
    info = run_json(capsys, snap, "info")
    assert info["version"] == 7
    assert info["periods_s"] == [86_400.0, 604_800.0]
    assert info["size_bytes"] == snap.stat().st_size
    assert len(info["clusters"]) == 3
    assert sorted(round(c["x_m"]) for c in info["clusters"]) == sorted(
        round(x) for x in fitted.means_[:, 0]
    )
    assert info["fit"]["rmsd"] == fitted.metadata["rmsd"]
    assert info["fit"]["holdout_rmsd"] == 0.25 and info["fit"]["holdout"] == "2026-12-11"
    assert local(info["training_span"]["start"]) == START.replace(hour=6, minute=30)
    assert info["training_span"]["days"] == pytest.approx(11 + 13.5 / 24)
    assert info["metadata"]["trainer"] == "test"


def test_info_shows_weekday_levels_when_the_model_has_them(capsys, fitted, tmp_path):
    path = tmp_path / "levels.snap"
    levels = WeekdayLevels([1.2, 1.1, 1.0, 1.0, 0.9, 0.3, 0.125])
    path.write_bytes(snapshot.dumps(fitted.with_levels(levels), 3))
    code, out, err = run(capsys, "--snapshot", str(path), "--tz", TZ, "info")
    assert code == 0, err
    assert "weekdays   Mon 1.20  Tue 1.10  Wed 1.00  Thu 1.00  Fri 0.90  Sat 0.30  Sun 0.12" in out
    info = run_json(capsys, path, "info")
    assert info["weekday_levels"] == dict(zip(WEEKDAYS, levels.to_plain(), strict=True))


def test_info_json_has_no_levels_for_a_model_without(capsys, snap):
    assert run_json(capsys, snap, "info")["weekday_levels"] is None


# -- at -----------------------------------------------------------------------------
def test_at_matches_the_model(capsys, snap, fitted):
    result = run_json(
        capsys,
        snap,
        "at",
        "-4.5",
        "0",
        "--from",
        f"{DAY}T08:00",
        "--to",
        f"{DAY}T09:30",
        "--radius",
        "1.5",
    )
    t0 = datetime.fromisoformat(f"{DAY}T08:00").replace(tzinfo=ZONE).timestamp()
    expected = fitted.box_counts(-6.0, -3.0, -1.5, 1.5, t0, t0 + 5400)
    assert result["expected"] == pytest.approx(float(expected), rel=1e-12)
    assert result["region"] == "square" and result["side_m"] == 3.0
    assert result["duration_s"] == 5400
    night = run_json(
        capsys,
        snap,
        "at",
        "-4.5",
        "0",
        "--from",
        f"{DAY}T02:00",
        "--to",
        f"{DAY}T03:30",
        "--radius",
        "1.5",
    )
    assert night["expected"] < 0.05 * result["expected"]


def test_at_text_says_which_region(capsys, snap):
    code, out, err = run(
        capsys,
        "--snapshot",
        str(snap),
        "at",
        "0",
        "8",
        "--from",
        f"{DAY}T12:00+01:00",
        "--to",
        f"{DAY}T13:00+01:00",
    )
    assert code == 0, err
    assert "2 m x 2 m square centred on (0, 8)" in out
    assert "expected" in out and "version 7" in out


# -- map ----------------------------------------------------------------------------
def test_map_terminal_heat_map(capsys, snap):
    code, out, err = run(
        capsys, "--snapshot", str(snap), "--tz", TZ, "map", "--at", f"{DAY}T12:30", "--cell", "1"
    )
    assert code == 0, err
    lines = out.splitlines()
    rows = [line for line in lines if line.count("│") == 2]
    assert len(rows) == 17  # y from -2 to 15 m in 1 m cells
    assert {len(row.split("│")[1]) for row in rows} == {36}  # 18 cells, 2 characters each
    assert "legend:" in lines[-1] and "per m² per hour" in lines[-1]
    assert "█" in out
    # at lunch time the darkest cells are in the stem (x near 0, y above 3 m)
    for row in rows:
        cells = row.split("│")[1]
        for i, char in enumerate(cells[::2]):
            if char == "█":
                assert -2.0 <= BOUNDS[0] + i + 0.5 <= 2.0


@pytest.mark.parametrize(("columns", "cells"), [(200, 36), (60, 18), (30, 9)])
def test_map_default_cell_fits_the_terminal(capsys, snap, monkeypatch, columns, cells):
    monkeypatch.setenv("COLUMNS", str(columns))
    code, out, err = run(capsys, "--snapshot", str(snap), "map", "--at", f"{DAY}T08:45Z")
    assert code == 0, err
    rows = [line for line in out.splitlines() if line.count("│") == 2]
    assert {len(row.split("│")[1]) for row in rows} == {2 * cells}
    assert max(len(line) for line in rows) <= max(columns, 30)


def test_map_json_shape_and_peak(capsys, snap, fitted):
    result = run_json(capsys, snap, "map", "--at", f"{DAY}T08:45")
    assert result["shape"] == [36, 34]  # 0.5 m cells over 18 m x 17 m
    rate = np.array(result["rate_per_m2_h"])
    assert rate.shape == (36, 34)
    i, j = np.unravel_index(np.argmax(rate), rate.shape)
    x_edges, y_edges = np.array(result["x_edges"]), np.array(result["y_edges"])
    assert x_edges[i] < -1.5 and -2 <= y_edges[j] <= 2  # the west arm in the morning
    t = local(result["at"]).timestamp()
    np.testing.assert_allclose(rate, fitted.map(x_edges, y_edges, t), rtol=1e-12)


def test_map_csv(capsys, snap, tmp_path):
    out_file = tmp_path / "map.csv"
    code, out, err = run(
        capsys,
        "--snapshot",
        str(snap),
        "--tz",
        TZ,
        "map",
        "--at",
        f"{DAY}T17:00",
        "--csv",
        str(out_file),
    )
    assert code == 0, err
    assert f"wrote {out_file}" in out
    with out_file.open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 36 * 34
    assert list(rows[0]) == [
        "x_m",
        "y_m",
        "rate_per_m2_h",
        "expected_per_cell_h",
        "p_any_per_cell_h",
        "value",
    ]
    top = max(rows, key=lambda r: float(r["rate_per_m2_h"]))
    assert float(top["value"]) == float(top["rate_per_m2_h"])  # the default quantity
    count = float(top["expected_per_cell_h"])
    assert float(top["p_any_per_cell_h"]) == pytest.approx(1 - math.exp(-count), rel=1e-5)
    assert float(top["x_m"]) > 1.5  # evening: the east arm
    assert float(top["expected_per_cell_h"]) == pytest.approx(
        float(top["rate_per_m2_h"]) * 0.25, rel=1e-5
    )


def test_map_png(capsys, snap, tmp_path):
    pytest.importorskip("matplotlib")
    out_file = tmp_path / "map.png"
    code, _, err = run(
        capsys, "--snapshot", str(snap), "map", "--at", f"{DAY}T08:45+01:00", "--png", str(out_file)
    )
    assert code == 0, err
    assert out_file.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_map_png_without_matplotlib_says_how_to_get_it(capsys, snap, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import fails
    code, _, err = run(
        capsys,
        "--snapshot",
        str(snap),
        "map",
        "--at",
        f"{DAY}T08:45Z",
        "--png",
        str(tmp_path / "m.png"),
    )
    assert code == 2
    assert err.strip() == (
        "whyte-query: error: --png needs matplotlib: pip install 'whyte[png]' (or use --csv)"
    )


# -- best-time ----------------------------------------------------------------------
def test_best_time_finds_the_morning_peak_of_the_west_arm(capsys, snap):
    result = run_json(
        capsys,
        snap,
        "best-time",
        "-4.5",
        "0",
        "--between",
        f"{DAY}T06:00",
        f"{DAY}T20:00",
        "--duration",
        "30m",
    )
    best = result["best"][0]
    middle = local(best["start"]) + timedelta(minutes=15)
    peak = datetime.fromisoformat(f"{DAY}T08:45").replace(tzinfo=ZONE)
    assert abs(middle - peak) <= timedelta(minutes=30), best
    assert result["candidates"] == 55  # 06:00 .. 19:30 every 15 minutes
    assert [b["expected"] for b in result["best"]] == sorted(
        (b["expected"] for b in result["best"]), reverse=True
    )


def test_best_time_with_the_periods_the_trainer_searched(capsys, tmp_path):
    """The same scheduling answer when the trainer also finds the periods itself."""
    sim = Simulator(seed=5, detections_per_day=3000.0, tz=TZ)
    data = sim.sample(START.timestamp(), 14, watch=(6.0, 21.0))
    model = fit(
        data.t,
        data.x,
        data.y,
        domain=Domain.from_coverage(data.coverage, BOUNDS),
        options=FitOptions(select=False, clusters=3, seed=0),
    )
    assert any(abs(p - 86_400.0) < 600 for p in model.periods_), model.periods_
    path = tmp_path / "searched.snap"
    path.write_bytes(snapshot.dumps(model, 1))
    result = run_json(
        capsys,
        path,
        "best-time",
        "-4.5",
        "0",
        "--between",
        f"{DAY}T06:00",
        f"{DAY}T20:00",
        "--duration",
        "30m",
    )
    middle = local(result["best"][0]["start"]) + timedelta(minutes=15)
    peak = datetime.fromisoformat(f"{DAY}T08:45").replace(tzinfo=ZONE)
    assert abs(middle - peak) <= timedelta(minutes=30), result["best"][0]


def test_best_time_at_the_east_arm_is_the_evening_and_least_avoids_it(capsys, snap):
    most = run_json(
        capsys,
        snap,
        "best-time",
        "5.5",
        "0",
        "--between",
        f"{DAY}T06:00",
        f"{DAY}T20:00",
        "--duration",
        "1h",
        "--step",
        "10m",
        "--top",
        "1",
    )
    start = local(most["best"][0]["start"])
    assert 15 <= start.hour + start.minute / 60 <= 17.5
    least = run_json(
        capsys,
        snap,
        "best-time",
        "5.5",
        "0",
        "--between",
        f"{DAY}T06:00",
        f"{DAY}T20:00",
        "--duration",
        "1h",
        "--least",
    )
    assert least["least"] is True
    assert least["best"][0]["expected"] < 0.05 * most["best"][0]["expected"]
    assert len(least["best"]) == 3


def test_best_time_text(capsys, snap):
    code, out, err = run(
        capsys,
        "--snapshot",
        str(snap),
        "--tz",
        TZ,
        "best-time",
        "0",
        "8",
        "--between",
        f"{DAY}T06:00",
        f"{DAY}T20:00",
        "--duration",
        "45m",
    )
    assert code == 0, err
    assert "meets the most people starting at:" in out
    assert out.count("expected") == 3 and "  1. Tue 2026-12-15 1" in out


def test_relative_times_use_the_site_zone_from_the_environment(capsys, snap, monkeypatch):
    monkeypatch.setenv("WHYTE_SITE_TZ", TZ)
    code, out, err = run(
        capsys,
        "--snapshot",
        str(snap),
        "best-time",
        "-4.5",
        "0",
        "--between",
        "tomorrow 06:00",
        "tomorrow 20:00",
        "--duration",
        "30m",
        "--json",
    )
    assert code == 0, err
    tomorrow = (datetime.now(ZONE) + timedelta(days=1)).date()
    assert local(json.loads(out)["best"][0]["start"]).date() == tomorrow
    window_start = datetime.fromisoformat(json.loads(out)["between"][0])
    assert window_start == datetime.combine(tomorrow, time(6, 0), tzinfo=ZONE)
    assert window_start.utcoffset() == datetime.combine(tomorrow, time(6, 0), ZONE).utcoffset()


# -- bad input: one line on stderr, exit code 2 --------------------------------------
BAD = {
    "unknown subcommand": ["where", "1", "2"],
    "no subcommand": [],
    "unparsable time": ["at", "0", "0", "--from", "soonish", "--to", "now+1h"],
    "T2 before T1": ["at", "0", "0", "--from", "now+2h", "--to", "now+1h"],
    "T2 equals T1": [
        "best-time",
        "0",
        "0",
        "--between",
        f"{DAY}T09:00Z",
        f"{DAY}T09:00Z",
        "--duration",
        "30m",
    ],
    "negative duration": [
        "best-time",
        "0",
        "0",
        "--between",
        "now",
        "now+1d",
        "--duration",
        "-30m",
    ],
    "bad duration": ["best-time", "0", "0", "--between", "now", "now+1d", "--duration", "30"],
    "duration longer than the window": [
        "best-time",
        "0",
        "0",
        "--between",
        "now",
        "now+1h",
        "--duration",
        "2h",
    ],
    "bad step": [
        "best-time",
        "0",
        "0",
        "--between",
        "now",
        "now+1d",
        "--duration",
        "1h",
        "--step",
        "0m",
    ],
    "negative radius": ["at", "0", "0", "--from", "now", "--to", "now+1h", "--radius", "-1"],
    "bad number": ["at", "zero", "0", "--from", "now", "--to", "now+1h"],
    "missing option": ["at", "0", "0", "--from", "now"],
    "zero cell": ["map", "--at", "now", "--cell", "0"],
    "bad zone": ["--tz", "Mars/Base", "info"],
    "csv and png": ["map", "--at", "now", "--csv", "a.csv", "--png", "a.png"],
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_arguments_exit_2_with_one_line(capsys, snap, case):
    code, out, err = run(capsys, "--snapshot", str(snap), *BAD[case])
    assert code == 2, (case, out, err)
    assert err.startswith("whyte-query: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err and out == ""


def test_missing_and_corrupt_snapshot_files(capsys, snap, tmp_path):
    code, _, err = run(capsys, "--snapshot", str(tmp_path / "nope.snap"), "info")
    assert (code, err) == (
        2,
        f"whyte-query: error: snapshot file not found: {tmp_path / 'nope.snap'}\n",
    )
    bad = tmp_path / "bad.snap"
    bad.write_bytes(corrupt(snap.read_bytes()))
    code, _, err = run(capsys, "--snapshot", str(bad), "info")
    assert code == 2 and "unusable snapshot" in err and "checksum" in err
    assert err.count("\n") == 1
    empty = tmp_path / "empty.snap"
    empty.write_bytes(b"")
    code, _, err = run(capsys, "--snapshot", str(empty), "info")
    assert code == 2 and "unusable snapshot" in err


def test_help_explains_times_and_exits_0(capsys):
    code, out, _ = run(capsys, "best-time", "--help")
    assert code == 0
    assert "tomorrow 09:00" in out and "--least" in out and "--duration" in out


@pytest.mark.parametrize("command", ["status", "fleet"])
def test_status_and_fleet_read_the_bus_and_offer_no_snapshot_option(capsys, command):
    code, out, _ = run(capsys, command, "--help")
    assert code == 0 and "--connect" in out and "--reply-timeout" in out
    assert "--snapshot" not in out and "snapshot" not in out  # nor "wait for a snapshot"
    code, out, _ = run(capsys, "info", "--help")
    assert code == 0 and "--snapshot FILE" in out  # the model commands keep it
    code, _, err = run(capsys, "--snapshot", "model.snap", command)
    assert code == 2
    assert err == f"whyte-query: error: {command} reads the bus: --snapshot does not apply\n"
    code, _, err = run(capsys, command, "--snapshot", "model.snap")
    assert code == 2 and "unrecognized arguments: --snapshot" in err


def test_console_entry_point_runs(snap):
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "whyte.query",
            "--snapshot",
            str(snap),
            "at",
            "0",
            "0",
            "--from",
            "now",
            "--to",
            "now-1h",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert done.stderr.startswith("whyte-query: error: --to") and "Traceback" not in done.stderr


# -- over the bus -------------------------------------------------------------------
@pytest.mark.bus
def test_cli_over_the_bus(capsys, snap, tmp_path, monkeypatch):
    monkeypatch.setenv("WHYTE_SITE_KEYS_DIR", str(KEYS))  # where the publisher's trainer key is
    port = free_port()
    router = start_router(port, "--no-models")
    try:
        wait_port(port)
        connect = [
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--site",
            "testsite",
            "--area",
            "hall",
            "--model-timeout",
            "5",
        ]
        code, _, err = run(capsys, *connect[:-1], "0.5", "info")
        assert code == 2
        assert "no snapshot with a model received on whyte/testsite/models/hall" in err
        assert err.count("\n") == 1
        key = keys.model("testsite", "hall")
        publisher = start_publisher(port, key, [], serve=snap, subscribers=0)
        try:
            assert publisher.stdout.readline().strip() == "published 0"
            code, out, err = run(capsys, *connect, "info", "--json")
            assert code == 0, err
            assert json.loads(out)["version"] == 7
            assert json.loads(out)["key"] == key
        finally:
            assert finish(publisher)[0] == 0
    finally:
        stop(router)


def test_unreachable_router_is_one_line(capsys):
    port = free_port()  # nothing listens there
    code, _, err = run(capsys, "--connect", f"tcp/127.0.0.1:{port}", "--model-timeout", "1", "info")
    assert code == 2
    assert err.startswith("whyte-query: error: cannot open zenoh session") and err.count("\n") == 1
