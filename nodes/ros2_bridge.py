"""The ROS 2 bridge: a run's streams as ROS 2 topics over rmw_zenoh (docs/ros2.md).

``python -m skytow.nodes.ros2_bridge --connect ENDPOINT [--ros2-router tcp/127.0.0.1:7447]
[--ros-domain-id N] [--run-id PATTERN]`` (``skytow run --ros2`` starts it). Two Zenoh
sessions, never one:

- to the run's bus (a peer connecting to the orchestrator's listener, ``--connect``): it
  subscribes to ``measurement``, ``truth`` and ``command/robot/*`` of the runs matching
  ``--run-id`` (``*``: every part) and puts only ``reference``. With
  ``$SKYTOW_ZENOH_USER``/``$SKYTOW_ZENOH_PASSWORD`` it joins a secure run as its own user,
  whose access rules allow it to receive those streams and to put that one.
- to the ROS 2 router (``--ros2-router``, rmw_zenohd's default ``tcp/127.0.0.1:7447``): the
  node ``skytow_bridge`` and one publisher per topic, each with its liveliness token, and the
  subscription to ``/skytow/goal``, with rmw_zenoh's keys and attachment
  (:mod:`transport.ros2_wire`):

  ======================================  ============================  ===================================
  topic                                   type                          from
  ======================================  ============================  ===================================
  ``/skytow/load/pose``                   geometry_msgs/PoseStamped     each measurement (``q``'s load pose,
                                                                        the quaternion of phi, theta, psi),
                                                                        stamped at its sample instant
  ``/skytow/robot_<i>/cmd_vel``           geometry_msgs/TwistStamped    each robot command (``u``)
  ``/skytow/robot_<i>/pose``              geometry_msgs/PoseStamped     each truth (robot ``i``'s position)
  ``/clock``                              rosgraph_msgs/Clock           each truth's instant (sim time)
  ======================================  ============================  ===================================

  A copy of a message seen twice (the link's duplicates) is published once.

``/skytow/goal`` (PoseStamped): each goal is decoded, counted and logged, and put on the run's
``reference`` stream (the latest part the bridge has heard), the one stream it may put: the
agents and the planner take its load pose as ``q^r``'s (the cable angles stay,
:mod:`agents.goal`). Nodes apply it on arrival in wall time; in sim time nothing outside the
schedule is granted, so a goal is logged and not applied. A goal that does not decode, or
whose pose the wire refuses, is counted as rejected and logged, and the bridge carries on.

SIGTERM and SIGINT stop it cleanly (both sessions closed, its tokens gone); it prints its
counts as one JSON line on exit.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import sys
import time
from collections import Counter

import zenoh

from skytow.transport import ros2_wire as wire
from skytow.transport.access import credentials_from_env
from skytow.transport.codec import CodecError, decode, encode_outgoing
from skytow.transport.receipt import SequenceFilter
import skytow.plant  # noqa: F401  (its system registry installs the default wire layout: transport names no system)
from skytow.transport.graph import ROBOTS, ROS2_BRIDGE
from skytow.transport.session import KEY_ROOT, ZenohEndpoints, init_quiet_logging, make_config

POLL_S = 0.1
# Goals listed one by one in the exit line (the count is always exact).
MAX_GOALS_KEPT = 100


class _Stop(Exception):
    pass


def _stop(_signum, _frame):
    raise _Stop()


class Publisher:
    """One rmw_zenoh publisher: its key, token, GID and sequence numbers."""

    def __init__(self, session: zenoh.Session, domain: int, zid: str, nid: int, eid: int, topic: wire.Topic):
        self.topic = topic
        self.key = wire.data_key(domain, topic.name, topic.msgtype)
        self.token_key = wire.endpoint_token(domain, zid, nid, eid, "MP", topic.name, topic.msgtype)
        self.gid = wire.gid(self.token_key)
        self.publisher = session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                   reliability=zenoh.Reliability.RELIABLE)
        self.token = session.liveliness().declare_token(self.token_key)
        self.sequence = 0

    def put(self, message) -> None:
        self.sequence += 1  # rmw_zenoh numbers from 1
        self.publisher.put(wire.cdr(message, self.topic.msgtype),
                           attachment=wire.attachment(self.sequence, time.time_ns(), self.gid))

    def close(self) -> None:
        self.token.undeclare()
        self.publisher.undeclare()


class Bridge:
    """What the bridge does with each sample (module docstring); no thread of its own."""

    def __init__(self, ros: zenoh.Session, *, domain: int, bus: zenoh.Session | None = None):
        self.domain = domain
        self.bus = bus
        self.part: str | None = None  # the latest part heard, where a goal goes
        self.now_s = 0.0  # the run's time of the latest message heard
        self.reference_seq = 0
        zid = str(ros.zid())
        self.node_key = wire.node_token(domain, zid, 0)
        self.node_token = ros.liveliness().declare_token(self.node_key)
        self.publishers = {topic.name: Publisher(ros, domain, zid, 0, eid, topic)
                           for eid, topic in enumerate(wire.topics(ROBOTS), start=1)}
        goal_eid = len(self.publishers) + 1
        self.goal_token_key = wire.endpoint_token(domain, zid, 0, goal_eid, "MS", wire.GOAL.name, wire.GOAL.msgtype)
        self.goal_token = ros.liveliness().declare_token(self.goal_token_key)
        self.sequence = SequenceFilter()
        self.counts: Counter[str] = Counter()
        self.goals: list[list[float]] = []

    @staticmethod
    def goal_key(domain: int) -> str:
        # Any type hash: a goal from a ROS of another type description still names its type.
        return f"{domain}/{wire.GOAL.name.strip('/')}/{wire.dds_type_name(wire.GOAL.msgtype)}/*"

    def on_run_sample(self, key: str, data: bytes) -> None:
        parts = key.split("/", 2)
        stream = parts[2] if len(parts) == 3 else ""
        if len(parts) == 3 and parts[1] != self.part:
            self.part, self.now_s = parts[1], 0.0
        try:
            message = decode(data)
            self.sequence.check(message, key)  # per part: a new part numbers from 0 again
        except CodecError as error:
            self.counts[f"skipped_{error.reason}"] += 1
            return
        body = message.body
        self.now_s = max(self.now_s, message.t_s)
        if stream == "measurement":
            self.publishers["/skytow/load/pose"].put(wire.load_pose(body["t_sample_s"], body["q"]))
            self.counts["load_pose"] += 1
        elif stream == "truth":
            positions = body["p"]
            for i in ROBOTS:
                self.publishers[f"/skytow/robot_{i}/pose"].put(
                    wire.pose_stamped(message.t_s, positions[3 * (i - 1):3 * i]))
            self.publishers["/clock"].put(wire.clock(message.t_s))
            self.counts["robot_pose"] += len(ROBOTS)
            self.counts["clock"] += 1
        elif stream.startswith("command/robot/"):
            robot = int(body["robot"])
            self.publishers[f"/skytow/robot_{robot}/cmd_vel"].put(wire.twist_stamped(message.t_s, body["u"]))
            self.counts["cmd_vel"] += 1

    def on_goal(self, data: bytes) -> None:
        try:
            load = wire.goal_load(wire.from_cdr(data, wire.GOAL.msgtype))
        except wire.Ros2WireError as error:
            self.counts["goals_rejected"] += 1
            print(f"ros2 bridge: refused a goal on {wire.GOAL.name}: {error}", file=sys.stderr, flush=True)
            return
        where = self._put_reference(load)
        if where is None:
            return
        self.counts["goals"] += 1
        if len(self.goals) < MAX_GOALS_KEPT:
            self.goals.append(load.tolist())
        print(f"ros2 bridge: goal {self.counts['goals']} on {wire.GOAL.name}: load pose "
              f"x, y, z = {load[0]:.4f}, {load[1]:.4f}, {load[2]:.4f} m, phi, theta, psi = "
              f"{load[3]:.4f}, {load[4]:.4f}, {load[5]:.4f} rad, {where}", file=sys.stderr, flush=True)

    def _put_reference(self, load) -> str | None:
        """The goal on the run's ``reference`` stream; where it went, or None if refused."""
        if self.bus is None or self.part is None:
            return "not put: no run heard yet"
        try:
            data = encode_outgoing("reference", sender=ROS2_BRIDGE, seq=self.reference_seq, t_s=self.now_s,
                                   deliver_s=self.now_s, body={"load": load.tolist()})
        except CodecError as error:
            self.counts["goals_rejected"] += 1
            print(f"ros2 bridge: refused a goal on {wire.GOAL.name}: {error}", file=sys.stderr, flush=True)
            return None
        self.reference_seq += 1
        key = f"{KEY_ROOT}/{self.part}/reference"
        self.bus.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        return f"put on {key} at t = {self.now_s:.4f} s"

    def close(self) -> None:
        for publisher in self.publishers.values():
            publisher.close()
        self.goal_token.undeclare()
        self.node_token.undeclare()


