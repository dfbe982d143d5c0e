#!/usr/bin/env python3
"""Decode vision_msgs/msg/Detection2DArray CDR payloads with rosbags (an independent CDR
implementation), the vision_msgs 4 definitions registered from their .msg text in
tests/ros2/vision_msgs/. `ros2_decode.py MSG_DIR FILE...` prints one JSON object: the type hash
rosbags computes, and each message field by field."""

import json
import sys
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore


def main() -> None:
    msg_dir, files = Path(sys.argv[1]), sys.argv[2:]
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for p in sorted(msg_dir.glob("*.msg")):
        types.update(get_types_from_msg(p.read_text(), f"vision_msgs/msg/{p.stem}"))
    store.register(types)
    name = "vision_msgs/msg/Detection2DArray"
    out = {"hash": store.hash_rihs01(name), "messages": []}
    for f in files:
        m = store.deserialize_cdr(Path(f).read_bytes(), name)
        out["messages"].append({
            "sec": m.header.stamp.sec,
            "nanosec": m.header.stamp.nanosec,
            "frame_id": m.header.frame_id,
            "detections": [{
                "frame_id": d.header.frame_id,
                "id": d.id,
                "results": [{"class_id": r.hypothesis.class_id, "score": r.hypothesis.score,
                             "orientation_w": r.pose.pose.orientation.w} for r in d.results],
                "center": [d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.center.theta],
                "size": [d.bbox.size_x, d.bbox.size_y],
            } for d in m.detections],
        })
    print(json.dumps(out))


if __name__ == "__main__":
    main()
