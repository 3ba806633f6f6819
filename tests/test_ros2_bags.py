"""ROS bags written with rosbags' own writers, read back through whyte's commands."""

from __future__ import annotations

import io
import json
import math
from datetime import UTC, datetime

import numpy as np
import pytest
import ros2_helpers as rh
from bus_stack import sorted_rows, stored_detections

from whyte.formats.files import TextDataError, read_detections
from whyte.ingest.cli import main as ingest_main
from whyte.ros import bags
from whyte.trainer.cli import main as trainer_main

RNG = np.random.default_rng(7)
FORMATS = ("sqlite3", "mcap", "ros1")


def _people_stream(store, n: int = 40, frame: str = "map", t0: float = rh.T0):
    """n People messages 1 s apart, 0..3 persons each; returns the stream and its rows."""
    stream, rows = [], []
    for i in range(n):
        t = t0 + i + 0.25
        xy = [tuple(RNG.uniform(-3, 3, 2)) for _ in range(i % 4)]
        stream.append(("/people", bags.PEOPLE, t + 0.01, rh.people(store, t, xy, frame)))
        rows += [(t, x, y) for x, y in xy]
    return stream, np.array(rows)


def _write(tmp_path, kind: str, stream):
    if kind == "ros1":
        return rh.write_bag1(tmp_path / "rec.bag", stream)
    return rh.write_bag2(tmp_path / f"rec-{kind}", stream, kind)


@pytest.mark.parametrize("kind", FORMATS)
def test_people_bag_read_back_in_every_format(tmp_path, kind):
    stream, want = _people_stream(rh.typestore(kind == "ros1"))
    path = _write(tmp_path, kind, stream)
    data = read_detections(path, bag=bags.BagOptions(topic="/people"))
    assert np.allclose(np.c_[data.t, data.x, data.y], want, rtol=0, atol=1e-6)
    (origin,) = data.origins
    assert (origin.source, origin.topic, origin.frame) == (str(path), "/people", "map")
    assert origin.t0 == pytest.approx(rh.T0 + 0.25) and origin.t1 == pytest.approx(rh.T0 + 39.25)
    assert np.allclose(data.coverage, [[origin.t0, origin.t1]])  # the watched span
    receive = read_detections(path, bag=bags.BagOptions(topic="/people", time="receive"))
    assert np.allclose(receive.t, want[:, 0] + 0.01, atol=1e-6)


def test_storage_file_of_a_rosbag2_directory_reads_the_directory(tmp_path):
    stream, want = _people_stream(rh.typestore())
    path = rh.write_bag2(tmp_path / "rec", stream, "mcap")
    (mcap,) = path.glob("*.mcap")
    assert bags.is_bag(mcap) and bags.is_bag(path)
    assert len(read_detections(mcap, bag=bags.BagOptions(topic="/people"))) == len(want)


@pytest.mark.parametrize("kind", ["sqlite3", "ros1"])
def test_every_supported_type(tmp_path, kind):
    store = rh.typestore(kind == "ros1")
    xy = [(1.5, -2.0), (3.0, 4.25)]
    stream = [
        ("/legs", bags.MEASUREMENTS, rh.T0, rh.measurements(store, rh.T0, xy)),
        ("/poses", bags.POSE_ARRAY, rh.T0, rh.pose_array(store, rh.T0 + 1, xy)),
        ("/point", bags.POINT, rh.T0, rh.point_stamped(store, rh.T0 + 2, 7.0, 8.0)),
    ]
    pose = store.types[bags.POSE](
        header=rh.point_stamped(store, rh.T0 + 3, 0, 0).header,
        pose=rh.pose_array(store, 0, [(9.0, -9.0)]).poses[0],
    )
    stream.append(("/pose", bags.POSE, rh.T0, pose))
    path = _write(tmp_path, kind, stream)
    read = lambda topic: read_detections(path, bag=bags.BagOptions(topic=topic))  # noqa: E731
    for topic in ("/legs", "/poses"):
        d = read(topic)
        assert np.allclose(np.c_[d.x, d.y], xy)
    assert (read("/point").x[0], read("/point").y[0]) == (7.0, 8.0)
    assert (read("/pose").x[0], read("/pose").y[0], read("/pose").t[0]) == (9.0, -9.0, rh.T0 + 3)


