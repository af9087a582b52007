"""A ROS 2 bridge without a ROS install: a Cyclone DDS participant in a process of its own.

It reads the loop's telemetry ring (`runtime.telemetry`, never blocking the loop) and
publishes, with ROS 2's topic naming (``rt/`` + the ROS topic) and type names
(``pkg::msg::dds_::Type_``, `protocol.ros2_msgs`):

    rt/odom            nav_msgs/msg/Odometry              measured pose, velocity
    rt/joint_states    sensor_msgs/msg/JointState         wheel angles, speeds, torques
    rt/diagnostics     diagnostic_msgs/msg/DiagnosticArray loop state, overruns, frames
    rt/tf              tf2_msgs/msg/TFMessage             odom → base_link
    rt/desired_path    nav_msgs/msg/Path                  the last desired poses

and subscribes to ``rt/cmd_vel`` (geometry_msgs/msg/Twist) and ``rt/plan``
(nav_msgs/msg/Path), forwarding them as reference messages to the controller's
``--reference`` source (`runtime.live_source`). A Path whose stamps do not increase
(nav2's planners leave them zero) is timed by its length at `path_speed_mps`.

QoS as ROS 2's default: reliable, volatile, keep last 10. ROS 2 nodes see it with
``RMW_IMPLEMENTATION=rmw_cyclonedds_cpp`` and the same ``ROS_DOMAIN_ID``.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import signal
import socket
import time
from collections import deque
from pathlib import Path

from ssmp_ctrl.core.live import PathUpdate, TwistUpdate
from ssmp_ctrl.protocol.frames import ControllerState
from ssmp_ctrl.runtime.live_source import Address, encode
from ssmp_ctrl.runtime.telemetry import TelemetryReader

TOPICS = {
    "odom": "Odometry",
    "joint_states": "JointState",
    "diagnostics": "DiagnosticArray",
    "tf": "TFMessage",
    "desired_path": "Path",
}
SUBSCRIPTIONS = {"cmd_vel": "Twist", "plan": "Path"}
WHEEL_JOINTS = ("wheel_front_left", "wheel_rear_left", "wheel_front_right", "wheel_rear_right")
PATH_POSES = 500  # rt/desired_path: the last this many desired poses (every 10th cycle)


def loopback_config(domain_id: int) -> str:
    """A CYCLONEDDS_URI that keeps DDS on 127.0.0.1 (unicast discovery, no multicast)."""
    return (
        f'<CycloneDDS><Domain Id="{domain_id}"><General>'
        '<Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>'
        "<AllowMulticast>false</AllowMulticast></General>"
        "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
        "<MaxAutoParticipantIndex>50</MaxAutoParticipantIndex>"
        '<Peers><Peer address="127.0.0.1"/></Peers></Discovery>'
        "</Domain></CycloneDDS>"
    )


def ros_qos():
    from cyclonedds.core import Policy, Qos
    from cyclonedds.util import duration

    return Qos(
        Policy.Reliability.Reliable(duration(milliseconds=100)),
        Policy.Durability.Volatile,
        Policy.History.KeepLast(10),
    )


def path_points(msg, path_speed_mps: float) -> list[tuple[float, float, float, float]]:
    """nav_msgs/Path → rows (t, x, y, φ): its stamps when they increase, else timed by
    distance at `path_speed_mps`."""
    stamps = [p.header.stamp.sec + 1e-9 * p.header.stamp.nanosec for p in msg.poses]
    rows = []
    s = 0.0
    prev = None
    for p in msg.poses:
        x, y = p.pose.position.x, p.pose.position.y
        q = p.pose.orientation
        phi = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
        if prev is not None:
            s += math.hypot(x - prev[0], y - prev[1])
        prev = (x, y)
        rows.append([s / path_speed_mps, x, y, phi])
    if len(stamps) > 1 and all(b > a for a, b in itertools.pairwise(stamps)):
        for row, st in zip(rows, stamps):
            row[0] = st - stamps[0]
    return [tuple(r) for r in rows]


class Bridge:
    """The participant, its writers and readers, and what it forwards."""

    def __init__(
        self,
        telemetry: Path,
        reference: Address | None,
        domain_id: int = 0,
        namespace: str = "",
        rate_hz: float = 50.0,
        path_speed_mps: float = 0.5,
    ):
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from ssmp_ctrl.protocol import ros2_msgs

        self.R = R = ros2_msgs
        self.reader = TelemetryReader(telemetry)
        self.participant = DomainParticipant(domain_id)
        qos = ros_qos()
        prefix = "rt/" + (namespace.strip("/") + "/" if namespace.strip("/") else "")

        def topic(name: str, type_name: str):
            return Topic(self.participant, prefix + name, getattr(R, type_name))

        self.writers = {
            n: DataWriter(self.participant, topic(n, t), qos) for n, t in TOPICS.items()
        }
        self.readers = {
            n: DataReader(self.participant, topic(n, t), qos) for n, t in SUBSCRIPTIONS.items()
        }
        self.reference = reference
        self.sock = None
        if reference is not None:
            family = socket.AF_UNIX if reference.kind == "unix" else socket.AF_INET
            self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.period_s = 1.0 / rate_hz
        self.path_speed_mps = path_speed_mps
        self.desired: deque = deque(maxlen=PATH_POSES)
        self.published = dict.fromkeys(TOPICS, 0)
        self.forwarded = dict.fromkeys(SUBSCRIPTIONS, 0)
        self.records = 0
        self._ticks = 0

    def _forward(self, update) -> None:
        if self.sock is None:
            return
        target = (
            self.reference.host
            if self.reference.kind == "unix"
            else (self.reference.host, self.reference.port)
        )
        with contextlib.suppress(OSError):  # the controller has gone: nothing to forward to
            self.sock.sendto(encode(update), target)

    def tick(self) -> None:
        R = self.R
        for twist in self.readers["cmd_vel"].take(N=64):
            if isinstance(twist, R.Twist):
                self._forward(TwistUpdate(twist.linear.x, twist.angular.z))
                self.forwarded["cmd_vel"] += 1
        for plan in self.readers["plan"].take(N=8):
            if isinstance(plan, R.Path) and len(plan.poses) >= 4:
                self._forward(PathUpdate(tuple(path_points(plan, self.path_speed_mps))))
                self.forwarded["plan"] += 1
        records = self.reader.read_new()
        self.records += len(records)
        for i, rec in enumerate(records):
            if round(rec["cycles"]) % 10 == 0 or i == len(records) - 1:
                self.desired.append(
                    (rec["x_d_m"], rec["y_d_m"], rec["phi_d_rad"], rec["wall_time_s"])
                )
        if records:
            self.publish(records[-1])
        self._ticks += 1

    def publish(self, rec: dict) -> None:
        R = self.R
        stamp = R.Time.of(round(rec["wall_time_s"] * 1e9))
        pose = R.Pose.planar(rec["x_m"], rec["y_m"], rec["phi_rad"])
        odom = R.Odometry(R.Header(stamp, "odom"), "base_link")
        odom.pose.pose = pose
        odom.twist.twist = R.Twist(
            R.Vector3(rec["v_mps"], -rec["v_lat_mps"], 0.0), R.Vector3(0.0, 0.0, rec["omega_rad_s"])
        )
        self._write("odom", odom)
        tf = R.TransformStamped(
            R.Header(stamp, "odom"), "base_link",
            R.Transform(R.Vector3(rec["x_m"], rec["y_m"], 0.0), R.Quaternion.yaw(rec["phi_rad"])),
        )  # fmt: skip
        self._write("tf", R.TFMessage([tf]))
        self._write(
            "joint_states",
            R.JointState(
                R.Header(stamp, "base_link"), list(WHEEL_JOINTS),
                [rec[f"angle{i}_rad"] for i in range(1, 5)],
                [rec[f"speed{i}_rad_s"] for i in range(1, 5)],
                [rec[f"tau{i}_Nm"] for i in range(1, 5)],
            ),
        )  # fmt: skip
        if self._ticks % 10 == 0 or ControllerState(round(rec["state"])).name != "RUNNING":
            self._write("diagnostics", self.diagnostics(rec, stamp))
            poses = [
                R.PoseStamped(R.Header(R.Time.of(round(w * 1e9)), "odom"), R.Pose.planar(x, y, p))
                for x, y, p, w in self.desired
            ]
            self._write("desired_path", R.Path(R.Header(stamp, "odom"), poses))

    def diagnostics(self, rec: dict, stamp):
        R = self.R
        state = ControllerState(round(rec["state"])).name
        level = R.DIAG_OK if state in ("RUNNING", "STOPPED", "ENABLING", "INIT") else R.DIAG_ERROR
        if state == "RUNNING" and rec["overruns"] > 0:
            level = R.DIAG_WARN
        values = [
            R.KeyValue(k, f"{rec[k]:.0f}")
            for k in ("cycles", "overruns", "frames_in", "frames_out")
        ] + [R.KeyValue("telemetry_dropped", str(self.reader.dropped))]
        status = R.DiagnosticStatus(level, "ssmp_ctrl: loop", state, "ssmp-ctrl", values)
        return R.DiagnosticArray(R.Header(stamp, ""), [status])

    def _write(self, name: str, msg) -> None:
        self.writers[name].write(msg)
        self.published[name] += 1

    def serve(self, stop_after_closed_s: float = 0.5, max_s: float | None = None) -> None:
        """Tick at the rate until the run has ended (the ring closed), a signal, or max_s."""
        stopping = []
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stopping.append(True))
        parent = os.getppid()
        end = None if max_s is None else time.monotonic() + max_s
        closed_at = None
        while not stopping and (end is None or time.monotonic() < end):
            self.tick()
            if self.reader.closed:
                closed_at = closed_at or time.monotonic()
                if time.monotonic() - closed_at > stop_after_closed_s:
                    break
            if os.getppid() != parent:
                break  # the controller died
            time.sleep(self.period_s)
        self.tick()

    def close(self) -> None:
        self.reader.close()
        if self.sock is not None:
            self.sock.close()
