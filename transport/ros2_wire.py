"""rmw_zenoh's wire, written from Python: the keys, liveliness tokens, attachment and CDR
payloads a ROS 2 node on ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` puts and expects
(docs/ros2.md#the-wire). No ROS install: the message types, their RIHS01 hashes and CDR
come from rosbags' type store.

- data key ``<domain>/<topic without leading or trailing '/'>/<pkg>::msg::dds_::<Name>_/RIHS01_<hex>``;
- node token ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>`` and
  endpoint token ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/MP|MS/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>``,
  names mangled ``/`` -> ``%`` (so rcl's namespace ``/`` is ``%``);
- QoS ``rel:dur:hist,depth:dl_s,dl_ns:life_s,life_ns:liv,lease_s,lease_ns``, each field left
  empty where it equals rmw's default profile (reliable, volatile, keep last 10);
- attachment: int64 sequence number, int64 source timestamp (ns since the epoch), the length
  byte 16 and the 16-byte GID, little endian: 33 bytes (``zenoh.ext.z_serialize`` of
  ``(Int64, Int64, bytes)``);
- GID: XXH3-128 of the entity's liveliness key, its low 64 bits first (as rmw_zenoh copies them).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

ADMIN_SPACE = "@ros2_lv"
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
DOMAIN_ENV = "ROS_DOMAIN_ID"
NODE_NAME = "skytow_bridge"
NAMESPACE = "/"
ENCLAVE = "/"
FRAME_ID = "world"
POSE = "geometry_msgs/msg/PoseStamped"
TWIST = "geometry_msgs/msg/TwistStamped"
CLOCK = "rosgraph_msgs/msg/Clock"
RMW_DEFAULT_DEPTH = 10


def qos_key(depth: int = RMW_DEFAULT_DEPTH) -> str:
    """The QoS chunk of a token for a reliable, volatile, keep-last ``depth`` endpoint with no
    deadline, lifespan or liveliness lease: only what differs from rmw's default is written."""
    return f"::,{'' if depth == RMW_DEFAULT_DEPTH else depth}:,:,:,,"


# rmw's default profile (depth 10): every field at its default, so all empty.
DEFAULT_QOS = qos_key()
_ATTACHMENT = struct.Struct("<qqB16s")
ATTACHMENT_BYTES = _ATTACHMENT.size  # 33
CDR_HEADER = b"\x00\x01\x00\x00"


class Ros2WireError(ValueError):
    """A ROS 2 name or message skytow cannot map; the message names it."""


@lru_cache(maxsize=1)
def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def type_hash(msgtype: str) -> str:
    """``RIHS01_<64 hex>`` of a message type, from rosbags."""
    return typestore().hash_rihs01(msgtype)


