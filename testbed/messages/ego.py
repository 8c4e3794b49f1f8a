"""Ego and world as ROS 2 topics: odometry, control, driving mode, agent download, ground truth.

Beside CP (:mod:`testbed.messages.ros2`), a ROS 2 user watching a run wants each CAV's pose and
command and the twin's ground truth, with their own tools. These are the messages, CDR-serialised
by rosbags from the same type store as CP (ROS 2 Jazzy's types, Autoware's ``.msg`` files in
``msg/``, their source in ``msg/SOURCE.md``), and the topic of each (:data:`TOPICS`), which
:func:`keyexpr` puts on rmw_zenoh's key expression (:mod:`testbed.messages.rmw_zenoh`).

======================================  =====================================  ===========================
topic                                   type                                   published by
======================================  =====================================  ===========================
``/ldt/<cav>/odometry``                 ``nav_msgs/msg/Odometry``              the CAV, every step (10 Hz)
``/ldt/<cav>/control``                  ``autoware_control_msgs/msg/Control``  the CAV, every closed-loop step
``/ldt/<cav>/mode``                     ``std_msgs/msg/String``                the CAV, when its mode changes
``/ldt/<cav>/agent_download``           ``ldt_msgs/msg/AgentDownload``         the CAV, at each download state
``/ldt/<rsu>/truth``                    ``autoware_perception_msgs/msg/        the world, every frame (10 Hz)
                                        TrackedObjects``
``/ldt/<rsu>/objects``                  ``autoware_perception_msgs/msg/        the RSU (``cp.encoding: ros2``;
                                        TrackedObjects``                       recordings: every encoding)
``/ldt/links/<link>/state``             ``ldt_msgs/msg/LinkState``             the links node, at each change
======================================  =====================================  ===========================

Conventions: every position is in the **map** frame (``header.frame_id = "map"``: SUMO's network
coordinates); stamps are the run clock (seconds since the drive's start, as a ROS node on
simulated time stamps); the odometry's ``child_frame_id`` is ``<cav>/base_link``, its twist the
speed along the heading (``linear.x``) and the yaw rate (``angular.z``). Control: the bicycle
model's rear-axle speed as ``longitudinal.velocity``, its steering angle as
``lateral.steering_tire_angle`` (the rest 0, the ``is_defined_*`` flags false). Mode: ``local``
(the downloaded agent drives) or ``conventional`` (the onboard planner). Truth objects: a
``TrackedObject`` each, its UUID the first 16 bytes of the SHA-256 of the SUMO id
(:func:`object_uuid`; the tap keeps the SUMO id from the world's own truth message), its label
Autoware's code.

Decoders raise only :class:`~testbed.messages.MessageDecodeError` (``"malformed"``: not CDR of
the type, ``"absurd"``: a non-finite number).
"""

from __future__ import annotations

import functools
import hashlib
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from testbed.messages import MessageDecodeError, rmw_zenoh, ros2

ODOMETRY = "nav_msgs/msg/Odometry"
CONTROL = "autoware_control_msgs/msg/Control"
MODE = "std_msgs/msg/String"
DOWNLOAD = "ldt_msgs/msg/AgentDownload"
LINK = "ldt_msgs/msg/LinkState"
TRUTH = ros2.TRACKED
#: topic kind -> (topic template, ROS 2 type); ``{id}`` is a CAV's, an RSU's or a link's scenario id
TOPICS = {
    "odometry": ("/ldt/{id}/odometry", ODOMETRY),
    "control": ("/ldt/{id}/control", CONTROL),
    "mode": ("/ldt/{id}/mode", MODE),
    "agent_download": ("/ldt/{id}/agent_download", DOWNLOAD),
    "truth": ("/ldt/{id}/truth", TRUTH),
    "objects": ("/ldt/{id}/objects", TRUTH),  # an RSU's CP (cp_message.ros2_topic), as recordings write it
    "link": ("/ldt/links/{id}/state", LINK),
}
#: the topics a CAV publishes (the bus's access control admits them for that CAV only)
CAV_TOPICS = ("odometry", "control", "mode", "agent_download")
#: :attr:`AgentDownload.state` codes, by name (the .msg's STATE_* constants)
DOWNLOAD_STATES = ("selecting", "downloading", "loaded", "failed")
FRAME_ID = "map"
#: Autoware ``ObjectClassification`` labels by code
LABELS = ("unknown", "car", "truck", "bus", "trailer", "motorcycle", "bicycle", "pedestrian")
DECODE_REASONS = ("malformed", "absurd")
_CONTROL_MSGS = ("Lateral", "Longitudinal", "Control")
_LDT_MSGS = ("AgentDownload", "LinkState")
_COV = np.zeros(36)


