"""Any people message: a field path to its positions (`--positions people[].pose.position`),
checked against the type's definition from the bag or `--msg-def`, for bags and live input."""

from __future__ import annotations

import numpy as np
import pytest
import ros2_helpers as rh
from rosbags.typesys import get_types_from_msg

from whyte.formats.dead_letters import DeadLetters
from whyte.formats.files import read_detections
from whyte.ros import bags, rmw
from whyte.ros import rmw_ingest as ros2
from whyte.ros.fieldpath import FieldPath, FieldPathError
from whyte.trainer.cli import main as trainer_main

ARRAY = "myrobot_msgs/msg/PersonArray"
PERSON = "myrobot_msgs/msg/Person"
ARRAY_MSG = "std_msgs/Header header\nmyrobot_msgs/Person[] people\n"
PERSON_MSG = "string id\ngeometry_msgs/Pose pose\n"
PATH = "people[].pose.position"


def msg_defs(tmp_path) -> tuple[str, ...]:
    (tmp_path / "PersonArray.msg").write_text(ARRAY_MSG)
    (tmp_path / "Person.msg").write_text(PERSON_MSG)
    return (f"{ARRAY}={tmp_path / 'PersonArray.msg'}", f"{PERSON}={tmp_path / 'Person.msg'}")


def custom_store():
    store = rh.typestore()
    store.register(get_types_from_msg(ARRAY_MSG, ARRAY))
    store.register(get_types_from_msg(PERSON_MSG, PERSON))
    return store


def person_array(store, t: float, xy, frame: str = "map"):
    pose = store.types["geometry_msgs/msg/Pose"]
    quaternion = store.types["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0)
    people = [
        store.types[PERSON](f"p{i}", pose(rh.point(store, x, y), quaternion))
        for i, (x, y) in enumerate(xy)
    ]
    return store.types[ARRAY](rh._header(store, t, frame), people)


def write_custom_bag(path, stream) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = custom_store()
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        conn = writer.add_connection("/tracked", ARRAY, typestore=store)
        for t, xy in stream:
            writer.write(conn, int(t * 1e9), store.serialize_cdr(person_array(store, t, xy), ARRAY))


STREAM = [(rh.T0 + k, [(1.0 + k, 2.0), (3.0, -1.0 - k)]) for k in range(3)] + [(rh.T0 + 3, [])]


def test_a_custom_people_array_reads_from_a_bag_with_a_field_path(tmp_path):
    path = tmp_path / "rec"
    write_custom_bag(path, STREAM)
    want = np.array([(t, x, y) for t, xy in STREAM for x, y in xy])
    for defs in ((), msg_defs(tmp_path)):  # the bag carries the definition; --msg-def too
        options = bags.BagOptions(topic="/tracked", positions=PATH, msg_defs=defs)
        data = read_detections(path, bag=options)
        assert np.allclose(np.column_stack([data.t, data.x, data.y]), want)
    assert data.origins[0].t1 == rh.T0 + 3  # the empty message counts in the watched span
    with pytest.raises(ValueError, match=r"not one of .* name its positions with --positions"):
        read_detections(path, bag=bags.BagOptions(topic="/tracked"))


@pytest.mark.parametrize(
    ("path", "message"),
    [
        ("people.pose.position", r"people is a sequence: write people\[\]"),
        ("people[].pose", "geometry_msgs/msg/Pose has no x and y"),
        ("people[].where", r"myrobot_msgs/msg/Person has no field 'where' \(fields: id, pose\)"),
        ("people[].id", "id is not a message"),
        ("header[].stamp", r"header is not a sequence: drop its \[\]"),
        ("people[].pose[].position", r"at most one \[\]"),
        ("people[-1]", "is not a field name"),
    ],
)
def test_a_wrong_field_path_is_one_line_naming_the_field(path, message):
    with pytest.raises(FieldPathError, match=message):
        FieldPath.parse(path).check(ARRAY, custom_store().fielddefs)


def test_a_type_without_its_definition_or_header_is_refused():
    store = custom_store()
    with pytest.raises(FieldPathError, match=r"no definition of a_msgs/msg/X \(give it with"):
        FieldPath.parse("people[].pose.position").check("a_msgs/msg/X", store.fielddefs)
    with pytest.raises(FieldPathError, match="has no header"):
        FieldPath.parse("pose.position").check(PERSON, store.fielddefs)


def test_the_commands_take_positions(tmp_path, capsys):
    path = tmp_path / "rec"
    write_custom_bag(path, STREAM)
    defs = [arg for spec in msg_defs(tmp_path) for arg in ("--msg-def", spec)]
    argv = ["fit", str(path), "--topic", "/tracked", *defs, "--out", str(tmp_path / "m.whyte")]
    assert trainer_main([*argv, "--positions", "people[].nope"]) == 2
    err = capsys.readouterr().err
    assert "has no field 'nope'" in err and err.count("\n") == 1


def test_live_rmw_input_of_a_custom_type_with_a_field_path(tmp_path):
    store = custom_store()
    options = ros2.Ros2Options("/tracked", ARRAY, msg_defs=msg_defs(tmp_path), positions=PATH)
    decoder = ros2.Decoder(options, (-8.0, 12.0, -4.0, 17.0), DeadLetters(tmp_path), "r1")
    key = f"0/tracked/{rmw.dds_type(ARRAY)}/RIHS01_x"
    raw = bytes(store.serialize_cdr(person_array(store, 5.5, [(1.0, 2.0), (3.0, -1.0)]), ARRAY))
    sample = (key, raw, rmw.encode_attachment(rmw.Attachment(1, 0, bytes(16))), 9.0)
    assert decoder.handle(sample) == (5.5, [1.0, 3.0], [2.0, -1.0])
    with pytest.raises(ValueError, match="name its positions with --positions"):
        ros2.Decoder(
            ros2.Ros2Options("/tracked", ARRAY, msg_defs=msg_defs(tmp_path)),
            (-8.0, 12.0, -4.0, 17.0),
            DeadLetters(tmp_path),
            "r1",
        )
