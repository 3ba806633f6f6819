"""Bags written by real ROS tools, not by whyte nor by rosbags, read back through whyte.

ROS 1: Debian's `python3-rosbag` (the ROS 1 C++/Python bag library, with genpy message
classes) run by the system Python. ROS 2: `mcap-ros2-support`, Foxglove's MCAP writer, which
serialises CDR on its own. `.ci/run` installs both; each test says what is missing when not.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from whyte.formats.files import read_detections

WRITER_1 = Path(__file__).with_name("peers") / "rosbag1_writer.py"
SEP = "=" * 80 + "\n"
POINT = f"{SEP}MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
HEADER_2 = (
    f"{SEP}MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    f"{SEP}MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
)
PEOPLE_2 = (
    "std_msgs/Header header\npeople_msgs/Person[] people\n"
    + HEADER_2
    + f"{SEP}MSG: people_msgs/Person\nstring name\ngeometry_msgs/Point position\n"
    "geometry_msgs/Point velocity\nfloat64 reliability\nstring[] tagnames\nstring[] tags\n" + POINT
)
POSE_ARRAY_2 = (
    "std_msgs/Header header\ngeometry_msgs/Pose[] poses\n"
    + HEADER_2
    + f"{SEP}MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\n"
    "geometry_msgs/Quaternion orientation\n"
    + POINT
    + f"{SEP}MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
)


def recording(seed: int, n: int = 60) -> list[tuple[float, list[tuple[float, float]]]]:
    """n messages 1 s apart on 24 May 2017, 0..3 people each, at millisecond stamps."""
    rng = np.random.default_rng(seed)
    t0 = 1_495_620_000.0
    return [
        (t0 + i + 0.125, [tuple(rng.uniform(-8, 12, 2).round(6)) for _ in range(i % 4)])
        for i in range(n)
    ]


def rows_of(messages) -> np.ndarray:
    return np.array([(t, x, y) for t, xy in messages for x, y in xy])


def system_python_with_rosbag() -> str:
    python = shutil.which("python3", path="/usr/bin:/bin")
    probe = "import rosbag, genpy, geometry_msgs.msg"
    if python is None or subprocess.run([python, "-c", probe], capture_output=True).returncode:
        pytest.skip(
            "Debian's ROS 1 bag writer is absent: apt-get install python3-rosbag "
            "python3-geometry-msgs (.ci/run does)"
        )
    return python


def assert_read_back(path: Path, messages) -> None:
    data = read_detections(path)
    expected = rows_of(messages)
    got = np.column_stack([data.t, data.x, data.y])
    order = np.lexsort((got[:, 2], got[:, 1], got[:, 0]))
    want = np.lexsort((expected[:, 2], expected[:, 1], expected[:, 0]))
    np.testing.assert_allclose(got[order, 0], expected[want, 0], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(got[order, 1:], expected[want, 1:])
    # the topic's first to last message is the watched span, empty messages included
    (span,) = data.coverage
    assert span == pytest.approx([messages[0][0], messages[-1][0]], abs=0.02)


@pytest.mark.parametrize("kind", ["people", "poses"])
def test_a_ros1_bag_written_by_debians_rosbag_reads_back_exactly(tmp_path, kind):
    python = system_python_with_rosbag()
    messages = recording(seed=11 if kind == "people" else 12)
    out = tmp_path / f"{kind}.bag"
    spec = {"out": str(out), "type": kind, "messages": messages}
    done = subprocess.run(
        [python, str(WRITER_1)], input=json.dumps(spec), capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert_read_back(out, messages)


def person(x: float, y: float) -> dict:
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    position = {"x": x, "y": y, "z": 0.0}
    return {"name": "", "position": position, "velocity": zero, "reliability": 1.0,
            "tagnames": [], "tags": []}  # fmt: skip


def pose(x: float, y: float) -> dict:
    orientation = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    return {"position": {"x": x, "y": y, "z": 0.0}, "orientation": orientation}


@pytest.mark.parametrize("kind", ["people", "poses"])
def test_an_mcap_written_by_mcap_ros2_reads_back_exactly(tmp_path, kind):
    writer = pytest.importorskip(
        "mcap_ros2.writer", reason="mcap-ros2-support is absent (the [test] extra installs it)"
    )
    messages = recording(seed=21 if kind == "people" else 22)
    datatype, text, field, item, topic = (
        ("people_msgs/msg/People", PEOPLE_2, "people", person, "/people")
        if kind == "people"
        else ("geometry_msgs/msg/PoseArray", POSE_ARRAY_2, "poses", pose, "/poses")
    )
    out = tmp_path / f"{kind}.mcap"
    with out.open("wb") as stream, writer.Writer(stream) as mcap:
        schema = mcap.register_msgdef(datatype, text)
        for t, xy in messages:
            sec, nanosec = int(t), round((t - int(t)) * 1e9)
            header = {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": "map"}
            message = {"header": header, field: [item(x, y) for x, y in xy]}
            mcap.write_message(topic, schema, message, log_time=round((t + 0.01) * 1e9))
    assert_read_back(out, messages)