@functools.cache
def typestore() -> Any:
    """rosbags' store of :func:`testbed.messages.ros2.typestore` with the control and ldt messages added."""
    from rosbags.typesys import get_types_from_msg

    store = ros2.typestore()
    defs: dict[str, Any] = {}
    for pkg, names in (("autoware_control_msgs", _CONTROL_MSGS), ("ldt_msgs", _LDT_MSGS)):
        for name in names:
            defs.update(get_types_from_msg((ros2.MSG_DIR / f"{name}.msg").read_text(), f"{pkg}/msg/{name}"))
    store.register(defs)
    return store


def topic(kind: str, entity: str) -> str:
    """The ROS 2 topic of ``kind`` (a :data:`TOPICS` key) for a CAV, RSU or link id."""
    try:
        template, _ = TOPICS[kind]
    except KeyError:
        raise ValueError(f"unknown topic kind {kind!r}; known: {', '.join(TOPICS)}") from None
    return template.format(id=ros_name(entity))


def ros_name(entity: str) -> str:
    """A scenario id as a ROS 2 name part: what a ROS name cannot hold (``-``, ``.``) as ``_``, and
    ``ldt_`` first where it would start with a digit (as ``cp_message.ros2_topic`` does for RSUs)."""
    name = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in entity)
    return "ldt_" + name if not name or name[0].isdigit() else name


def type_of(kind: str) -> str:
    """The ROS 2 type of topic ``kind``."""
    return TOPICS[kind][1]


def type_hash(ros_type: str) -> str:
    """REP-2016's ``RIHS01_`` hash of ``ros_type``."""
    return rmw_zenoh.type_hash(typestore(), ros_type)


def keyexpr(kind: str, entity: str, domain_id: int = 0) -> str:
    """rmw_zenoh's key expression of :func:`topic` (``<domain>/ldt/<id>/<kind>/<dds type>/RIHS01_...``)."""
    ros_type = type_of(kind)
    return rmw_zenoh.topic_keyexpr(domain_id, topic(kind, entity), ros_type, type_hash(ros_type))


def node_name(entity: str) -> str:
    """The ROS 2 node name a CAV's or world's publishers belong to: ``ldt_<id>``."""
    return "ldt_" + ros_name(entity)


def tokens(entity: str, kinds: Sequence[str], session_id: str, domain_id: int = 0,
           node: str | None = None) -> tuple[list[str], dict[str, bytes]]:
    """rmw_zenoh's liveliness tokens of node ``ldt_<entity>`` and one publisher per topic kind
    (entity ids 1, 2, ... in ``kinds`` order; best effort, volatile, keep last 1), and each
    publisher's GID (for its attachment)."""
    node = node or node_name(entity)
    qos = rmw_zenoh.QoS(reliability=2, durability=2, history=1, depth=1)
    names = [rmw_zenoh.node_token(domain_id, session_id, 0, node)]
    gids: dict[str, bytes] = {}
    for i, kind in enumerate(kinds, start=1):
        ros_type = type_of(kind)
        tok = rmw_zenoh.entity_token(domain_id, session_id, 0, i, rmw_zenoh.PUBLISHER, node, topic(kind, entity),
                                     ros_type, type_hash(ros_type), qos)
        names.append(tok)
        gids[kind] = rmw_zenoh.entity_gid(tok)
    return names, gids


def tokens_key(entity: str, domain_id: int = 0) -> str:
    """Every liveliness token of node ``ldt_<entity>``, the node's own included (``**`` matches no
    chunk too): what the bus admits for that entity's process only."""
    return f"{rmw_zenoh.ADMIN_SPACE}/{int(domain_id)}/*/*/*/*/*/*/{node_name(entity)}/**"


# ----------------------------------------------------------------------------- encoders


