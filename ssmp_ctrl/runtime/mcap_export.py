"""A run as an MCAP file that Foxglove and `ros2 bag` open: CDR-encoded ROS 2 messages
with their ``ros2msg`` schemas (`ssmp_ctrl.protocol.ros2_msgs`), at the frames' log times.

Read after the run from what it wrote (frame log, timeseries.csv, run.json), so the
real-time loop is not touched. Topics (frame ids ``odom``, ``base_link``):

    /can/rx, /can/tx   can_msgs/msg/Frame                   each frame, by direction
    /joint_states      sensor_msgs/msg/JointState           each SYNC: wheel angles and
                                                            speeds (driver-decoded), torques
    /diagnostics       diagnostic_msgs/msg/DiagnosticArray  each heartbeat: loop state
    /odom              nav_msgs/msg/Odometry                each cycle: measured pose, velocity
    /tf                tf2_msgs/msg/TFMessage               each cycle: odom → base_link
    /desired_pose      geometry_msgs/msg/PoseStamped        each cycle: the reference
    /tracking_error    geometry_msgs/msg/Vector3Stamped     each cycle: (e_x, e_y, e_φ)
    /desired_path      nav_msgs/msg/Path                    once: the whole desired path

A control cycle's log time is that of its SYNC frame (the SYNC carries the cycle index).
Needs the `mcap` extra (``mcap``, ``cyclonedds``).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

from ssmp_ctrl.errors import InputError
from ssmp_ctrl.protocol.frames import (
    ControllerState,
    FrameError,
    Heartbeat,
    Sync,
    protocol_for,
)
from ssmp_ctrl.runtime.replay import _NoBus, load_run_info, read_log
from ssmp_ctrl.runtime.session import make_driver

MAX_PATH_POSES = 5000  # /desired_path keeps every n-th cycle to stay below this

WHEEL_JOINTS = ("wheel_front_left", "wheel_rear_left", "wheel_front_right", "wheel_rear_right")
_LEVEL = {"RUNNING": 0, "INIT": 0, "ENABLING": 0, "STOPPING": 1, "STOPPED": 0}


class ExportError(InputError):
    """A run directory that cannot be exported; one line."""


def import_extras():
    try:
        from mcap.writer import Writer

        from ssmp_ctrl.protocol import ros2_msgs
    except ImportError as exc:
        raise ExportError(
            f"MCAP export needs the `mcap` extra (pip install 'ssmp-ctrl[mcap]'): {exc}"
        ) from None
    return Writer, ros2_msgs


@dataclass
class _Out:
    writer: object
    ros: object
    channels: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)

    def channel(self, topic: str, cls: type) -> int:
        if topic not in self.channels:
            name = self.ros.ros_name(cls)
            schema = self.writer.register_schema(
                name, "ros2msg", self.ros.msg_definition(cls).encode()
            )
            self.channels[topic] = self.writer.register_channel(topic, "cdr", schema)
            self.counts[topic] = 0
        return self.channels[topic]

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        ch = self.channel(topic, type(msg))
        self.writer.add_message(ch, stamp_ns, msg.serialize(), stamp_ns, self.counts[topic])
        self.counts[topic] += 1


def export_mcap(run_dir: Path, out: Path, log_path: Path | None = None) -> dict[str, int]:
    """Write `out` from the run in `run_dir`; the message count of each topic."""
    Writer, R = import_extras()
    cfg, _ = load_run_info(run_dir / "run.json")
    log_path = log_path or run_dir / "frames.log"
    protocol = protocol_for(cfg)
    driver = make_driver(cfg, _NoBus(), protocol)
    rows = _read_rows(run_dir / "timeseries.csv")
    dt = 1.0 / cfg.controller.rate_hz
    r = cfg.platform.r
    sync_ns: dict[int, int] = {}  # cycle index (unwrapped) → log time
    first_running_k: int | None = None
    running = False
    k: int | None = None
    torques = [0.0] * 4
    with out.open("wb") as fh:
        writer = Writer(fh)
        writer.start(profile="ros2", library="ssmp-ctrl")
        o = _Out(writer, R)
        for msg in read_log(log_path):
            ns = round(msg.timestamp * 1e9)
            header = R.Header(R.Time.of(ns), msg.channel if isinstance(msg.channel, str) else "")
            data = bytes(msg.data) + bytes(max(0, 8 - len(msg.data)))
            frame = R.Frame(
                header, msg.arbitration_id, msg.is_remote_frame, msg.is_extended_id,
                msg.is_error_frame, msg.dlc, data[:8],
            )  # fmt: skip
            o.write("/can/rx" if msg.is_rx else "/can/tx", frame, ns)
            setpoints = driver.setpoints(msg)
            for wheel, tau in setpoints:
                torques[wheel] = tau
            if setpoints:
                continue
            if driver.handle(msg, msg.timestamp):
                continue
            try:
                decoded = protocol.decode(msg)
            except FrameError:
                continue
            if isinstance(decoded, Sync):
                k = decoded.cycle if k is None else k + ((decoded.cycle - k) & 0xFFFF)
                sync_ns[k] = ns
                if running and first_running_k is None:
                    first_running_k = k
                js = R.JointState(
                    R.Header(R.Time.of(ns), "base_link"),
                    list(WHEEL_JOINTS),
                    [w.angle_rad for w in driver.wheels],
                    [w.speed_rad_s for w in driver.wheels],
                    list(torques),
                )
                o.write("/joint_states", js, ns)
            elif isinstance(decoded, Heartbeat):
                state = ControllerState(decoded.state).name
                running = running or state == "RUNNING"
                o.write("/diagnostics", _diagnostics(R, ns, state, decoded), ns)
        if first_running_k is not None and rows:
            _cycles(o, R, rows, sync_ns, first_running_k, dt, r)
        writer.finish()
    return dict(o.counts)


def _diagnostics(R, ns: int, state: str, hb: Heartbeat):
    level = _LEVEL.get(state, 2)  # FAULT, ESTOP: ERROR
    status = R.DiagnosticStatus(
        level, "ssmp_ctrl: loop", state, "ssmp-ctrl",
        [R.KeyValue("state", state), R.KeyValue("fault_code", str(hb.fault_code)),
         R.KeyValue("counter", str(hb.counter))],
    )  # fmt: skip
    return R.DiagnosticArray(R.Header(R.Time.of(ns), ""), [status])


def _cycles(o: _Out, R, rows: list[dict], sync_ns: dict, k0: int, dt: float, r: float) -> None:
    stride = max(1, -(-len(rows) // MAX_PATH_POSES))
    path = R.Path(R.Header(R.Time(), "odom"), [])
    first_ns = None
    for row in rows:
        k = k0 + round(row["t_s"] / dt)
        ns = sync_ns.get(k)
        if ns is None:
            continue
        first_ns = ns if first_ns is None else first_ns
        stamp = R.Time.of(ns)
        x, y, phi = row["x_m"], row["y_m"], row["phi_rad"]
        odom = R.Odometry(R.Header(stamp, "odom"), "base_link")
        odom.pose.pose = R.Pose.planar(x, y, phi)
        # twist in base_link: v = r·η1 forwards, v_lat = r·η3 towards the right (ROS: +y left)
        odom.twist.twist = R.Twist(
            R.Vector3(r * row["eta1_rad_s"], -r * row["eta3_rad_s"], 0.0),
            R.Vector3(0.0, 0.0, r * row["eta2_rad_s"]),
        )
        o.write("/odom", odom, ns)
        tf = R.TransformStamped(
            R.Header(stamp, "odom"),
            "base_link",
            R.Transform(R.Vector3(x, y, 0.0), R.Quaternion.yaw(phi)),
        )
        o.write("/tf", R.TFMessage([tf]), ns)
        desired = R.Pose.planar(row["x_d_m"], row["y_d_m"], row["phi_d_rad"])
        o.write("/desired_pose", R.PoseStamped(R.Header(stamp, "odom"), desired), ns)
        err = R.Vector3(row["e_x_m"], row["e_y_m"], row["e_phi_rad"])
        o.write("/tracking_error", R.Vector3Stamped(R.Header(stamp, "base_link"), err), ns)
        if len(path.poses) < MAX_PATH_POSES and round(row["t_s"] / dt) % stride == 0:
            path.poses.append(R.PoseStamped(R.Header(stamp, "odom"), desired))
    if first_ns is not None:
        path.header.stamp = R.Time.of(first_ns)
        o.write("/desired_path", path, first_ns)


def _read_rows(path: Path) -> list[dict]:
    try:
        with path.open(newline="") as fh:
            return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]
    except FileNotFoundError:
        return []
    except (OSError, ValueError) as exc:
        raise ExportError(f"{path}: cannot read: {exc}") from None