def test_fast_cdr_reader_equals_rosbags_deserializer():
    store = rh.typestore()
    for i in range(30):
        xy = [tuple(RNG.uniform(-50, 50, 2)) for _ in range(i % 6)]
        t = rh.T0 + RNG.uniform(0, 1e5)
        frame = "map" * (1 + i % 3)
        for msgtype, make, fast in (
            (bags.PEOPLE, rh.people, bags.cdr_people),
            (bags.MEASUREMENTS, rh.measurements, bags.cdr_measurements),
            (bags.POSE_ARRAY, rh.pose_array, bags.cdr_pose_array),
        ):
            raw = store.serialize_cdr(make(store, t, xy, frame), msgtype)
            msg = store.deserialize_cdr(raw, msgtype)
            stamp, got_frame, px, py = fast(raw)
            want = bags.EXTRACT[msgtype](msg)
            assert (stamp, got_frame) == (want[0], want[1])
            assert list(px) == want[2] and list(py) == want[3]
            with pytest.raises(bags.CdrError):
                fast(raw[: max(16, len(raw) // 2)] if xy else raw[:8])


def test_frames_checked_and_moved_by_tf_static(tmp_path):
    store = rh.typestore()
    stream, want = _people_stream(store, frame="base_laser")
    path = rh.write_bag2(tmp_path / "plain", stream)
    with pytest.raises(TextDataError, match="frame 'base_laser', expected 'map'"):
        read_detections(path, bag=bags.BagOptions(topic="/people"))
    yaw = math.pi / 2
    tf = rh.tf_static(store, "map", "base_laser", 10.0, 20.0, yaw)
    with_tf = rh.write_bag2(
        tmp_path / "tf", [("/tf_static", "tf2_msgs/msg/TFMessage", rh.T0, tf), *stream]
    )
    d = read_detections(with_tf, bag=bags.BagOptions(topic="/people"))
    assert np.allclose(d.x, 10.0 - want[:, 2]) and np.allclose(d.y, 20.0 + want[:, 1])
    assert d.origins[0].frame == "base_laser"
    given = read_detections(path, bag=bags.BagOptions(topic="/people", transform=(1.0, 2.0, 0.0)))
    assert np.allclose(given.x, want[:, 1] + 1.0) and np.allclose(given.y, want[:, 2] + 2.0)
    same = read_detections(path, bag=bags.BagOptions(topic="/people", frame="base_laser"))
    assert np.allclose(same.x, want[:, 1])


def test_msg_def_file_for_a_type_the_bag_lacks(tmp_path):
    msg = tmp_path / "Sighting.msg"
    msg.write_text("std_msgs/Header header\ngeometry_msgs/Point[] where\n")
    types = bags.extra_types((f"my_msgs/msg/Sighting={msg}",))
    assert "my_msgs/msg/Sighting" in types
    with pytest.raises(bags.BagError, match="TYPE=FILE"):
        bags.extra_types((str(msg),))
    with pytest.raises(bags.BagError, match="cannot read"):
        bags.extra_types((f"my_msgs/msg/X={tmp_path / 'absent.msg'}",))


def _errors(capsys, argv) -> tuple[int, str]:
    code = trainer_main(argv)
    err = capsys.readouterr().err.strip()
    return code, err


def test_bad_bags_are_one_line_and_exit_2(tmp_path, capsys):
    store = rh.typestore()
    stream, _ = _people_stream(store)
    other = [("/chatter", "std_msgs/msg/String", rh.T0, store.types["std_msgs/msg/String"]("hi"))]
    good = rh.write_bag2(tmp_path / "good", stream + other)
    empty = rh.write_bag2(tmp_path / "empty", other + [("/people", bags.PEOPLE, rh.T0, None)][:0])
    silent = tmp_path / "silent"  # a People topic without a single message
    with rh.Writer(silent, version=9) as writer:
        writer.add_connection("/people", bags.PEOPLE, typestore=store)
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(b"\x89MCAP0\r\n" + bytes(RNG.integers(0, 256, 300, dtype=np.uint8)))
    cases = {
        "no topic /nope": [str(good), "--topic", "/nope"],
        "type std_msgs/msg/String": [str(good), "--topic", "/chatter"],
        "cannot read the bag": [str(corrupt)],
        "give --topic": [str(empty)],
        "no messages on topic /people": [str(silent), "--topic", "/people"],
        "no such file": [str(tmp_path / "absent.bag")],
    }
    for expected, argv in cases.items():
        code, err = _errors(capsys, ["evaluate", "--train", *argv[:1], "--test", *argv])
        assert code == 2, (expected, err)
        assert expected in err and len(err.splitlines()) == 1, err


def _two_days(store):
    """Two days of People messages a minute apart: 3 people from hour 8 to 18 after the
    bag's start (04:26-14:26 UTC), nobody the rest of each day."""
    stream = []
    for i in range(0, 2 * 86_400, 60):
        t = rh.T0 + i
        busy = 8 <= (i % 86_400) / 3600 < 18
        xy = [tuple(RNG.normal([2, 3], 0.5)) for _ in range(3 if busy else 0)]
        stream.append(("/people", bags.PEOPLE, t, rh.people(store, t, xy)))
    return stream


def test_evaluate_takes_bags(tmp_path, capsys):
    store = rh.typestore()
    stream = _two_days(store)
    half = len(stream) // 2
    train = rh.write_bag2(tmp_path / "train", stream[:half], "mcap")
    test = rh.write_bag1(
        tmp_path / "test.bag",
        [
            (
                a,
                b,
                c,
                rh.people(
                    rh.typestore(True),
                    m.header.stamp.sec,
                    [(p.position.x, p.position.y) for p in m.people],
                ),
            )
            for a, b, c, m in stream[half:]
        ],
    )
    code = trainer_main(
        [
            "evaluate",
            "--train",
            str(train),
            "--test",
            str(test),
            "--json",
            "--cells",
            "1",
            "--bins",
            "60",
            "--clusters",
            "1",
            "--periods",
            "1d",
        ]
    )
    out = capsys.readouterr()
    assert code == 0, out.err
    n_train = sum(len(m.people) for *_, m in stream[:half])
    n_test = sum(len(m.people) for *_, m in stream[half:])
    assert f"{n_train} training and {n_test} test detections" in out.err
    assert "whyte" in json.loads(out.out)["methods"]


STACK_SETTINGS = {"site": {"bounds": [-8.0, 12.0, -4.0, 17.0]}}


@pytest.mark.bus
def test_publish_replays_a_bag_exactly_once(stack, tmp_path):
    stream, want = _people_stream(rh.typestore(), n=300)
    path = rh.write_bag2(tmp_path / "rec", stream, "mcap")
    stack.router()
    stack.store()
    stack.ingest()
    pub = stack.start(
        "pub-bag",
        "-m",
        "whyte.ingest",
        "publish",
        "--config",
        str(stack.config),
        "--robot",
        "rosbot",
        "--file",
        str(path),
        "--topic",
        "/people",
        "--start",
        "2026-03-05",
        "--speed",
        "0",
    )
    assert pub.wait(60) == 0, stack.logs()
    for name in ("ingest", "store", "router"):
        assert stack.procs[name].terminate(10) == 0
    first_day = datetime.fromtimestamp(rh.T0, UTC).replace(hour=0, minute=0, second=0)
    offset = datetime(2026, 3, 5, tzinfo=UTC).timestamp() - first_day.timestamp()
    have = stored_detections(stack.root / "data")["rosbot"]
    assert have.shape == want.shape, stack.logs()
    assert np.allclose(
        sorted_rows(have), sorted_rows(want + np.array([offset, 0.0, 0.0])), atol=1e-6
    )


def test_publish_refuses_a_bad_bag_with_one_line(tmp_path, capsys):
    stream, _ = _people_stream(rh.typestore(), frame="laser")
    path = rh.write_bag2(tmp_path / "rec", stream)
    code = ingest_main(["publish", "--file", str(path), "--set", f"ingest.spool_dir={tmp_path}"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "frame 'laser'" in err and len(err.splitlines()) == 1, err


def test_fit_and_store_import_take_bags(tmp_path, capsys):
    from whyte.query import snapshot
    from whyte.store.cli import main as store_main
    from whyte.store.reader import ShardReader

    store = rh.typestore()
    stream = _two_days(store)
    rows = sum(len(m.people) for *_, m in stream)
    bag = rh.write_bag2(tmp_path / "two-days", stream, "mcap")
    out = tmp_path / "model.snap"
    code = trainer_main(["fit", str(bag), "--topic", "/people", "--out", str(out), "--tz", "UTC"])
    assert code == 0, capsys.readouterr().err
    capsys.readouterr()  # the fit's progress lines
    model = snapshot.loads(out.read_bytes())
    day0 = rh.T0 - rh.T0 % 86_400
    busy = model.box_counts(1.0, 3.0, 2.0, 4.0, day0 + 12 * 3600, day0 + 13 * 3600)
    quiet = model.box_counts(1.0, 3.0, 2.0, 4.0, day0 + 3 * 3600, day0 + 4 * 3600)
    assert busy > 10 * quiet  # it learnt the bag's working hours
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    argv = ["import", str(bag), "--topic", "/people", "--data-dir", str(data_dir), "--site", "s1"]
    buffer = io.StringIO()
    assert store_main([*argv, "--json"], out=buffer) == 0, capsys.readouterr().err
    (imported,) = json.loads(buffer.getvalue())["files"]
    assert imported["stored_detections"] == imported["detections"] == rows
    reader = ShardReader(data_dir, "s1", "UTC")
    stored = sum(reader.read_day(info.day).t.size for info in reader.days())
    assert stored == rows
    bad = ["import", str(bag), "--topic", "/nope", "--data-dir", str(data_dir), "--site", "s1"]
    assert store_main(bad, out=io.StringIO()) == 2
    err = capsys.readouterr().err.strip()
    assert "no topic /nope" in err and len(err.splitlines()) == 1, err