def _header(t: float) -> Any:
    T = typestore().types
    return T["std_msgs/msg/Header"](stamp=_time(t), frame_id=FRAME_ID)


def _time(t: float) -> Any:
    t = float(t)
    if not (math.isfinite(t) and 0.0 <= t < 2.0**31):
        raise ValueError(f"t = {t!r} s cannot be a ROS 2 stamp (0 <= t < 2**31)")
    sec = int(t)
    return typestore().types["builtin_interfaces/msg/Time"](sec=sec, nanosec=min(int(round((t - sec) * 1e9)),
                                                                                 999_999_999))


def _t(stamp: Any) -> float:
    if not stamp.nanosec < 1_000_000_000:
        raise MessageDecodeError("ros2", "absurd", f"stamp nanosec {stamp.nanosec} is not below 1e9")
    return stamp.sec + 1e-9 * stamp.nanosec


def _ser(msg: Any, ros_type: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, ros_type))


def _de(buf: bytes | bytearray | memoryview, ros_type: str) -> Any:
    try:
        return typestore().deserialize_cdr(bytes(buf), ros_type)
    except Exception as exc:  # rosbags raises many kinds on bad bytes
        raise MessageDecodeError("ros2", "malformed", f"not a CDR {ros_type}: {type(exc).__name__}: {exc}") from None


def _finite(what: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise MessageDecodeError("ros2", "absurd", f"a non-finite number in a {what}")


def encode_odometry(t: float, cav: str, x: float, y: float, yaw: float, v: float, yaw_rate: float = 0.0) -> bytes:
    """A CAV's pose (map frame) and speed as ``nav_msgs/Odometry``."""
    T = typestore().types
    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    pose = T["geometry_msgs/msg/PoseWithCovariance"](
        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
                                         orientation=Q(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))),
        covariance=_COV.copy())
    twist = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](linear=V3(x=float(v), y=0.0, z=0.0),
                                           angular=V3(x=0.0, y=0.0, z=float(yaw_rate))), covariance=_COV.copy())
    return _ser(T[ODOMETRY](header=_header(t), child_frame_id=f"{cav}/base_link", pose=pose, twist=twist), ODOMETRY)


def decode_odometry(buf: bytes | bytearray | memoryview) -> dict[str, float]:
    """``t, x, y, yaw, v, yaw_rate`` of an odometry message."""
    m = _de(buf, ODOMETRY)
    p, q = m.pose.pose.position, m.pose.pose.orientation
    out = {"t": _t(m.header.stamp), "x": p.x, "y": p.y,
           "yaw": math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)),
           "v": m.twist.twist.linear.x, "yaw_rate": m.twist.twist.angular.z}
    _finite("odometry", *out.values())
    return out


def encode_control(t: float, speed: float, steering_angle: float) -> bytes:
    """A bicycle-model command (rear-axle speed m/s, steering angle rad) as Autoware's ``Control``."""
    T = typestore().types
    stamp = _time(t)
    zero = T["builtin_interfaces/msg/Time"](sec=0, nanosec=0)
    lat = T["autoware_control_msgs/msg/Lateral"](stamp=stamp, control_time=zero,
                                                 steering_tire_angle=float(steering_angle),
                                                 steering_tire_rotation_rate=0.0,
                                                 is_defined_steering_tire_rotation_rate=False)
    lon = T["autoware_control_msgs/msg/Longitudinal"](stamp=stamp, control_time=zero, velocity=float(speed),
                                                      acceleration=0.0, jerk=0.0, is_defined_acceleration=False,
                                                      is_defined_jerk=False)
    return _ser(T[CONTROL](stamp=stamp, control_time=zero, lateral=lat, longitudinal=lon), CONTROL)


def decode_control(buf: bytes | bytearray | memoryview) -> dict[str, float]:
    """``t, speed, steering_angle`` of a ``Control`` message."""
    m = _de(buf, CONTROL)
    out = {"t": _t(m.stamp), "speed": float(m.longitudinal.velocity),
           "steering_angle": float(m.lateral.steering_tire_angle)}
    _finite("control", *out.values())
    return out


