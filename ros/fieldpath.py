"""Field paths to the people positions of any ROS message type (``people[].pose.position``).

A path names fields from the message down to a point with ``x`` and ``y``
(``geometry_msgs/msg/Point`` or anything shaped like it); a name followed by
``[]`` walks every element of that sequence (or fixed array), so a message
gives one row per element. ``people[].pose.position`` reads a
``myrobot_msgs/msg/PersonArray`` whose ``people`` are poses; ``point`` reads a
``PointStamped``. The message's own ``header`` gives the stamp and the frame.

`check` walks the type's definition (rosbags' ``fielddefs``: what the bag
or ``--msg-def`` gave) before any message is read, so a wrong path is one
line naming the field that is missing; `extract` then reads decoded
messages. Imports nothing of whyte (a codec, like `bags` and `rmw`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["FieldPath", "FieldPathError"]

_SEGMENT = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?P<each>\[\])?$")
NAME, ARRAY, SEQUENCE = 2, 3, 4  # rosbags' Nodetype values (BASE = 1)


class FieldPathError(ValueError):
    """A field path is malformed or does not fit the message type."""


@dataclass(frozen=True)
class FieldPath:
    """The fields from a message to its people's positions; `each[i]`: field i is walked."""

    text: str
    names: tuple[str, ...]
    each: tuple[bool, ...]

    @classmethod
    def parse(cls, text: str) -> FieldPath:
        names, each = [], []
        for segment in str(text).strip().split("."):
            match = _SEGMENT.match(segment)
            if match is None:
                raise FieldPathError(
                    f"--positions {text!r}: {segment!r} is not a field name "
                    "(expected e.g. people[].pose.position)"
                )
            names.append(match["name"])
            each.append(bool(match["each"]))
        if sum(each) > 1:
            raise FieldPathError(f"--positions {text!r}: at most one [] (one row per element)")
        return cls(str(text).strip(), tuple(names), tuple(each))

    def check(self, msgtype: str, fielddefs: Mapping[str, Any]) -> None:
        """Raise FieldPathError unless the path leads from `msgtype` (which has a header) to a
        message with numeric ``x`` and ``y``."""
        fields = _fields(msgtype, fielddefs, self.text)
        if "header" not in fields:
            raise FieldPathError(
                f"--positions {self.text}: {msgtype} has no header (its stamp and frame)"
            )
        current = msgtype
        for name, each in zip(self.names, self.each, strict=True):
            fields = _fields(current, fielddefs, self.text)
            if name not in fields:
                raise FieldPathError(
                    f"--positions {self.text}: {current} has no field {name!r} "
                    f"(fields: {', '.join(fields)})"
                )
            current = _field_type(fields[name], each, name, self.text)
        point = _fields(current, fielddefs, self.text)
        if not {"x", "y"} <= set(point):
            raise FieldPathError(f"--positions {self.text}: {current} has no x and y")

    def extract(self, msg: Any) -> tuple[float, str, list[float], list[float]]:
        """(stamp, frame, xs, ys) of one decoded message (rosbags' dataclasses)."""
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        points = [msg]
        for name, each in zip(self.names, self.each, strict=True):
            points = [getattr(p, name) for p in points]
            if each:
                points = [item for p in points for item in p]
        xs, ys = [float(p.x) for p in points], [float(p.y) for p in points]
        return stamp, msg.header.frame_id, xs, ys


def _fields(msgtype: str, fielddefs: Mapping[str, Any], text: str) -> dict[str, Any]:
    try:
        return dict(fielddefs[msgtype][1])
    except KeyError:
        raise FieldPathError(
            f"--positions {text}: no definition of {msgtype} (give it with --msg-def)"
        ) from None


def _field_type(field: Any, each: bool, where: str, text: str) -> str:
    """The message type a path step leads to; FieldPathError for a base type or a wrong []."""
    kind, detail = field
    if int(kind) in (ARRAY, SEQUENCE):
        if not each:
            raise FieldPathError(f"--positions {text}: {where} is a sequence: write {where}[]")
        (kind, detail), _length = detail
    elif each:
        raise FieldPathError(f"--positions {text}: {where} is not a sequence: drop its []")
    if int(kind) != NAME:
        raise FieldPathError(f"--positions {text}: {where} is not a message (give its parent)")
    return str(detail)