def domain_id(value: int | None) -> int:
    text = str(value) if value is not None else os.environ.get(wire.DOMAIN_ENV, "0")
    if not text.strip().isdigit() or not 0 <= int(text) <= 232:
        raise SystemExit(f"ros2 bridge: --ros-domain-id / ${wire.DOMAIN_ENV}: expected an integer in 0..232, "
                         f"got {text!r}")
    return int(text)


def _patient_client(endpoint: str, user: str | None, password: str | None) -> zenoh.Config:
    """A client of the run's listener that opens before the listener exists (the first part's
    orchestrator opens it a moment later) and reconnects when it comes back (the next part)."""
    # A client refuses to open without its router; a peer keeps trying (and the orchestrator's
    # peer routes its clients' data, the nodes', to it).
    config = ZenohEndpoints(mode="peer", connect=(endpoint,), user=user, password=password).as_json()
    config["connect"].update({"retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}})
    return zenoh.Config.from_json5(json.dumps(config))


def run(connect: str, router: str, domain: int, run_pattern: str = "*") -> int:
    init_quiet_logging()
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    user, password = credentials_from_env()
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    streams = ("measurement", "truth", "command/robot/*")
    bridge = None
    try:
        with zenoh.open(make_config("client", connect=[router])) as ros, \
                zenoh.open(_patient_client(connect, user, password)) as bus:
            bridge = Bridge(ros, domain=domain, bus=bus)
            subscribers = [bus.declare_subscriber(f"{KEY_ROOT}/{run_pattern}/{stream}",
                                                  lambda s: inbox.put(("run", str(s.key_expr), s.payload.to_bytes())))
                           for stream in streams]
            # Last: the orchestrator starts a part's clock once this one matches (orchestrator.ros2).
            subscribers.append(bus.declare_subscriber(f"{KEY_ROOT}/{run_pattern}/ros2-bridge/ready", lambda s: None))
            subscribers.append(ros.declare_subscriber(Bridge.goal_key(domain),
                                                      lambda s: inbox.put(("goal", "", s.payload.to_bytes()))))
            print(f"ros2 bridge: node {wire.NODE_NAME} on {router} (domain {domain}), reading {connect}",
                  file=sys.stderr, flush=True)
            try:
                while True:
                    try:
                        source, key, data = inbox.get(timeout=POLL_S)
                    except queue.Empty:
                        continue
                    if source == "run":
                        bridge.on_run_sample(key, data)
                    else:
                        bridge.on_goal(data)
            finally:
                for subscriber in subscribers:
                    subscriber.undeclare()
                bridge.close()
    except _Stop:
        pass
    print(json.dumps({"ros2_bridge": dict(sorted(bridge.counts.items())) if bridge else {},
                      "goals": bridge.goals if bridge else []}), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m skytow.nodes.ros2_bridge", description=__doc__.split("\n")[0])
    parser.add_argument("--connect", required=True, help="the run's Zenoh endpoint (the orchestrator's listener)")
    parser.add_argument("--ros2-router", default=wire.DEFAULT_ROUTER,
                        help=f"the ROS 2 Zenoh router (default {wire.DEFAULT_ROUTER}, rmw_zenohd's)")
    parser.add_argument("--ros-domain-id", type=int, help=f"ROS domain id (default ${wire.DOMAIN_ENV} or 0)")
    parser.add_argument("--run-id", default="*", help="the runs (parts) to bridge, a key chunk (default *: all)")
    args = parser.parse_args(argv)
    return run(args.connect, args.ros2_router, domain_id(args.ros_domain_id), args.run_id)


if __name__ == "__main__":
    sys.exit(main())