def encode_mode(mode: str) -> bytes:
    """Who drives (``local`` or ``conventional``) as ``std_msgs/String``."""
    return _ser(typestore().types[MODE](data=str(mode)), MODE)


def decode_mode(buf: bytes | bytearray | memoryview) -> str:
    return str(_de(buf, MODE).data)


def encode_download(t: float, state: str, agent: str = "", bytes_done: int = 0, bytes_total: int = 0,
                    detail: str = "") -> bytes:
    """A download state (one of :data:`DOWNLOAD_STATES`) as ``ldt_msgs/AgentDownload``."""
    if state not in DOWNLOAD_STATES:
        raise ValueError(f"download state {state!r}: one of {', '.join(DOWNLOAD_STATES)}")
    m = typestore().types[DOWNLOAD](header=_header(t), state=DOWNLOAD_STATES.index(state), agent=str(agent),
                                    bytes_done=int(bytes_done), bytes_total=int(bytes_total), detail=str(detail))
    return _ser(m, DOWNLOAD)


def decode_download(buf: bytes | bytearray | memoryview) -> dict[str, Any]:
    """``t, state, agent, bytes_done, bytes_total, detail`` of an ``AgentDownload``."""
    m = _de(buf, DOWNLOAD)
    if m.state >= len(DOWNLOAD_STATES):
        raise MessageDecodeError("ros2", "absurd", f"download state code {m.state} is not one of 0..3")
    return {"t": _t(m.header.stamp), "state": DOWNLOAD_STATES[m.state], "agent": m.agent,
            "bytes_done": int(m.bytes_done), "bytes_total": int(m.bytes_total), "detail": m.detail}


def encode_link(t: float, link: str, up: bool, distance_m: float | None, in_range: bool = True,
                outage: bool | None = None, cause: str = "", link_time_ns: int = 0) -> bytes:
    """A link's state as ``ldt_msgs/LinkState`` (distance NaN when not known; ``outage`` defaults
    to "not up though in range"; ``link_time_ns`` 0: not known)."""
    d = math.nan if distance_m is None else float(distance_m)
    outage = (bool(in_range) and not up) if outage is None else bool(outage)
    m = typestore().types[LINK](header=_header(t), link=str(link), up=bool(up), in_range=bool(in_range),
                                outage=outage, distance_m=d, cause=str(cause), link_time_ns=int(link_time_ns))
    return _ser(m, LINK)


def decode_link(buf: bytes | bytearray | memoryview) -> dict[str, Any]:
    """``t, link, up, in_range, outage, distance_m`` (None: not known), ``cause``, ``link_time_ns``
    (None: not known) of a ``LinkState``; ``up`` must be ``in_range and not outage``."""
    m = _de(buf, LINK)
    d = float(m.distance_m)
    if math.isinf(d) or (not math.isnan(d) and d < 0):
        raise MessageDecodeError("ros2", "absurd", f"link distance {d!r} m")
    if bool(m.up) != (bool(m.in_range) and not bool(m.outage)):
        raise MessageDecodeError("ros2", "absurd", f"link {m.link!r}: up={m.up} but in_range={m.in_range}, "
                                 f"outage={m.outage}")
    if m.link_time_ns < 0:
        raise MessageDecodeError("ros2", "absurd", f"link_time_ns {m.link_time_ns} is negative")
    return {"t": _t(m.header.stamp), "link": m.link, "up": bool(m.up), "in_range": bool(m.in_range),
            "outage": bool(m.outage), "distance_m": None if math.isnan(d) else d, "cause": m.cause,
            "link_time_ns": int(m.link_time_ns) or None}


def label_of(category: str) -> int:
    """Autoware's label code of a twin category name (``car`` 1, ..., ``pedestrian`` 7; unknown 0)."""
    return LABELS.index(category) if category in LABELS else 0


def object_uuid(object_id: str) -> np.ndarray:
    """A truth object's 16-byte UUID: the first 16 bytes of the SHA-256 of its SUMO id."""
    return np.frombuffer(hashlib.sha256(object_id.encode()).digest()[:16], dtype=np.uint8).copy()


