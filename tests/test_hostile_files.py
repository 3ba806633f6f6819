"""Hostile files through `whyte-store import`, `whyte-trainer fit` and `evaluate` (issue 18,
points 6-9; docs/attacks.md, "Hostile files"): real processes, each measured.

Every one ends in one line and exit 2, or (where good rows remain) with the bad rows left
out and counted; never a traceback, never a shard for a day the good rows do not cover,
under 2 GB of memory and 60 s.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from whyte.formats.files import read_detections
from whyte.ingest.sim import Simulator
from whyte.store.engine import ShardStore
from whyte.store.importer import import_files

REPO = Path(__file__).resolve().parents[1]
MONDAY = 1772409600.0  # 2026-03-02 00:00 UTC
LIMIT_RSS_KB = 2 * 1024 * 1024
LIMIT_S = 60.0


def write(path: Path, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> Path:
    rows = zip(t.tolist(), x.tolist(), y.tolist(), strict=True)
    path.write_text("".join(f"{a!r} {b!r} {c!r}\n" for a, b, c in rows))
    return path


def day(k: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sample = Simulator(seed=seed, detections_per_day=1500).sample(MONDAY + k * 86_400, 1)
    return sample.t, sample.x, sample.y


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("hostile")
    write(root / "mon.txt", *day(0, 1))
    write(root / "tue.txt", *day(1, 2))
    (root / "whyte.toml").write_text(
        f'[site]\nid = "s1"\ntz = "UTC"\nbounds = [-50.0, 50.0, -50.0, 50.0]\n'
        f'keys_dir = "{root / "keys"}"\n[store]\ndata_dir = "{root / "data"}"\n'
    )
    return root


def hostile(root: Path, kind: str) -> Path:
    """One hostile file of the issue's list (the bad rows among a good day's, where any)."""
    t, x, y = day(2, 5)
    if kind == "nested.json":
        (root / kind).write_text("[" * 200_000)
    elif kind == "sparse.txt":  # 2 GB of holes
        with open(root / kind, "wb") as handle:
            handle.truncate(2 * 1024**3)
    elif kind == "negated.txt":
        write(root / kind, -t, x, y)
    else:
        t, x = t.copy(), x.copy()
        if kind == "x1e308.txt":
            x[5] = 1e308
        elif kind == "t-1e18.txt":
            t[5] = -1e18
        else:  # "t-5.txt"
            t[5] = -5.0
        write(root / kind, t, x, y)
    return root / kind


def measured(argv: list[str], log: Path) -> tuple[int, float, int, str]:
    """Run `python ARGV`; (exit code, seconds, peak RSS in KiB, stderr)."""
    start = time.monotonic()
    with open(log, "w") as err:
        child = subprocess.Popen(
            [sys.executable, *argv], cwd=REPO, stdout=subprocess.DEVNULL, stderr=err
        )
        _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    return child.returncode, time.monotonic() - start, usage.ru_maxrss, log.read_text()


def command(name: str, path: Path, root: Path) -> list[str]:
    config = ["--config", str(root / "whyte.toml")]
    if name == "import":
        return ["-m", "whyte.store", "import", str(path), "--keep-open", *config]
    if name == "fit":
        return ["-m", "whyte.trainer", "fit", str(path), "--out", str(root / "m.whyte"), *config]
    train = [str(root / "mon.txt"), str(root / "tue.txt")]
    grids = ["--cells", "1", "--bins", "60"]
    return ["-m", "whyte.trainer", "evaluate", "--train", *train, "--test", str(path), *grids]


REFUSED = {  # the whole file refused: one line, exit 2
    "nested.json": "nested too deeply",
    "sparse.txt": "over the 268435456 a detection file may have",
    "negated.txt": "none of its 1",
}
LEFT_OUT = ("x1e308.txt", "t-1e18.txt", "t-5.txt")  # one bad row: left out and counted


@pytest.mark.parametrize("name", ["import", "fit", "evaluate"])
@pytest.mark.parametrize("kind", [*REFUSED, *LEFT_OUT])
def test_a_hostile_file_is_refused_in_one_line_or_its_bad_rows_left_out(site, kind, name):
    path = hostile(site, kind)
    (site / "data").mkdir(exist_ok=True)
    code, seconds, rss_kb, err = measured(command(name, path, site), site / f"{kind}.{name}.log")
    assert "Traceback" not in err, err
    assert seconds < LIMIT_S and rss_kb < LIMIT_RSS_KB, (seconds, rss_kb)
    if kind in REFUSED:
        assert code == 2, err
        assert len(err.strip().splitlines()) == 1 and REFUSED[kind] in err, err
    else:
        assert code == 0, err
        if name != "import" and kind != "x1e308.txt":  # import: x = 1e308 is outside bounds
            assert "left out 1 implausible detections" in err, err
    shards = sorted(p.name for p in (site / "data").glob("*/*.shard"))
    assert set(shards) <= {"2026-03-04.shard"}, shards  # the good rows' day, nothing else


def test_import_counts_what_it_left_out_and_stores_no_implausible_day(tmp_path):
    t, x, y = day(2, 5)
    t = t.copy()
    t[:3] = (-5.0, -1e18, 4e9)  # 1969, long before, 2096
    path = write(tmp_path / "bad-rows.txt", t, x, y)
    with ShardStore(tmp_path / "data", "s1", "UTC") as store:
        (result,) = import_files([str(path)], store, "UTC", (-50.0, 50.0, -50.0, 50.0))
    assert result.implausible == 3 and result.detections == t.size - 3
    shards = sorted(p.name for p in (tmp_path / "data" / "s1").glob("*.shard"))
    assert shards == ["2026-03-04.shard"]


def test_a_bag_with_one_message_stamped_minus_5_s_stores_only_its_plausible_day(tmp_path):
    rh = pytest.importorskip("ros2_helpers")
    store_types = rh.typestore()
    stream = [
        ("/people", "people_msgs/msg/People", rh.T0 + k, rh.people(store_types, rh.T0 + k, xy))
        for k, xy in enumerate([[(1.0, 2.0)], [(1.5, 2.5)], [(2.0, 3.0)]])
    ]
    stream.append(
        ("/people", "people_msgs/msg/People", rh.T0 + 3, rh.people(store_types, -5.0, [(0, 0)]))
    )
    bag = rh.write_bag2(tmp_path / "rec", stream)
    data = read_detections(bag)
    assert data.left_out == 1 and len(data) == 3
    assert data.coverage.min() >= rh.T0  # the -5 s stamp watched nothing
    with ShardStore(tmp_path / "data", "s1", "UTC") as store:
        (result,) = import_files([str(bag)], store, "UTC", (-50.0, 50.0, -50.0, 50.0))
    assert result.implausible == 1
    assert len(list((tmp_path / "data" / "s1").glob("*.shard"))) == 1  # not 19,994


# -- 6. a directory named like a shard ------------------------------------------------------
@pytest.mark.parametrize("name", ["import", "serve", "ls"])
def test_a_directory_named_like_a_shard_is_one_line_and_exit_2(site, tmp_path, name):
    data = tmp_path / "data"
    (data / "s1" / "2026-12-05.shard").mkdir(parents=True)
    config = tmp_path / "whyte.toml"
    config.write_text(
        (site / "whyte.toml").read_text().replace(str(site / "data"), str(data))
        + '[bus]\nmode = "peer"\nconnect = []\n'
    )
    argv = {
        "import": ["import", str(site / "mon.txt")],
        "serve": ["serve"],
        "ls": ["ls"],
    }[name]
    argv = ["-m", "whyte.store", *argv, "--config", str(config)]
    code, _, _, err = measured(argv, tmp_path / "log")
    assert code == 2 and "Traceback" not in err, err
    assert "2026-12-05.shard is named like a shard but is not a regular file" in err, err
    assert len([line for line in err.splitlines() if "error" in line.lower()]) == 1, err


# -- 9. import is all or nothing ------------------------------------------------------------
def snapshot_of(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in directory.rglob("*.shard")}


def test_an_import_that_fails_midway_leaves_the_data_directory_as_it_was(tmp_path, monkeypatch):
    data = tmp_path / "data"
    first = write(tmp_path / "mon.txt", *day(0, 1))
    with ShardStore(data, "s1", "UTC") as store:
        import_files([str(first)], store, "UTC", (-50.0, 50.0, -50.0, 50.0))
    before = snapshot_of(data)
    second = write(tmp_path / "two-days.txt", *np.hstack([day(0, 3), day(1, 4)]))
    calls = 0
    original = ShardStore.append

    def failing(self, msg, *args, **kwargs):  # the disk fills half-way through the import
        nonlocal calls
        calls += 1
        if calls == 3:
            raise OSError(28, "No space left on device")
        return original(self, msg, *args, **kwargs)

    monkeypatch.setattr(ShardStore, "append", failing)
    with ShardStore(data, "s1", "UTC") as store, pytest.raises(OSError, match="No space"):
        import_files([str(second)], store, "UTC", (-50.0, 50.0, -50.0, 50.0))
    assert snapshot_of(data) == before  # not one record more, no new day
    assert not (data / ".import-staging").exists()
    monkeypatch.undo()
    with ShardStore(data, "s1", "UTC") as store:  # and the import then goes through, whole
        (result,) = import_files([str(second)], store, "UTC", (-50.0, 50.0, -50.0, 50.0))
    assert result.stored_detections == result.detections > 0
    assert len(snapshot_of(data)) == 2


def test_a_truncated_cdr_message_names_the_bag_and_the_message_index(tmp_path):
    rh = pytest.importorskip("ros2_helpers")
    from rosbags.rosbag2 import Writer

    types = rh.typestore()
    msgtype = "people_msgs/msg/People"
    path = tmp_path / "torn"
    (tmp_path / "data").mkdir()
    with Writer(path, version=9) as writer:
        conn = writer.add_connection("/people", msgtype, typestore=types)
        for k in range(3):
            raw = types.serialize_cdr(rh.people(types, rh.T0 + k, [(1.0, 2.0)]), msgtype)
            writer.write(conn, int((rh.T0 + k) * 1e9), raw[: len(raw) // 2] if k == 2 else raw)
    where = ["--data-dir", str(tmp_path / "data"), "--site", "s1", "--set", "site.tz=UTC"]
    code, _, _, err = measured(["-m", "whyte.store", "import", str(path), *where], tmp_path / "log")
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert f"{path}: message 2 ({msgtype} on /people): message is truncated" in err, err
