"""People detections from recorded ROS bags (rosbag2 sqlite3/MCAP, ROS 1 ``.bag``).

Read with the ``rosbags`` library (pure Python, ``pip install 'whyte[ros]'``),
imported only here and only when a bag is read. Each supported message type
becomes rows (t, x, y):

- ``people_msgs/msg/People``: one row per person (``position``);
- ``people_msgs/msg/PositionMeasurementArray``: one row per measurement (``pos``);
- ``geometry_msgs/msg/PoseArray``: one row per pose;
- ``geometry_msgs/msg/PointStamped`` / ``PoseStamped``: one row per message;
- any other type the bag or ``--msg-def`` defines, with ``--positions PATH``
  naming the field path to its points (``people[].pose.position``, see
  ``fieldpath.py``), checked against the definition before reading.

t is the message's header stamp (``time="header"``) or the bag's receive time
(``time="receive"``). Positions must be in the map frame (``frame``); a
detection in another frame is moved by a planar static transform, given
(``transform``) or found on the bag's ``/tf_static``; without one the frame is
refused with one line naming it. Type definitions come from the bag itself,
from ``msg_defs`` files, or from the ``people_msgs`` definitions shipped in
``ros/msg/``. rosbag2 payloads of the People, PositionMeasurementArray
and PoseArray types are decoded by a small CDR reader of our own (tested
against rosbags' deserializer), the rest by rosbags.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from whyte.ros.fieldpath import FieldPath, FieldPathError

__all__ = ["SUPPORTED_TYPES", "BagData", "BagError", "BagOptions", "Origin", "is_bag", "read_bag"]

PEOPLE = "people_msgs/msg/People"
MEASUREMENTS = "people_msgs/msg/PositionMeasurementArray"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
POINT = "geometry_msgs/msg/PointStamped"
POSE = "geometry_msgs/msg/PoseStamped"
SUPPORTED_TYPES = (PEOPLE, MEASUREMENTS, POSE_ARRAY, POINT, POSE)
TF_STATIC = "/tf_static"
MSG_DIR = Path(__file__).with_name("msg")  # people_msgs .msg texts (not in rosbags' stores)


class BagError(ValueError):
    """A bag cannot be read as detections (one line naming the bag and the cause).

    ``readers.read_detections`` turns it into its TextDataError."""


@dataclass(frozen=True)
class Origin:
    """Where detections came from (a bag's topic in one frame) and the span it was watched."""

    source: str  # the bag
    topic: str
    frame: str  # the frame the detections were recorded in
    t0: float
    t1: float


@dataclass(frozen=True)
class BagData:
    """Rows of one topic, sorted by t, with the topic's span and where they came from."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    span: tuple[float, float]  # the topic's first to last message (the watched time)
    origins: tuple[Origin, ...]
    name: str
    left_out: int = 0  # detections of messages stamped outside `BagOptions.window`

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass(frozen=True)
class BagOptions:
    """How to turn a bag's messages into detections (see the module docstring)."""

    topic: str | None = None  # None: the bag's only topic of a supported type
    msg_defs: tuple[str, ...] = ()  # "TYPE=FILE" or a FILE named like Type.msg under pkg/msg/
    time: str = "header"  # or "receive"
    frame: str = "map"
    transform: tuple[float, float, float] | None = None  # x, y, yaw: message frame -> map
    positions: str | None = None  # a field path (fieldpath.py): any type, not only the five
    window: tuple[float, float] | None = None  # plausible times; messages outside are left out
    max_rows: int = 20_000_000  # detections held at most (memory stays bounded)


def is_bag(path: str | Path) -> bool:
    """A rosbag2 directory (metadata.yaml), a ``.db3``/``.mcap`` file or a ROS 1 ``.bag``."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix in {".db3", ".mcap", ".bag"}


def read_bag(path: str | Path, options: BagOptions = BagOptions()) -> BagData:
    """Rows (t, x, y) of one topic of a bag, sorted by t; its coverage is the topic's
    first to last message, its origins (bag, topic, frame) per recorded frame."""
    path = Path(path)
    if options.time not in ("header", "receive"):
        raise BagError(f"--time must be 'header' or 'receive', got {options.time!r}")
    _import_rosbags()
    try:
        return _read(path, options)
    except BagError:
        raise
    except Exception as exc:  # rosbags raises many kinds on corrupt input
        raise BagError(f"{path}: cannot read the bag: {reason(exc)}") from None


# -- opening ---------------------------------------------------------------------------


def _import_rosbags() -> None:
    try:
        import rosbags.highlevel
    except ImportError:
        raise BagError(
            "reading ROS bags needs the rosbags library: pip install 'whyte[ros]'"
        ) from None
    return rosbags


def _reader_paths(path: Path) -> list[Path]:
    if not path.exists():
        raise BagError(f"{path}: no such file or directory")
    if path.suffix in {".db3", ".mcap"} and (path.parent / "metadata.yaml").is_file():
        return [path.parent]  # a storage file of a rosbag2 directory: read the directory
    return [path]


def typestore(msg_defs: tuple[str, ...] = ()) -> Any:
    """rosbags' ROS 2 Jazzy type store plus people_msgs and the `msg_defs` types."""
    _import_rosbags()
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    extra = extra_types(msg_defs)
    store.register({k: v for k, v in extra.items() if k not in store.fielddefs})
    return store


def decode_cdr(
    raw: bytes | memoryview, msgtype: str, store: Any, extract: Extract | None = None
) -> tuple[float, str, Any, Any]:
    """(stamp, frame, xs, ys) of one CDR message of a supported type, or of any type whose
    rows `extract` reads (a field path's, see `extractor`)."""
    fast = FAST_CDR.get(msgtype) if extract is None else None
    if fast is not None:
        return fast(raw)
    return (extract or EXTRACT[msgtype])(store.deserialize_cdr(raw, msgtype))


def _read(path: Path, options: BagOptions) -> BagData:
    from rosbags.highlevel import AnyReader

    fallback = typestore(options.msg_defs)
    with AnyReader(_reader_paths(path), default_typestore=fallback) as reader:
        _register_missing(reader, options.msg_defs)
        connections = _topic(reader, path, options.topic, options.positions is not None)
        msgtype = connections[0].msgtype
        extract = extractor(msgtype, options.positions, reader.typestore.fielddefs)
        frames = _static_frames(reader, options)
        t, x, y, runs, span, left_out = _rows(
            reader, connections, extract, options, reader.is2, path
        )
        topic = connections[0].topic
        if span is None:
            detail = f" stamped in {options.window}" if left_out else ""
            raise BagError(f"{path}: no messages on topic {topic}{detail}")
        x, y = _to_map(x, y, runs, frames, options, path)
    order = np.argsort(t, kind="stable")
    frames_seen = sorted({f for f, _ in runs}) or [options.frame]
    return BagData(
        t[order],
        x[order],
        y[order],
        span,
        tuple(Origin(str(path), topic, f, *span) for f in frames_seen),
        str(path),
        left_out,
    )


def extra_types(msg_defs: tuple[str, ...]) -> dict[str, Any]:
    """Type definitions of the shipped people_msgs texts and of `msg_defs` (TYPE=FILE)."""
    from rosbags.typesys import get_types_from_msg

    types: dict[str, Any] = {}
    for file in sorted(MSG_DIR.glob("*.msg")):
        types.update(get_types_from_msg(file.read_text(), f"people_msgs/msg/{file.stem}"))
    for spec in msg_defs:
        name, file = _msg_def(spec)
        try:
            text = Path(file).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise BagError(f"--msg-def {spec}: cannot read {file}: {reason(exc)}") from None
        try:
            types.update(get_types_from_msg(text, name))
        except Exception as exc:
            raise BagError(f"--msg-def {spec}: not a message definition: {reason(exc)}") from None
    return types


def _msg_def(spec: str) -> tuple[str, str]:
    if "=" in spec:
        name, file = spec.split("=", 1)
    else:  # .../people_msgs/msg/People.msg
        parts = Path(spec).with_suffix("").parts
        if len(parts) < 3 or parts[-2] != "msg":
            raise BagError(
                f"--msg-def {spec}: give TYPE=FILE (e.g. people_msgs/msg/People=People.msg) "
                "or a file under PKG/msg/"
            )
        name, file = "/".join(parts[-3:]), spec
    if name.count("/") != 2:
        raise BagError(f"--msg-def {spec}: type must be pkg/msg/Name, got {name!r}")
    return name, file


def _register_missing(reader: Any, msg_defs: tuple[str, ...]) -> None:
    """Types the bag uses but does not define: from the shipped texts and --msg-def."""
    known = reader.typestore.fielddefs
    if all(c.msgtype in known for c in reader.connections):
        return
    extra = extra_types(msg_defs)
    reader.typestore.register({k: v for k, v in extra.items() if k not in known})


def extractor(msgtype: str, positions: str | None, fielddefs: Any) -> Extract:
    """How rows come out of a decoded message: the `positions` field path (checked against the
    type's definition), else the extractor of a supported type."""
    if positions is None:
        return EXTRACT[msgtype]
    try:
        path = FieldPath.parse(positions)
        path.check(msgtype, fielddefs)
    except FieldPathError as exc:
        raise BagError(str(exc)) from None
    return path.extract


def _topic(reader: Any, path: Path, topic: str | None, any_type: bool = False) -> list[Any]:
    """The connections of the wanted topic (checked: present, of a supported type unless
    `any_type`: a field path reads it)."""
    topics = {c.topic: c.msgtype for c in reader.connections}
    if topic is None:
        usable = sorted(
            t for t, m in topics.items() if m in SUPPORTED_TYPES or (any_type and t != TF_STATIC)
        )
        if len(usable) != 1:
            listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
            raise BagError(
                f"{path}: give --topic; "
                + ("no topic has" if not usable else "several topics have")
                + f" a supported type; topics: {listing}"
            )
        topic = usable[0]
    if topic not in topics:
        listing = ", ".join(sorted(topics)) or "none"
        raise BagError(f"{path}: no topic {topic} in the bag (topics: {listing})")
    if topics[topic] not in SUPPORTED_TYPES and not any_type:
        raise BagError(
            f"{path}: topic {topic} has type {topics[topic]}, not one of "
            f"{', '.join(SUPPORTED_TYPES)} (another type: name its positions with --positions)"
        )
    return [c for c in reader.connections if c.topic == topic]


# -- frames ----------------------------------------------------------------------------


def _static_frames(reader: Any, options: BagOptions) -> dict[str, tuple[float, float, float]]:
    """Planar transforms child -> map frame from /tf_static (direct edges only)."""
    found: dict[str, tuple[float, float, float]] = {}
    conns = [c for c in reader.connections if c.topic == TF_STATIC]
    if not conns or options.transform is not None:
        return found
    for conn, _, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        for tf in msg.transforms:
            if bare(tf.header.frame_id) == options.frame:
                q, p = tf.transform.rotation, tf.transform.translation
                yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
                found[bare(tf.child_frame_id)] = (p.x, p.y, yaw)
    return found


def _to_map(
    x: np.ndarray,
    y: np.ndarray,
    runs: list[tuple[str, int]],
    frames: dict[str, tuple[float, float, float]],
    options: BagOptions,
    path: Path,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of each run of another frame moved into the map frame (or refused)."""
    lo = 0
    for name, n in runs:
        sl = slice(lo, lo + n)
        lo += n
        if name == options.frame:
            continue
        tf = options.transform or frames.get(name)
        if tf is None:
            raise BagError(
                f"{path}: detections in frame {name!r}, expected {options.frame!r}; give "
                f"--frame {name}, a transform (--tf X Y YAW) or record {TF_STATIC}"
            )
        c, s = math.cos(tf[2]), math.sin(tf[2])
        xm, ym = x[sl].copy(), y[sl].copy()
        x[sl], y[sl] = tf[0] + c * xm - s * ym, tf[1] + s * xm + c * ym
    return x, y


def bare(frame: str) -> str:
    return frame[1:] if frame.startswith("/") else frame


# -- messages to rows ------------------------------------------------------------------

Extract = Callable[[Any], tuple[float, str, list[float], list[float]]]


def _rows(
    reader: Any, connections: list[Any], slow: Extract, options: BagOptions, cdr: bool, path: Path
) -> tuple[
    np.ndarray, np.ndarray, np.ndarray, list[tuple[str, int]], tuple[float, float] | None, int
]:
    """Rows of the topic (`slow` reads a decoded message), their frames as runs (frame,
    rows), the topic's time span (empty messages included) and the detections of messages
    stamped outside `options.window`."""
    msgtype = connections[0].msgtype
    stamps: list[float] = []  # per message with people
    counts: list[int] = []
    xs: list[float] = []
    ys: list[float] = []
    runs: list[tuple[str, int]] = []  # (frame, rows): frames change rarely
    lo, hi = math.inf, -math.inf
    left_out = 0
    decode = _message_decoder(reader, msgtype, slow, options, cdr)
    for index, (conn, stamp_ns, raw) in enumerate(reader.messages(connections=connections)):
        try:
            t, frame, px, py = decode(conn, stamp_ns, raw)
        except (CdrError, struct.error, ValueError, TypeError, AttributeError, LookupError) as exc:
            why = "message is truncated" if isinstance(exc, struct.error) else reason(exc)
            raise BagError(f"{path}: message {index} ({msgtype} on {conn.topic}): {why}") from None
        n = len(px)
        if options.window is not None and not options.window[0] <= t <= options.window[1]:
            left_out += n  # an implausible stamp: neither rows nor watched time
            continue
        lo, hi = min(lo, t), max(hi, t)
        if not n:
            continue
        if len(xs) + n > options.max_rows:
            raise BagError(f"{path}: more than {options.max_rows} detections; split the bag")
        stamps.append(t)
        counts.append(n)
        xs.extend(px)
        ys.extend(py)
        if runs and runs[-1][0] == frame:
            runs[-1] = (frame, runs[-1][1] + n)
        else:
            runs.append((frame, n))
    span = (lo, hi) if lo <= hi else None
    t_all = np.repeat(np.array(stamps, dtype=float), np.array(counts, dtype=np.int64))
    x_all, y_all = np.array(xs, dtype=float), np.array(ys, dtype=float)
    if not (np.isfinite(x_all).all() and np.isfinite(y_all).all() and np.isfinite(t_all).all()):
        raise BagError(f"{path}: a message holds a non-finite time or position")
    return t_all, x_all, y_all, [(bare(f), n) for f, n in runs], span, left_out


def _message_decoder(
    reader: Any, msgtype: str, slow: Extract, options: BagOptions, cdr: bool
) -> Callable[[Any, int, Any], tuple[float, str, Any, Any]]:
    """(connection, receive stamp in ns, raw bytes) -> (t, frame, xs, ys) of one message."""
    fast = _BARE_CDR.get(msgtype) if cdr and options.positions is None else None
    receive = options.time == "receive"

    def decode(conn: Any, stamp_ns: int, raw: Any) -> tuple[float, str, Any, Any]:
        if fast is not None:
            stamp, frame, px, py = fast(raw)
        else:
            stamp, frame, px, py = slow(reader.deserialize(raw, conn.msgtype))
        return (stamp_ns * 1e-9 if receive else stamp), frame, px, py

    return decode


# The five known types are field paths too: one walk of the decoded message for all.
EXTRACT: dict[str, Extract] = {
    PEOPLE: FieldPath.parse("people[].position").extract,
    MEASUREMENTS: FieldPath.parse("people[].pos").extract,
    POSE_ARRAY: FieldPath.parse("poses[].position").extract,
    POINT: FieldPath.parse("point").extract,
    POSE: FieldPath.parse("pose.position").extract,
}


# -- a small CDR reader for the array types (rosbags' generic path is slower) ------------

_U32 = struct.Struct("<I")
_XY = struct.Struct("<dd")


class CdrError(ValueError):
    """A CDR payload is truncated or malformed."""


def _string_end(buf: bytes | memoryview, pos: int) -> int:
    """Position after a CDR string starting at the 4-aligned `pos`."""
    (n,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + n
    if n == 0 or end > len(buf):
        raise CdrError("string runs past the end of the message")
    return end


_HEAD = struct.Struct("<xBxxiII")  # encapsulation, stamp sec, nanosec, frame_id length


def _header(buf: bytes | memoryview) -> tuple[float, str, int]:
    """(stamp, frame_id, position after the header) of a little-endian CDR message."""
    if len(buf) < 17:
        raise CdrError("message is truncated")
    kind, sec, nsec, n = _HEAD.unpack_from(buf, 0)
    end = 16 + n
    if kind != 1 or n == 0 or end > len(buf):  # encapsulation CDR_LE (0x0001)
        raise CdrError("not a little-endian CDR message with a header")
    frame = bytes(buf[16 : end - 1]).decode("utf-8", "replace")
    return sec + nsec * 1e-9, frame, end


def _align(pos: int, n: int) -> int:
    """Align a buffer position; CDR alignment counts from after the 4-byte encapsulation."""
    return 4 + ((pos - 4 + n - 1) // n) * n


def _skip_strings(buf: bytes | memoryview, pos: int) -> int:
    """Position after a CDR string array starting at `pos` (its 4-byte count)."""
    u32 = _U32.unpack_from
    pos = (pos + 3) & ~3
    (count,) = u32(buf, pos)
    pos += 4
    for _ in range(count):
        pos = (pos + 3) & ~3
        (n,) = u32(buf, pos)
        if n == 0:
            raise CdrError("a string without its terminating NUL")
        pos += 4 + n
    return pos


_PERSON = struct.Struct("<dd40xII")  # x, y, (z, velocity, reliability), two array lengths


def cdr_people(buf: bytes | memoryview) -> tuple[float, str, list[float], list[float]]:
    """people_msgs/msg/People: stamp, frame and each person's position x, y.

    Inlined on purpose (the bag benchmark's hot loop). Per person: the name
    string, 8-alignment, position (x, y, z), velocity, reliability, then the
    string arrays tagnames and tags; when tagnames is empty (the usual case)
    one unpack reads x, y and both array lengths.
    """
    stamp, frame, pos = _header(buf)
    u32, person = _U32.unpack_from, _PERSON.unpack_from
    pos = (pos + 3) & ~3
    (count,) = u32(buf, pos)
    pos += 4
    xs: list[float] = []
    ys: list[float] = []
    add_x, add_y = xs.append, ys.append
    for _ in range(count):
        pos = (pos + 3) & ~3
        pos += 4 + u32(buf, pos)[0]  # name
        pos = ((pos + 3) & ~7) + 4  # 8-aligned, counting from after the encapsulation
        x, y, tagnames, tags = person(buf, pos)
        add_x(x)
        add_y(y)
        pos += 60
        if tagnames:
            pos = _skip_strings(buf, pos - 4)
            (tags,) = u32(buf, pos)
            pos += 4
        else:
            pos += 4
        if tags:
            pos = _skip_strings(buf, pos - 4)
    if pos > len(buf):
        raise CdrError("message is truncated")
    return stamp, frame, xs, ys


def cdr_measurements(buf: bytes | memoryview) -> tuple[float, str, list[float], list[float]]:
    """people_msgs/msg/PositionMeasurementArray: stamp, frame and each pos x, y."""
    stamp, frame, pos = _header(buf)
    pos = _align(pos, 4)
    (count,) = _U32.unpack_from(buf, pos)
    pos += 4
    xs, ys = [], []
    for _ in range(count):
        pos = _align(pos, 4) + 8  # header stamp
        pos = _string_end(buf, pos)  # header frame_id
        pos = _string_end(buf, _align(pos, 4))  # name
        pos = _string_end(buf, _align(pos, 4))  # object_id
        pos = _align(pos, 8)
        x, y = _XY.unpack_from(buf, pos)
        xs.append(x)
        ys.append(y)
        pos += 3 * 8 + 8 + 9 * 8 + 1  # pos, reliability, covariance, initialization
    if pos > len(buf):
        raise CdrError("message is truncated")
    return stamp, frame, xs, ys


def cdr_pose_array(buf: bytes | memoryview) -> tuple[float, str, np.ndarray, np.ndarray]:
    """geometry_msgs/msg/PoseArray: stamp, frame and each pose's position x, y."""
    stamp, frame, pos = _header(buf)
    pos = _align(pos, 4)
    (count,) = _U32.unpack_from(buf, pos)
    if count == 0:
        return stamp, frame, np.empty(0), np.empty(0)
    pos = _align(pos + 4, 8)
    if pos + count * 56 > len(buf):
        raise CdrError("message is truncated")
    poses = np.frombuffer(buf, dtype="<f8", count=count * 7, offset=pos).reshape(count, 7)
    return stamp, frame, poses[:, 0].copy(), poses[:, 1].copy()


def _checked(decode: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """`decode` raising CdrError (not struct.error) on a short buffer."""

    def run(buf: bytes | memoryview) -> Any:
        try:
            return decode(buf)
        except struct.error:
            raise CdrError("message is truncated") from None

    run.__doc__ = decode.__doc__
    return run


# The hot loop calls the bare decoders and catches struct.error itself (one call less).
_BARE_CDR: dict[str, Callable[[Any], tuple[float, str, Any, Any]]] = {
    PEOPLE: cdr_people,
    MEASUREMENTS: cdr_measurements,
    POSE_ARRAY: cdr_pose_array,
}
cdr_people = _checked(cdr_people)
cdr_measurements = _checked(cdr_measurements)
cdr_pose_array = _checked(cdr_pose_array)
FAST_CDR: dict[str, Callable[[Any], tuple[float, str, Any, Any]]] = {
    PEOPLE: cdr_people,
    MEASUREMENTS: cdr_measurements,
    POSE_ARRAY: cdr_pose_array,
}


def reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# -- command-line flags shared by every command that reads detection files ----------------


def add_bag_arguments(parser: Any) -> None:
    """The bag flags (``--topic``, ``--msg-def``, ``--time``, ``--frame``, ``--tf``)."""
    group = parser.add_argument_group("ROS bags (rosbag2 directory, .db3, .mcap, ROS 1 .bag)")
    group.add_argument("--topic", help="topic of the detections (default: the only supported one)")
    group.add_argument(
        "--msg-def",
        action="append",
        default=[],
        metavar="TYPE=FILE",
        help="a .msg definition for a type the bag does not carry (repeatable)",
    )
    add_positions_argument(group)
    group.add_argument(
        "--time",
        choices=("header", "receive"),
        default="header",
        help="detection time: the header stamp or the bag's receive time (default: header)",
    )
    group.add_argument(
        "--frame", default="map", help="the map frame detections must be in (default: map)"
    )
    group.add_argument(
        "--tf",
        nargs=3,
        type=float,
        metavar=("X", "Y", "YAW"),
        help="static transform from the detections' frame to the map frame "
        "(default: from the bag's /tf_static)",
    )


def add_positions_argument(parser: Any) -> None:
    parser.add_argument(
        "--positions",
        metavar="PATH",
        help="field path to the people's positions in a message of any type the bag or "
        "--msg-def defines, e.g. people[].pose.position (default: the five known types)",
    )


def options_from_args(args: Any) -> BagOptions:
    """BagOptions from the flags of `add_bag_arguments`."""
    return BagOptions(
        topic=args.topic,
        msg_defs=tuple(args.msg_def),
        time=args.time,
        frame=args.frame,
        transform=tuple(args.tf) if args.tf else None,
        positions=args.positions,
    )
