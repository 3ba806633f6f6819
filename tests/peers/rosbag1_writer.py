"""Writes a ROS 1 bag with Debian's rosbag and genpy: a writer that is not whyte's nor rosbags'.

Run by the system Python (where `apt-get install python3-rosbag python3-geometry-msgs` puts
them), fed a JSON document on stdin: {"out": PATH, "type": "people" | "poses",
"messages": [[t, [[x, y], ...]], ...]}.
"""

import json
import sys

import genpy
import rosbag
from genpy.dynamic import generate_dynamic
from geometry_msgs.msg import Pose, PoseArray

SEP = "=" * 80 + "\n"
# people_msgs is not packaged by Debian: its classes are generated from the message text.
PEOPLE_TEXT = (
    "Header header\npeople_msgs/Person[] people\n"
    f"{SEP}MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n"
    f"{SEP}MSG: people_msgs/Person\nstring name\ngeometry_msgs/Point position\n"
    "geometry_msgs/Point velocity\nfloat64 reliability\nstring[] tagnames\nstring[] tags\n"
    f"{SEP}MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
)


def people_message(types, stamp, xy):
    msg = types["people_msgs/People"]()
    msg.header.stamp, msg.header.frame_id = stamp, "map"
    for x, y in xy:
        person = types["people_msgs/Person"]()
        person.position.x, person.position.y = x, y
        msg.people.append(person)
    return msg


def pose_array_message(stamp, xy):
    msg = PoseArray()
    msg.header.stamp, msg.header.frame_id = stamp, "map"
    for x, y in xy:
        pose = Pose()
        pose.position.x, pose.position.y = x, y
        pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def main():
    spec = json.load(sys.stdin)
    types = generate_dynamic("people_msgs/People", PEOPLE_TEXT)
    with rosbag.Bag(spec["out"], "w") as bag:
        for t, xy in spec["messages"]:
            stamp = genpy.Time.from_sec(t)
            received = stamp + genpy.Duration.from_sec(0.01)
            if spec["type"] == "people":
                bag.write("/people", people_message(types, stamp, xy), received)
            else:
                bag.write("/poses", pose_array_message(stamp, xy), received)


if __name__ == "__main__":
    main()
