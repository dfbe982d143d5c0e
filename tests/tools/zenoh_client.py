#!/usr/bin/env python3
"""A robot's own software, written against Eclipse zenoh's Python API (`eclipse-zenoh`), not
ours: it feeds a camera daemon images and reads back who the daemon saw.

`zenoh_client.py ENDPOINT ROBOT IMAGE_KEY IMAGE_FILE COUNT` connects to the daemon at ENDPOINT
(a peer dialling it, loopback only, no scouting), subscribes to `swarm/ROBOT/people/json`,
publishes the CDR image in IMAGE_FILE on IMAGE_KEY COUNT times (each once the previous frame's
people have come back), then asks `swarm/ROBOT/identity/<swarm id>?format=json` for the last
frame's first accepted person and for an identity never seen. Prints one JSON object: the
frames as received, the sighting, and how many replies the unseen identity got. Every wait is
bounded; a missing answer exits 1 with what was missing."""

import json
import sys
import time

import zenoh

WAIT_SECS = 20.0


def fail(why: str) -> None:
    print(why, file=sys.stderr)
    sys.exit(1)


def open_session(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(conf)


def next_sample(sub: zenoh.Subscriber, what: str) -> zenoh.Sample:
    deadline = time.monotonic() + WAIT_SECS
    while time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is not None:
            return sample
        time.sleep(0.01)
    fail(f"no {what} within {WAIT_SECS} s")


def replies(session: zenoh.Session, selector: str) -> list:
    out = []
    for reply in session.get(selector, timeout=5.0):
        if reply.ok is not None:
            out.append({"ok": json.loads(reply.ok.payload.to_string())})
        else:
            out.append({"err": reply.err.payload.to_string()})
    return out


def main() -> None:
    endpoint, robot, image_key, image_file, count = sys.argv[1:6]
    image = open(image_file, "rb").read()
    session = open_session(endpoint)
    people = session.declare_subscriber(f"swarm/{robot}/people/json")
    publisher = session.declare_publisher(image_key, congestion_control=zenoh.CongestionControl.BLOCK)
    deadline = time.monotonic() + WAIT_SECS
    while not publisher.matching_status.matching:
        if time.monotonic() > deadline:
            fail("the daemon's image subscriber never matched")
        time.sleep(0.02)
    frames = []
    for _ in range(int(count)):
        publisher.put(image)
        frames.append(json.loads(next_sample(people, "people frame").payload.to_string()))
    accepted = [
        p["decision"]["Accepted"]["swarm_id"]
        for p in frames[-1]["people"]
        if isinstance(p["decision"], dict) and "Accepted" in p["decision"]
    ]
    if not accepted:
        fail(f"no accepted person in the last frame: {frames[-1]}")
    sid = accepted[0]
    name = f"r{sid['origin']}c{sid['counter']}"
    seen = replies(session, f"swarm/{robot}/identity/{name}?format=json")
    unseen = replies(session, f"swarm/{robot}/identity/r{int(robot) + 4}c99?format=json")
    session.close()
    print(json.dumps({"frames": frames, "identity": name, "sighting": seen, "unseen_replies": len(unseen)}))


if __name__ == "__main__":
    main()
