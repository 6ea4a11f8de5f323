"""``skytow bag RUN_DIR --out DIR``: a recorded run as a rosbag2 (MCAP storage), the ROS 2
bridge's topics (docs/ros2.md#a-recorded-run-as-a-rosbag2).

From ``bus.mcap`` (:mod:`results.busrecord`): each part's messages as sent, one copy each
(a duplicate's second copy is the same message), converted as the bridge converts them
(:mod:`transport.ros2_wire`). The bag's topics are the bridge's, below ``/<scenario>/<strategy>``
when the recording has more than one part (so the parts' sim times, which each start at 0, do
not interleave on one topic). The receive timestamp of each message is its sim-time instant.
rosbags writes it (version 8, ros2msg schemas, readable by its AnyReader, ``ros2 bag play``
and Foxglove); it is a folder of its own, not the raw recording: rosbags' reader refuses an
MCAP file that mixes ROS and JSON-schema channels.
"""

from __future__ import annotations

import base64
import shutil
import sys
from pathlib import Path

import msgspec

from skytow.transport import ros2_wire as wire
from skytow.results.busrecord import GRANT_TOPIC, MCAP_NAME, BusRecordError, ns, read_parts


def _messages(part: dict):
    """``(topic, msgtype, t_s, message)`` of one part, in send order."""
    seen = set()
    sent = [event for stream, events in part["events"].items() if stream != GRANT_TOPIC
            for event in events if event["event"] == "sent"]
    for event in sorted(sent, key=lambda event: event["_sequence"]):
        stream = event["stream"]
        if (stream, event["sender"], event["seq"]) in seen:
            continue
        seen.add((stream, event["sender"], event["seq"]))
        body = msgspec.msgpack.decode(base64.b64decode(event["raw"]))
        t_s = float(event["t_s"])
        if stream == "measurement":
            yield "/skytow/load/pose", wire.POSE, float(body["t_sample_s"]), wire.load_pose(body["t_sample_s"], body["q"])
        elif stream == "truth":
            p = body["p"]
            for i in (1, 2, 3):
                yield f"/skytow/robot_{i}/pose", wire.POSE, t_s, wire.pose_stamped(t_s, p[3 * (i - 1):3 * i])
            yield "/clock", wire.CLOCK, t_s, wire.clock(t_s)
        elif stream.startswith("command/robot/"):
            yield f"/skytow/robot_{body['robot']}/cmd_vel", wire.TWIST, t_s, wire.twist_stamped(t_s, body["u"])


def write_bag(run_dir: Path, out: Path) -> dict[str, int]:
    """The rosbag2 of ``run_dir``'s bus recording at ``out`` (replaced if it is a bag);
    returns the messages per topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    run_dir, out = Path(run_dir), Path(out)
    parts = read_parts(run_dir / MCAP_NAME if run_dir.is_dir() else run_dir)
    if out.exists():
        if not (out / "metadata.yaml").is_file():
            raise BusRecordError(f"--out {out}: exists and is not a rosbag2 folder; pick a new folder")
        shutil.rmtree(out)
    store = wire.typestore()
    counts: dict[str, int] = {}
    prefixed = len(parts) > 1
    with Writer(out, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for part in parts.values():
            header = part["header"]
            prefix = f"/{header['scenario']}/{header['strategy']}" if prefixed else ""
            for topic, msgtype, t_s, message in _messages(part):
                name = prefix + topic
                if name not in connections:
                    connections[name] = writer.add_connection(name, msgtype, typestore=store)
                writer.write(connections[name], ns(t_s), wire.cdr(message, msgtype))
                counts[name] = counts.get(name, 0) + 1
    return counts


def bag_command(run_dir: str, out: str) -> int:
    try:
        counts = write_bag(Path(run_dir), Path(out))
    except BusRecordError as error:
        print(f"skytow bag: {error}", file=sys.stderr)
        return 2
    for topic, count in sorted(counts.items()):
        print(f"{topic}: {count}")
    print(f"wrote {out} (rosbag2, MCAP storage: {sum(counts.values())} messages on {len(counts)} topics)")
    return 0