def encode_objects(t: float, ids: Sequence[str | int], label: Sequence[int], x: Sequence[float],
                   y: Sequence[float], yaw: Sequence[float], length: Sequence[float], width: Sequence[float],
                   height: Sequence[float], v_lon: Sequence[float], v_lat: Sequence[float] | None = None,
                   existence_probability: Sequence[float] | None = None) -> bytes:
    """Objects in the map frame as ``TrackedObjects`` (ground truth, or CP the MCAP sink re-encodes).

    A string id gets :func:`object_uuid`; an integer id (a CP track) is written as the CP codec
    writes it (its 4 bytes little-endian, then zeros)."""
    T = typestore().types
    P = ros2.PACKAGE
    V3 = T["geometry_msgs/msg/Vector3"]
    n = len(ids)
    v_lat = [0.0] * n if v_lat is None else v_lat
    existence_probability = [1.0] * n if existence_probability is None else existence_probability
    objects = []
    for i in range(n):
        oid = ids[i]
        if isinstance(oid, str):
            uuid = object_uuid(oid)
        else:
            uuid = np.zeros(16, dtype=np.uint8)
            uuid[:4] = np.frombuffer(int(oid).to_bytes(4, "little"), dtype=np.uint8)
        h = float(yaw[i])
        pose = T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=float(x[i]), y=float(y[i]), z=0.5 * float(height[i])),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(0.5 * h), w=math.cos(0.5 * h))),
            covariance=_COV.copy())
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V3(x=float(v_lon[i]), y=float(v_lat[i]), z=0.0),
                                               angular=V3(x=0.0, y=0.0, z=0.0)), covariance=_COV.copy())
        accel = T["geometry_msgs/msg/AccelWithCovariance"](
            accel=T["geometry_msgs/msg/Accel"](linear=V3(x=0.0, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=0.0)),
            covariance=_COV.copy())
        kin = T[f"{P}/msg/TrackedObjectKinematics"](pose_with_covariance=pose, twist_with_covariance=twist,
                                                    acceleration_with_covariance=accel,
                                                    orientation_availability=2, is_stationary=False)
        shape = T[f"{P}/msg/Shape"](type=0, footprint=T["geometry_msgs/msg/Polygon"](points=[]),
                                    dimensions=V3(x=float(length[i]), y=float(width[i]), z=float(height[i])))
        objects.append(T[f"{P}/msg/TrackedObject"](
            object_id=T["unique_identifier_msgs/msg/UUID"](uuid=uuid),
            existence_probability=float(existence_probability[i]),
            classification=[T[f"{P}/msg/ObjectClassification"](label=int(label[i]), probability=1.0)],
            kinematics=kin, shape=shape))
    return _ser(T[TRUTH](header=_header(t), objects=objects), TRUTH)


def decode_objects(buf: bytes | bytearray | memoryview) -> dict[str, Any]:
    """``t`` and per-object lists ``uuid`` (hex), ``label``, ``x``, ``y``, ``yaw``, ``length``,
    ``width``, ``height``, ``v_lon``, ``v_lat``, ``existence_probability`` of a ``TrackedObjects``."""
    m = _de(buf, TRUTH)
    cols: dict[str, list] = {k: [] for k in ("uuid", "label", "x", "y", "yaw", "length", "width", "height", "v_lon",
                                             "v_lat", "existence_probability")}
    for o in m.objects:
        k = o.kinematics
        p, q = k.pose_with_covariance.pose.position, k.pose_with_covariance.pose.orientation
        tw, d = k.twist_with_covariance.twist, o.shape.dimensions
        best = max(o.classification, key=lambda c: c.probability) if len(o.classification) else None
        cols["uuid"].append(bytes(o.object_id.uuid).hex())
        cols["label"].append(int(best.label) if best is not None else 0)
        vals = (p.x, p.y, math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)),
                d.x, d.y, d.z, tw.linear.x, tw.linear.y, o.existence_probability)
        _finite("tracked object", *vals)
        for name, v in zip(("x", "y", "yaw", "length", "width", "height", "v_lon", "v_lat", "existence_probability"),
                           vals):
            cols[name].append(float(v))
    return {"t": _t(m.header.stamp), **cols}


def msgdef(ros_type: str) -> str:
    """The ``ros2msg`` schema text of ``ros_type`` with its dependencies (what an MCAP schema holds)."""
    text, _ = typestore().generate_msgdef(ros_type, ros_version=2)
    return text