def dds_type_name(msgtype: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` -> ``geometry_msgs::msg::dds_::PoseStamped_``."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise Ros2WireError(f"message type: expected 'pkg/msg/Name', got {msgtype!r}")
    return f"{parts[0]}::msg::dds_::{parts[2]}_"


def mangle(name: str) -> str:
    return name.replace("/", "%")


def data_key(domain: int, topic: str, msgtype: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash(msgtype)}"


def node_token(domain: int, zid: str, nid: int, *, node: str = NODE_NAME, namespace: str = NAMESPACE,
               enclave: str = ENCLAVE) -> str:
    return f"{ADMIN_SPACE}/{domain}/{zid}/{nid}/{nid}/NN/{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}"


def endpoint_token(domain: int, zid: str, nid: int, eid: int, entity: str, topic: str, msgtype: str, *,
                   node: str = NODE_NAME, namespace: str = NAMESPACE, enclave: str = ENCLAVE,
                   qos: str = DEFAULT_QOS) -> str:
    if entity not in ("MP", "MS"):
        raise Ros2WireError(f"entity: expected MP (publisher) or MS (subscription), got {entity!r}")
    return (f"{ADMIN_SPACE}/{domain}/{zid}/{nid}/{eid}/{entity}/{mangle(enclave)}/{mangle(namespace)}/"
            f"{mangle(node)}/{mangle(topic)}/{dds_type_name(msgtype)}/{type_hash(msgtype)}/{qos}")


def gid(liveliness_key: str) -> bytes:
    import xxhash

    value = xxhash.xxh3_128_intdigest(liveliness_key.encode())
    return (value & (2**64 - 1)).to_bytes(8, "little") + (value >> 64).to_bytes(8, "little")


def attachment(sequence: int, source_timestamp_ns: int, source_gid: bytes) -> bytes:
    if len(source_gid) != 16:
        raise Ros2WireError(f"gid: expected 16 bytes, got {len(source_gid)}")
    return _ATTACHMENT.pack(sequence, source_timestamp_ns, 16, source_gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    if len(data) != ATTACHMENT_BYTES or data[16] != 16:
        raise Ros2WireError(f"attachment: expected {ATTACHMENT_BYTES} bytes (seq, timestamp, 16, gid), got {len(data)}")
    sequence, stamp, _, source_gid = _ATTACHMENT.unpack(data)
    return sequence, stamp, source_gid


# --------------------------------------------------------------------------- messages


def quaternion(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of ``R = Rz(psi) Ry(theta) Rx(phi)`` (docs/MODEL.md), unit, w >= 0."""
    cf, sf = math.cos(phi / 2), math.sin(phi / 2)
    ct, st = math.cos(theta / 2), math.sin(theta / 2)
    cp, sp = math.cos(psi / 2), math.sin(psi / 2)
    w = cf * ct * cp + sf * st * sp
    x = sf * ct * cp - cf * st * sp
    y = cf * st * cp + sf * ct * sp
    z = cf * ct * sp - sf * st * cp
    sign = -1.0 if w < 0 else 1.0
    return (sign * x, sign * y, sign * z, sign * w)


def euler(x: float, y: float, z: float, w: float) -> tuple[float, float, float]:
    """``(phi, theta, psi)`` of a quaternion (normalised first), the inverse of :func:`quaternion`."""
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or norm < 1e-9:
        raise Ros2WireError(f"orientation: expected a non-zero quaternion, got {(x, y, z, w)}")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    phi = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    theta = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    psi = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return phi, theta, psi


def _stamp(t_s: float):
    Time = typestore().types["builtin_interfaces/msg/Time"]
    sec = int(math.floor(t_s))
    nanosec = int(round((t_s - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return Time(sec=sec, nanosec=nanosec)


def _header(t_s: float):
    return typestore().types["std_msgs/msg/Header"](stamp=_stamp(t_s), frame_id=FRAME_ID)


def pose_stamped(t_s: float, position, orientation=(0.0, 0.0, 0.0, 1.0)):
    types = typestore().types
    return types[POSE](header=_header(t_s), pose=types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=float(position[0]), y=float(position[1]), z=float(position[2])),
        orientation=types["geometry_msgs/msg/Quaternion"](x=orientation[0], y=orientation[1], z=orientation[2],
                                                          w=orientation[3])))


def load_pose(t_s: float, q) -> object:
    """The platform's pose in ``q`` (9 numbers, docs/MODEL.md) as a PoseStamped at ``t_s``."""
    q = [float(v) for v in q]
    return pose_stamped(t_s, q[3:6], quaternion(*q[6:9]))


def twist_stamped(t_s: float, velocity):
    types = typestore().types
    vector = types["geometry_msgs/msg/Vector3"]
    return types[TWIST](header=_header(t_s), twist=types["geometry_msgs/msg/Twist"](
        linear=vector(x=float(velocity[0]), y=float(velocity[1]), z=float(velocity[2])), angular=vector(x=0.0, y=0.0, z=0.0)))


def clock(t_s: float):
    return typestore().types[CLOCK](clock=_stamp(t_s))


def cdr(message, msgtype: str) -> bytes:
    return bytes(typestore().serialize_cdr(message, msgtype))


def from_cdr(data: bytes, msgtype: str):
    try:
        return typestore().deserialize_cdr(bytes(data), msgtype)
    except Exception as error:  # rosbags raises several types for short or garbled data
        raise Ros2WireError(f"{msgtype}: CDR that does not decode ({type(error).__name__}: {error})") from None


def goal_load(message) -> np.ndarray:
    """A PoseStamped goal -> the load pose ``[x, y, z, phi, theta, psi]``."""
    p, o = message.pose.position, message.pose.orientation
    values = np.array([p.x, p.y, p.z, *euler(o.x, o.y, o.z, o.w)], dtype=float)
    if not np.all(np.isfinite(values)):
        raise Ros2WireError(f"goal: expected finite numbers, got {values.tolist()}")
    return values


@dataclass(frozen=True)
class Topic:
    """A ROS 2 topic the bridge speaks: its name and type."""

    name: str
    msgtype: str


def topics(robots: tuple[int, ...]) -> tuple[Topic, ...]:
    """What the bridge publishes (docs/ros2.md)."""
    return (Topic("/skytow/load/pose", POSE),
            *(Topic(f"/skytow/robot_{i}/cmd_vel", TWIST) for i in robots),
            *(Topic(f"/skytow/robot_{i}/pose", POSE) for i in robots),
            Topic("/clock", CLOCK))


GOAL = Topic("/skytow/goal", POSE)
