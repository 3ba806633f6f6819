"""The offline path: export -> every reader, import exactly once, fit without a bus, replays."""

from __future__ import annotations

import io
import json
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from whyte.core.settings import ConfigError
from whyte.formats.files import TextDataError, read_detections
from whyte.formats.wire import CoverageReport, DetectionBatch
from whyte.ingest import publisher as pub
from whyte.ingest.cli import DEFAULT_SPEED, build_parser, parse_start
from whyte.ingest.sim import BOUNDS, Simulator
from whyte.query import snapshot
from whyte.store.cli import main as store_main
from whyte.store.engine import ShardStore
from whyte.store.reader import ShardReader
from whyte.trainer.cli import main as trainer_main

TZ = "Europe/London"
ZONE = ZoneInfo(TZ)
DAY = "2026-03-04"  # a Wednesday
MIDNIGHT = datetime(2026, 3, 4, tzinfo=ZONE).timestamp()


def store_args(data_dir: Path, *extra: str) -> list[str]:
    return ["--data-dir", str(data_dir), "--site", "s1", "--set", f"site.tz={TZ}", *extra]


def run_store(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    code = store_main(list(argv), out=out)
    return code, out.getvalue()


@pytest.fixture(scope="module")
def day():
    """One simulated day watched 09:00-18:00 in two coverage reports, as robots send them."""
    sample = Simulator(seed=5, detections_per_day=3000.0, tz=TZ).sample(MIDNIGHT, 1.0)
    return sample.t, sample.x, sample.y, np.asarray(sample.coverage, dtype=float)


@pytest.fixture(scope="module")
def stored(day, tmp_path_factory) -> Path:
    t, x, y, coverage = day
    root = tmp_path_factory.mktemp("shards")
    with ShardStore(root, "s1", TZ) as store:
        for seq, lo in enumerate(range(0, t.size, 500)):
            store.append(DetectionBatch("s1", "r1", "map", seq, t[lo : lo + 500],
                                        x[lo : lo + 500], y[lo : lo + 500]))  # fmt: skip
        for k, (a, b) in enumerate(coverage):
            mid = 0.5 * (a + b)  # two reports per span: the export must merge them
            store.append(CoverageReport("s1", "r1", 10_000 + 2 * k, a, mid, BOUNDS))
            store.append(CoverageReport("s1", "r1", 10_001 + 2 * k, mid, b, BOUNDS))
    return root


@pytest.fixture(scope="module")
def exports(stored, tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("exports")
    files = {}
    for name, flags in (("txt", []), ("csv", ["--format", "csv"]), ("json", ["--json"])):
        code, text = run_store("export", DAY, *store_args(stored, *flags))
        assert code == 0
        files[name] = out / f"{DAY}.{name}"
        files[name].write_text(text)
    return files


@pytest.mark.parametrize("kind", ["txt", "csv", "json"])
def test_every_export_reads_back_with_its_real_coverage(kind, exports, day):
    t, x, y, coverage = day
    data = read_detections(exports[kind])
    assert np.allclose(data.t, np.sort(t), atol=1e-6, rtol=0)
    order = np.argsort(t, kind="stable")
    assert np.allclose(data.x, x[order], atol=1e-5) and np.allclose(data.y, y[order], atol=1e-5)
    assert np.allclose(np.sort(data.coverage, axis=0), coverage, atol=1e-6)  # merged: 9 h
    watched_h = float(np.sum(np.diff(data.coverage, axis=1))) / 3600
    assert watched_h == pytest.approx(9.0, abs=1e-6)  # not the 24 h of the local day


def test_the_text_export_header_is_the_watch_not_the_day(exports):
    data = read_detections(exports["txt"])
    assert data.span[1] - data.span[0] < 10 * 3600


@pytest.mark.parametrize("kind", ["txt", "csv", "json"])
def test_every_export_replays_through_publish_keeping_the_time_of_day(kind, exports, day):
    t, _, _, coverage = day
    target = parse_start("2026-03-09", TZ)  # the next Monday
    source = pub.lincoln_source(exports[kind], target, TZ, BOUNDS)
    assert len(source) == t.size
    shift = target - MIDNIGHT
    assert shift == 5 * 86_400  # whole days (no DST change in between)
    assert np.allclose(source.t, np.sort(t) + shift, atol=1e-5)
    assert np.allclose(source.spans, coverage + shift, atol=1e-5)


@pytest.mark.parametrize("kind", ["txt", "csv", "json"])
def test_every_export_imports_exactly_once(kind, exports, day, tmp_path):
    t = day[0]
    code, text = run_store("import", str(exports[kind]), *store_args(tmp_path, "--json"))
    first = json.loads(text)["files"][0]
    assert code == 0 and first["stored_detections"] == first["detections"] == t.size
    code, text = run_store("import", str(exports[kind]), *store_args(tmp_path, "--json"))
    again = json.loads(text)["files"][0]
    assert code == 0 and again["stored_detections"] == 0 and again["stored_messages"] == 0
    assert again["robot"] == first["robot"] and again["duplicate_messages"] > 0
    stored = ShardReader(tmp_path, "s1", TZ).read_day(DAY)
    assert stored.t.size == t.size
    watched = np.column_stack([stored.coverage.t0, stored.coverage.t1])
    assert float(np.sum(np.diff(watched, axis=1))) == pytest.approx(9 * 3600, abs=1e-3)


def test_the_same_data_under_another_name_is_not_stored_twice(exports, tmp_path):
    copy = tmp_path / "copy.txt"
    copy.write_bytes(exports["txt"].read_bytes())
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    assert run_store("import", str(exports["txt"]), *store_args(data_dir))[0] == 0
    code, text = run_store("import", str(copy), *store_args(data_dir))
    assert code == 0 and "stored 0 of" in text


def test_import_reads_every_file_before_storing_any(exports, tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\nnot a number\n")
    code, _ = run_store("import", str(exports["txt"]), str(bad), *store_args(tmp_path))
    err = capsys.readouterr().err
    assert code == 2 and "bad.txt:2" in err and len(err.strip().splitlines()) == 1
    assert not list((tmp_path / "s1").glob("*.shard"))  # nothing stored


@pytest.mark.parametrize("kind", ["txt", "csv", "json"])
def test_every_export_fits_offline_into_a_snapshot_with_its_coverage(kind, exports, tmp_path):
    out = tmp_path / "model.snap"
    code = trainer_main(["fit", str(exports[kind]), "--out", str(out), "--site", "lincoln",
                         "--area", "hall", "--tz", TZ])  # fmt: skip
    assert code == 0
    model = snapshot.loads(out.read_bytes())
    meta = model.metadata
    assert (meta["site"], meta["area"], meta["tz"]) == ("lincoln", "hall", TZ)
    from whyte.query.coverage import WeekCoverage

    week = WeekCoverage.from_plain(meta["week"])
    assert week.hours()["observed"] == pytest.approx(9.0)  # Wednesday 09:00-18:00


def test_every_export_is_read_by_evaluate(exports, capsys, tmp_path):
    doc = json.loads(exports["json"].read_text())  # the same day a week later, to test on
    doc["t"] = [v + 7 * 86_400 for v in doc["t"]]
    for end in ("t0", "t1"):
        doc["coverage"][end] = [v + 7 * 86_400 for v in doc["coverage"][end]]
    later = tmp_path / "later.json"
    later.write_text(json.dumps(doc))
    code = trainer_main(["evaluate", "--train", str(exports["csv"]),
                         "--test", str(later), "--cells", "1", "--bins", "60",
                         "--periods", "24h", "--json"])  # fmt: skip
    out, err = capsys.readouterr()
    assert code == 0, err
    assert json.loads(out)  # a result, not "expected at least 3 columns"


def test_npy_files_read_and_bad_ones_are_one_clear_error(tmp_path, day):
    t, x, y, _ = day
    path = tmp_path / "d.npy"
    np.save(path, np.column_stack([t, x, y]))
    data = read_detections(path)
    assert data.t.size == t.size and data.coverage is None
    np.save(path, np.zeros(5))
    with pytest.raises(TextDataError, match="n x 3"):
        read_detections(path)
    csv = tmp_path / "d.csv"
    csv.write_text("time,x\n1,2\n")
    with pytest.raises(TextDataError, match="lacks t, y"):
        read_detections(csv)


def test_fit_refuses_bad_arguments_with_one_line(exports, tmp_path, capsys):
    out = str(tmp_path / "m.snap")
    assert trainer_main(["fit", str(exports["txt"]), "--out", out, "--tz", "Nowhere/X"]) == 2
    assert "unknown time zone" in capsys.readouterr().err
    assert trainer_main(["fit", str(tmp_path / "missing.txt"), "--out", out]) == 2
    assert "no such file" in capsys.readouterr().err


def test_publish_start_is_a_whole_day_and_the_default_speed_replays_a_day_in_a_minute():
    monday = datetime(2026, 3, 9, tzinfo=ZONE).timestamp()
    assert parse_start("2026-03-09", TZ) == monday
    assert parse_start("2026-03-09T15:47", TZ) == monday  # its date: whole days
    now = monday + 15 * 3600 + 47 * 60
    assert parse_start("now", TZ, now=now) == monday
    assert parse_start("yesterday", TZ, now=now) == monday - 86_400
    # the one grammar of every command (whyte-query's): day words, clock times, offsets
    assert parse_start("yesterday 18:00", TZ, now=now) == monday - 86_400
    assert parse_start("now - 3d", TZ, now=now) == monday - 3 * 86_400
    assert parse_start("tomorrow 09:00", TZ, now=now) == monday + 86_400
    with pytest.raises(ConfigError, match=r"--start: bad time 'next week': expected ISO"):
        parse_start("next week", TZ)
    args = build_parser().parse_args(["publish", "--sim"])
    assert args.speed == DEFAULT_SPEED and 86_400 / args.speed == pytest.approx(60.0)


def test_the_python_api_snapshot_records_the_zone_and_the_watched_hours(day):
    import whyte

    t, x, y, coverage = day
    model = whyte.fit(t, x, y, observed=coverage, tz=TZ)
    back = snapshot.loads(model.to_bytes(1))
    assert back.metadata["tz"] == TZ
    assert back.metadata["training_span"] == [coverage[0, 0], coverage[-1, 1]]
    from whyte.query.coverage import WeekCoverage

    assert WeekCoverage.from_plain(back.metadata["week"]).hours()["observed"] == 9.0


def test_csv_without_header_and_weighted_exports_read_back(tmp_path, stored, day):
    plain = tmp_path / "plain.csv"
    t0 = 1.7e9  # 2023-11-14: a plausible time (the readers leave out what is not)
    plain.write_text(f"# coverage {t0 + 100} {t0 + 200}\n{t0 + 150},1.5,2.5\n{t0 + 120},0.5,-1\n")
    data = read_detections(plain)
    assert data.t.tolist() == [t0 + 120, t0 + 150] and data.x.tolist() == [0.5, 1.5]
    assert data.coverage.tolist() == [[t0 + 100, t0 + 200]]
    for flags, suffix in ((["--format", "csv"], "csv"), (["--json"], "json"), ([], "txt")):
        code, text = run_store("export", DAY, "--expand", "0.5", *store_args(stored, *flags))
        path = tmp_path / f"expanded.{suffix}"
        path.write_text(text)
        weighted = read_detections(path, weighted=True)
        # each detection is a disc of points whose weights sum to one
        assert code == 0 and weighted.w.sum() == pytest.approx(day[0].size, rel=1e-4)
        watched = float(np.sum(np.diff(weighted.coverage, axis=1)))
        assert watched == pytest.approx(9 * 3600, abs=1e-3)  # the JSON keeps both reports
