"""Real ROS bags and CDR messages for the ROS tests, written with rosbags' own writers."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from whyte.ros.bags import extra_types

T0 = 1_780_000_000.0  # a fixed epoch for the recordings (2026-05-28)


def typestore(ros1: bool = False) -> Any:
    """The Jazzy (or Noetic) store plus the people_msgs types shipped with whyte."""
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    store.register({k: v for k, v in extra_types(()).items() if k not in store.fielddefs})
    return store


def _header(store: Any, t: float, frame: str) -> Any:
    sec = int(np.floor(t))
    Time = store.types["builtin_interfaces/msg/Time"]
    Header = store.types["std_msgs/msg/Header"]
    stamp = Time(sec=sec, nanosec=round((t - sec) * 1e9) % 1_000_000_000)
    if "seq" in Header.__dataclass_fields__:  # ROS 1
        return Header(seq=0, stamp=stamp, frame_id=frame)
    return Header(stamp=stamp, frame_id=frame)


def point(store: Any, x: float, y: float) -> Any:
    return store.types["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)


def people(store: Any, t: float, xy: Sequence[tuple[float, float]], frame: str = "map") -> Any:
    Person = store.types["people_msgs/msg/Person"]
    persons = [
        Person(
            name=f"p{i}",
            position=point(store, x, y),
            velocity=point(store, 0.1, -0.2),
            reliability=0.9,
            tagnames=["k"] * (i % 2),
            tags=["v"] * (i % 2),
        )
        for i, (x, y) in enumerate(xy)
    ]
    return store.types["people_msgs/msg/People"](header=_header(store, t, frame), people=persons)


def measurements(store: Any, t: float, xy: Sequence[tuple[float, float]], frame: str = "map"):
    PM = store.types["people_msgs/msg/PositionMeasurement"]
    items = [
        PM(
            header=_header(store, t, frame),
            name="leg",
            object_id=f"o{i}",
            pos=point(store, x, y),
            reliability=0.5,
            covariance=np.zeros(9),
            initialization=i % 2,
        )
        for i, (x, y) in enumerate(xy)
    ]
    return store.types["people_msgs/msg/PositionMeasurementArray"](
        header=_header(store, t, frame), people=items, cooccurrence=np.array([0.5], np.float32)
    )


def pose_array(store: Any, t: float, xy: Sequence[tuple[float, float]], frame: str = "map"):
    Pose = store.types["geometry_msgs/msg/Pose"]
    Quat = store.types["geometry_msgs/msg/Quaternion"]
    poses = [Pose(position=point(store, x, y), orientation=Quat(x=0, y=0, z=0, w=1)) for x, y in xy]
    return store.types["geometry_msgs/msg/PoseArray"](header=_header(store, t, frame), poses=poses)


def point_stamped(store: Any, t: float, x: float, y: float, frame: str = "map"):
    return store.types["geometry_msgs/msg/PointStamped"](
        header=_header(store, t, frame), point=point(store, x, y)
    )


def tf_static(store: Any, parent: str, child: str, x: float, y: float, yaw: float) -> Any:
    Vec = store.types["geometry_msgs/msg/Vector3"]
    Quat = store.types["geometry_msgs/msg/Quaternion"]
    TF = store.types["geometry_msgs/msg/Transform"]
    TFS = store.types["geometry_msgs/msg/TransformStamped"]
    q = Quat(x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2)))
    tf = TFS(
        header=_header(store, T0, parent),
        child_frame_id=child,
        transform=TF(translation=Vec(x=x, y=y, z=0.0), rotation=q),
    )
    return store.types["tf2_msgs/msg/TFMessage"](transforms=[tf])


Stream = list[tuple[str, str, float, Any]]  # topic, type, receive time, message


def write_bag2(path: Path, stream: Stream, storage: str = "sqlite3") -> Path:
    store = typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns: dict[str, Any] = {}
        for topic, msgtype, t, msg in stream:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conns[topic], int(t * 1e9), store.serialize_cdr(msg, msgtype))
    return path


def write_bag1(path: Path, stream: Stream) -> Path:
    store = typestore(ros1=True)
    with Writer1(path) as writer:
        conns: dict[str, Any] = {}
        for topic, msgtype, t, msg in stream:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conns[topic], int(t * 1e9), store.serialize_ros1(msg, msgtype))
    return path
