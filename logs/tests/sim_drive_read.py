"""Reads a `freespace sim-drive` MCAP with the independent `rosbags` reader (logs/tests/sim_drive.rs).

    python3 sim_drive_read.py DRIVE.mcap OUT.json

Every channel's ros2msg schema is parsed by rosbags and every message deserialised with it; the
summary holds, per topic, the type, count, header stamps (ns), log times, frame ids, and a few
fields (image sizes and encodings, CameraInfo K, LaserScan geometry, odometry twist).
"""
import json
import sys
from pathlib import Path

from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore, get_types_from_msg


def main(path, out):
    ts = get_typestore(Stores.EMPTY)
    res = {"topics": {}}
    with Reader(Path(path)) as r:
        for c in r.connections:
            ts.register(get_types_from_msg(c.msgdef.data, c.msgtype))
            res["topics"][c.topic] = {"type": c.msgtype, "count": 0, "stamps": [], "log_times": [], "frame_ids": []}
        for conn, t, raw in r.messages():
            m = ts.deserialize_cdr(bytes(raw), conn.msgtype)
            d = res["topics"][conn.topic]
            d["count"] += 1
            d["stamps"].append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
            d["log_times"].append(t)
            if m.header.frame_id not in d["frame_ids"]:
                d["frame_ids"].append(m.header.frame_id)
            if conn.msgtype == "sensor_msgs/msg/Image" and "image" not in d:
                d["image"] = [m.width, m.height, m.encoding, m.step, len(m.data)]
            elif conn.msgtype == "sensor_msgs/msg/CameraInfo" and "k" not in d:
                d["k"] = [float(v) for v in m.k]
                d["size"] = [m.width, m.height]
            elif conn.msgtype == "sensor_msgs/msg/LaserScan" and "scan" not in d:
                d["scan"] = [float(m.angle_min), float(m.angle_max), float(m.angle_increment),
                             float(m.range_min), float(m.range_max), len(m.ranges)]
            elif conn.msgtype == "nav_msgs/msg/Odometry":
                d.setdefault("child_frame_ids", [])
                if m.child_frame_id not in d["child_frame_ids"]:
                    d["child_frame_ids"].append(m.child_frame_id)
                d.setdefault("v", []).append(float(m.twist.twist.linear.x))
                d.setdefault("x", []).append(float(m.pose.pose.position.x))
    Path(out).write_text(json.dumps(res))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
