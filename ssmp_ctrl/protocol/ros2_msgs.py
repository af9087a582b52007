"""The ROS 2 messages the bridge and the MCAP export write, as Cyclone DDS IDL types.

ROS 2's own type names (``pkg::msg::dds_::Type_``, what rmw_cyclonedds_cpp registers)
and field order, so `serialize()` gives the bytes a ROS 2 node puts on the wire: XCDR1
little endian behind the 4-byte encapsulation header, as rosbag2 stores them too.
`msg_definition(cls)` writes the ``ros2msg`` schema text (the type, then each type it
uses after a ``MSG:`` line), so the classes are the one source of both.

Needs the `ros2` or `mcap` extra (``cyclonedds``); imported only by those features. (No
`from __future__ import annotations`: Cyclone DDS reads the annotations as objects.)
"""

import math
import typing
from dataclasses import dataclass, field, fields

from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as t
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32


def _ros(name: str) -> str:
    pkg, _, rest = name.partition("/")
    return f"{pkg}::msg::dds_::{rest}_"


# --- builtin_interfaces, std_msgs ----------------------------------------------------------
@dataclass
class Time(IdlStruct, typename=_ros("builtin_interfaces/Time")):
    sec: int32 = 0
    nanosec: uint32 = 0

    @classmethod
    def of(cls, stamp_ns: int) -> "Time":
        return cls(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)


@dataclass
class Header(IdlStruct, typename=_ros("std_msgs/Header")):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


# --- geometry_msgs -----------------------------------------------------------------------
@dataclass
class Vector3(IdlStruct, typename=_ros("geometry_msgs/Vector3")):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Point(IdlStruct, typename=_ros("geometry_msgs/Point")):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename=_ros("geometry_msgs/Quaternion")):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0

    @classmethod
    def yaw(cls, phi_rad: float) -> "Quaternion":
        return cls(0.0, 0.0, math.sin(0.5 * phi_rad), math.cos(0.5 * phi_rad))


@dataclass
class Pose(IdlStruct, typename=_ros("geometry_msgs/Pose")):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)

    @classmethod
    def planar(cls, x: float, y: float, phi: float) -> "Pose":
        return cls(Point(x, y, 0.0), Quaternion.yaw(phi))


@dataclass
class PoseStamped(IdlStruct, typename=_ros("geometry_msgs/PoseStamped")):
    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


@dataclass
class PoseWithCovariance(IdlStruct, typename=_ros("geometry_msgs/PoseWithCovariance")):
    pose: Pose = field(default_factory=Pose)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class Twist(IdlStruct, typename=_ros("geometry_msgs/Twist")):
    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


@dataclass
class TwistWithCovariance(IdlStruct, typename=_ros("geometry_msgs/TwistWithCovariance")):
    twist: Twist = field(default_factory=Twist)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class Vector3Stamped(IdlStruct, typename=_ros("geometry_msgs/Vector3Stamped")):
    header: Header = field(default_factory=Header)
    vector: Vector3 = field(default_factory=Vector3)


@dataclass
class Transform(IdlStruct, typename=_ros("geometry_msgs/Transform")):
    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)


@dataclass
class TransformStamped(IdlStruct, typename=_ros("geometry_msgs/TransformStamped")):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    transform: Transform = field(default_factory=Transform)


# --- nav_msgs, sensor_msgs, diagnostic_msgs, tf2_msgs -----------------------------------------
@dataclass
class Odometry(IdlStruct, typename=_ros("nav_msgs/Odometry")):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)
    twist: TwistWithCovariance = field(default_factory=TwistWithCovariance)


@dataclass
class Path(IdlStruct, typename=_ros("nav_msgs/Path")):
    header: Header = field(default_factory=Header)
    poses: sequence[PoseStamped] = field(default_factory=list)


@dataclass
class JointState(IdlStruct, typename=_ros("sensor_msgs/JointState")):
    header: Header = field(default_factory=Header)
    name: sequence[str] = field(default_factory=list)
    position: sequence[float64] = field(default_factory=list)
    velocity: sequence[float64] = field(default_factory=list)
    effort: sequence[float64] = field(default_factory=list)


@dataclass
class KeyValue(IdlStruct, typename=_ros("diagnostic_msgs/KeyValue")):
    key: str = ""
    value: str = ""


@dataclass
class DiagnosticStatus(IdlStruct, typename=_ros("diagnostic_msgs/DiagnosticStatus")):
    level: uint8 = 0  # byte: OK 0, WARN 1, ERROR 2, STALE 3
    name: str = ""
    message: str = ""
    hardware_id: str = ""
    values: sequence[KeyValue] = field(default_factory=list)


@dataclass
class DiagnosticArray(IdlStruct, typename=_ros("diagnostic_msgs/DiagnosticArray")):
    header: Header = field(default_factory=Header)
    status: sequence[DiagnosticStatus] = field(default_factory=list)


@dataclass
class TFMessage(IdlStruct, typename=_ros("tf2_msgs/TFMessage")):
    transforms: sequence[TransformStamped] = field(default_factory=list)


# --- can_msgs/Frame (ros-drivers' ros_canopen layout) -------------------------------------------
@dataclass
class Frame(IdlStruct, typename=_ros("can_msgs/Frame")):
    header: Header = field(default_factory=Header)
    id: uint32 = 0
    is_rtr: bool = False
    is_extended: bool = False
    is_error: bool = False
    dlc: uint8 = 0
    data: array[uint8, 8] = field(default_factory=lambda: bytes(8))


DIAG_OK, DIAG_WARN, DIAG_ERROR, DIAG_STALE = 0, 1, 2, 3


# --- the ros2msg schema text ---------------------------------------------------------------------
def ros_name(cls: type) -> str:
    """``pkg/msg/Type`` of a class above."""
    pkg, _, rest = cls.__idl_typename__.partition("::msg::dds_::")
    return f"{pkg}/msg/{rest.rstrip('_')}"


_SCALARS = {
    t.int32: "int32", uint32: "uint32", float64: "float64", uint8: "uint8",
    t.int64: "int64", t.uint16: "uint16", t.float32: "float32", bool: "bool", str: "string",
}  # fmt: skip


def _field_type(tp, deps: list[type]) -> str:
    if tp in _SCALARS:
        return _SCALARS[tp]
    if isinstance(tp, type) and issubclass(tp, IdlStruct):
        if tp not in deps:
            deps.append(tp)
        return ros_name(tp).replace("/msg/", "/")
    meta = typing.get_args(tp)
    holder = meta[1] if len(meta) > 1 else None
    if isinstance(holder, t.array):
        return f"{_field_type(holder.subtype, deps)}[{holder.length}]"
    if isinstance(holder, t.sequence):
        return f"{_field_type(holder.subtype, deps)}[]"
    raise TypeError(f"no ROS 2 name for {tp!r}")


def _own_text(cls: type, deps: list[type]) -> str:
    hints = typing.get_type_hints(cls, include_extras=True)
    return "".join(f"{_field_type(hints[f.name], deps)} {f.name}\n" for f in fields(cls))


def msg_definition(cls: type) -> str:
    """The type's .msg text with every type it uses after it, as rosbag2 writes them."""
    deps: list[type] = []
    text = _own_text(cls, deps)
    i = 0
    while i < len(deps):
        dep = deps[i]
        text += "=" * 80 + f"\nMSG: {ros_name(dep).replace('/msg/', '/')}\n"
        text += _own_text(dep, deps)
        i += 1
    return text
