"""The pure core of whyte-ingest ros2: decoding rmw_zenoh samples and batching rows."""

from __future__ import annotations

import numpy as np
import pytest
import ros2_helpers as rh

from whyte.formats import wire
from whyte.formats.dead_letters import DeadLetters, read_dead_letters
from whyte.ingest.cli import main as ingest_main
from whyte.ros import bags, rmw
from whyte.ros import rmw_ingest as ros2

KEY = "0/people/people_msgs::msg::dds_::People_/RIHS01_x"


def _decoder(tmp_path, **options) -> ros2.Decoder:
    opts = ros2.Ros2Options("/people", bags.PEOPLE, **options)
    return ros2.Decoder(opts, (-8.0, 12.0, -4.0, 17.0), DeadLetters(tmp_path), "r1")


def _sample(store, t, xy, seq=1, frame="map", gid=bytes(16), received=99.0):
    raw = bytes(store.serialize_cdr(rh.people(store, t, xy, frame), bags.PEOPLE))
    return KEY, raw, rmw.encode_attachment(rmw.Attachment(seq, 0, gid)), received


def test_decoder_rows_transform_receive_time_and_duplicates(tmp_path):
    store = rh.typestore()
    dec = _decoder(tmp_path)
    assert dec.handle(_sample(store, 5.5, [(1.0, 2.0), (3.0, -1.0)])) == (
        5.5,
        [1.0, 3.0],
        [2.0, -1.0],
    )
    assert dec.handle(_sample(store, 5.5, [(1.0, 2.0)])) is None  # same gid, same seq
    assert dec.handle(_sample(store, 6.0, [], seq=2)) == (6.0, [], [])
    assert (dec.counters.duplicates, dec.counters.empty, dec.counters.positions) == (1, 1, 2)
    moved = _decoder(tmp_path, transform=(10.0, 0.0, np.pi), time="receive")
    t, x, y = moved.handle(_sample(store, 5.5, [(1.0, 2.0)], frame="laser"))
    assert t == 99.0 and np.allclose([x[0], y[0]], [9.0, -2.0])
    assert list(read_dead_letters(tmp_path)) == []


def test_decoder_refuses_and_dead_letters(tmp_path):
    store = rh.typestore()
    dec = _decoder(tmp_path)
    good = _sample(store, 1.0, [(1.0, 1.0)])
    cases = [
        (("0/people/geometry_msgs::msg::dds_::PoseArray_/h", *good[1:]), "wrong_type"),
        (_sample(store, 1.0, [(1.0, 1.0)], seq=3, frame="laser"), "wrong_frame"),
        ((KEY, good[1][:30], _sample(store, 0, [], seq=4)[2], 0.0), "undecodable"),
        ((KEY, good[1], b"\x01", 0.0), "bad_attachment"),
        (_sample(store, 1.0, [(99.0, 1.0)], seq=5), "outside"),
        (_sample(store, 1.0, [(float("nan"), 1.0)], seq=6), "undecodable"),
    ]
    for sample, counter in cases:
        before = getattr(dec.counters, counter)
        assert dec.handle(sample) is None
        assert getattr(dec.counters, counter) == before + 1, counter
    letters = list(read_dead_letters(tmp_path))
    assert len(letters) == len(cases) == dec.counters.rejected
    assert {letter.robot for letter in letters} == {"r1"}


def test_batcher_seqs_batches_and_coverage():
    b = ros2.Batcher("s", "r", "map", (0, 1, 0, 1), 10, 3, 5.0, 60.0, 1000.0)
    b.add((3.0, [0.1, 0.2], [0.3, 0.4]), 1000.0)
    assert list(b.due(1001.0)) == []
    b.add((2.0, [0.5, 0.6], [0.7, 0.8]), 1001.0)
    (first,) = list(b.due(1001.5))
    seq, _, leaf, payload, n = first
    batch = wire.decode(payload)
    assert (seq, leaf, n) == (10, "detections", 3) and batch.t.tolist() == [2.0, 3.0, 3.0]
    assert batch.x.tolist() == [0.5, 0.1, 0.2]  # sorted by time, stable
    out = list(b.due(1061.0))  # the rest has aged; a minute was watched
    assert [(m[0], m[2], m[4]) for m in out] == [(11, "detections", 1), (12, "coverage", 0)]
    cover = wire.decode(out[1][3])
    assert (cover.t0, cover.t1) == (1000.0, 1061.0)


def test_ros2_command_refuses_bad_options_with_one_line(tmp_path, capsys):
    base = ["ros2", "--set", f"ingest.spool_dir={tmp_path}", "--topic", "/people"]
    for extra, expected in (
        (["--type", "std_msgs/msg/String"], "--type must be one of"),
        (["--type", bags.PEOPLE, "--topic", "/a/*"], "not a usable ROS topic"),
    ):
        code = ingest_main(base + extra)
        err = capsys.readouterr().err.strip()
        assert code == 2 and expected in err and len(err.splitlines()) == 1, err


@pytest.mark.parametrize("msgtype", [bags.POINT, bags.POSE_ARRAY])
def test_decode_cdr_other_types(msgtype):
    store = rh.typestore()
    msg = (
        rh.point_stamped(store, 2.0, 1.0, 2.0)
        if msgtype == bags.POINT
        else rh.pose_array(store, 2.0, [(1.0, 2.0)])
    )
    stamp, frame, xs, ys = bags.decode_cdr(bytes(store.serialize_cdr(msg, msgtype)), msgtype, store)
    assert (stamp, frame, list(xs), list(ys)) == (2.0, "map", [1.0], [2.0])
