"""The ROS 2 bridge (issue 15, point 2) between two processes over loopback DDS.

`ssmp sil --ros2` runs the bridge in a process of its own; this test is a third DDS
participant (Cyclone DDS, loopback only, a domain id of its own). Every sample taken
off the wire is compared byte for byte with what rosbags' CDR serializer makes of the
same ROS 2 message definitions, and the cmd_vel / plan this test publishes are
rosbags-serialized bytes the controller then follows.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import time
import uuid

import pytest
from can_helpers import ssmp_env, ssmp_process

cyclonedds = pytest.importorskip("cyclonedds")
typesys = pytest.importorskip("rosbags.typesys")

from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402

from ssmp_ctrl.protocol import ros2_msgs  # noqa: E402
from ssmp_ctrl.runtime.ros2_bridge import (  # noqa: E402
    SUBSCRIPTIONS,
    TOPICS,
    loopback_config,
    path_points,
    ros_qos,
)

STORE = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
ROS_TYPES = {
    "odom": "nav_msgs/msg/Odometry",
    "joint_states": "sensor_msgs/msg/JointState",
    "diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "tf": "tf2_msgs/msg/TFMessage",
    "desired_path": "nav_msgs/msg/Path",
    "cmd_vel": "geometry_msgs/msg/Twist",
    "plan": "nav_msgs/msg/Path",
}


class Wire(bytes):
    """A sample's bytes as taken off the wire (take() sets `sample_info` on it)."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _domain_id() -> int:
    return 1 + uuid.uuid4().int % 200  # a domain of this test's own (ROS allows 0–232)


def test_type_and_topic_names_are_ros2s():
    assert ros2_msgs.Odometry.__idl_typename__ == "nav_msgs::msg::dds_::Odometry_"
    assert ros2_msgs.TFMessage.__idl_typename__ == "tf2_msgs::msg::dds_::TFMessage_"
    for name, cls in {**TOPICS, **SUBSCRIPTIONS}.items():
        assert ros2_msgs.ros_name(getattr(ros2_msgs, cls)) == ROS_TYPES[name]


def test_our_cdr_equals_rosbags_for_every_message_type():
    """The same values through Cyclone DDS's IDL types and through rosbags: the same bytes."""
    R = ros2_msgs
    stamp = R.Time(1_700_000_000, 123_456_789)
    samples = {
        "nav_msgs/msg/Odometry": R.Odometry(
            R.Header(stamp, "odom"), "base_link",
            R.PoseWithCovariance(R.Pose.planar(1.5, -2.0, 0.3), [0.1 * i for i in range(36)]),
            R.TwistWithCovariance(R.Twist(R.Vector3(0.5, -0.01, 0), R.Vector3(0, 0, 0.2))),
        ),
        "sensor_msgs/msg/JointState": R.JointState(
            R.Header(stamp, "base_link"), ["a", "bb", "ccc"], [1.0, 2.0, 3.0], [4.0], []
        ),
        "diagnostic_msgs/msg/DiagnosticArray": R.DiagnosticArray(
            R.Header(stamp, ""),
            [R.DiagnosticStatus(2, "n", "FAULT", "hw", [R.KeyValue("k", "v")])],
        ),
        "tf2_msgs/msg/TFMessage": R.TFMessage(
            [R.TransformStamped(R.Header(stamp, "odom"), "base_link",
                                R.Transform(R.Vector3(1, 2, 0), R.Quaternion.yaw(1.0)))]
        ),
        "nav_msgs/msg/Path": R.Path(
            R.Header(stamp, "odom"),
            [R.PoseStamped(R.Header(stamp, "odom"), R.Pose.planar(i, 0, 0)) for i in range(3)],
        ),
        "geometry_msgs/msg/Twist": R.Twist(R.Vector3(0.4, 0, 0), R.Vector3(0, 0, -0.1)),
    }  # fmt: skip
    for name, sample in samples.items():
        ours = sample.serialize()
        theirs = bytes(STORE.serialize_cdr(STORE.deserialize_cdr(ours, name), name))
        assert ours == theirs, name


def _same_as_rosbags(raw: bytes, ros_type: str):
    """rosbags decodes the wire bytes and encodes them back identically (up to the
    zero padding DDS adds to a multiple of 4 bytes); returns the decoded message."""
    msg = STORE.deserialize_cdr(raw, ros_type)
    again = bytes(STORE.serialize_cdr(msg, ros_type))
    assert raw[: len(again)] == again, ros_type
    assert set(raw[len(again) :]) <= {0} and len(raw) - len(again) < 4, ros_type
    return msg


@pytest.fixture
def dds_env(monkeypatch):
    domain = _domain_id()
    uri = loopback_config(domain)
    monkeypatch.setenv("CYCLONEDDS_URI", uri)
    return domain, uri


def test_bridge_publishes_and_forwards_over_loopback_dds(tmp_path, dds_env, monkeypatch):
    domain, uri = dds_env
    R = ros2_msgs
    participant = DomainParticipant(domain)
    qos = ros_qos()
    raw: dict[str, list[bytes]] = {name: [] for name in TOPICS}
    readers = {}
    for name, type_name in TOPICS.items():
        cls = getattr(R, type_name)
        # take() hands back the sample's CDR bytes as received, not a decoded object
        monkeypatch.setattr(cls, "deserialize", classmethod(lambda c, data, **kw: Wire(data)))
        readers[name] = DataReader(participant, Topic(participant, f"rt/{name}", cls), qos)
    cmd_vel = DataWriter(participant, Topic(participant, "rt/cmd_vel", R.Twist), qos)
    plan = DataWriter(participant, Topic(participant, "rt/plan", R.Path), qos)

    port = _free_port()
    out = tmp_path / "run"
    env = {**ssmp_env(), "CYCLONEDDS_URI": uri}
    # The plan below starts at the origin, wherever the twists took the robot: as far as
    # the lockstep run's speed let it drive in their second of wall time (2.2 m at 7.7×
    # real time), and beyond 1 m the following-error window faults the run before the
    # SIGINT. The window is not what this test is about: off.
    config = tmp_path / "no-following-window.toml"
    config.write_text("[safety]\nfollowing_error_m = inf\nfollowing_error_rad = inf\n")
    args = ["sil", "--bus", "virtual", "--lockstep", "--duration", "600", "--out", str(out)]
    args += ["--config", str(config)]
    args += ["--reference", f"udp:{port}", "--ros2", "--ros-domain-id", str(domain)]
    with ssmp_process(args, env) as proc:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not all(len(v) >= 3 for v in raw.values()):
            for name, reader in readers.items():
                raw[name] += reader.take(N=16)
            time.sleep(0.05)
        assert all(raw.values()), {k: len(v) for k, v in raw.items()}
        # the other direction: rosbags-made bytes on cmd_vel, then a plan
        twist = STORE.types["geometry_msgs/msg/Twist"](
            STORE.types["geometry_msgs/msg/Vector3"](0.3, 0.0, 0.0),
            STORE.types["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.1),
        )
        wire = bytes(STORE.serialize_cdr(twist, "geometry_msgs/msg/Twist"))
        sample = R.Twist()
        sample.serialize = lambda **kw: wire  # the bytes sent are rosbags', not ours
        for _ in range(20):
            cmd_vel.write(sample)
            time.sleep(0.05)
        path = R.Path(R.Header(R.Time(), "odom"), [
            R.PoseStamped(R.Header(R.Time(), "odom"), R.Pose.planar(0.2 * i, 0.0, 0.0))
            for i in range(10)
        ])  # fmt: skip
        plan_wire = bytes(
            STORE.serialize_cdr(STORE.deserialize_cdr(path.serialize(), ROS_TYPES["plan"]),
                                ROS_TYPES["plan"])
        )  # fmt: skip
        psample = R.Path()
        psample.serialize = lambda **kw: plan_wire
        plan.write(psample)
        time.sleep(2.0)
        for name, reader in readers.items():
            raw[name] += reader.take(N=64)
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stdout + stderr
    print("rt/ samples taken:", {k: len(v) for k, v in raw.items()})
    decoded = {name: [_same_as_rosbags(b, ROS_TYPES[name]) for b in v] for name, v in raw.items()}
    odom = decoded["odom"][-1]
    assert odom.header.frame_id == "odom" and odom.child_frame_id == "base_link"
    js = decoded["joint_states"][-1]
    assert list(js.name) == ["wheel_front_left", "wheel_rear_left", "wheel_front_right",
                             "wheel_rear_right"] and len(js.effort) == 4  # fmt: skip
    states = {d.status[0].message for d in decoded["diagnostics"]}
    assert "RUNNING" in states
    assert decoded["tf"][-1].transforms[0].child_frame_id == "base_link"
    assert len(decoded["desired_path"][-1].poses) > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reference"]["twists"] >= 1, summary["reference"]
    assert summary["reference"]["paths"] == 1, summary["reference"]
    assert "ros2-bridge:" in stdout and "forwarded {'cmd_vel': 20, 'plan': 1}" in stdout


def test_an_unstamped_plan_is_timed_by_its_length():
    R = ros2_msgs
    poses = [R.PoseStamped(R.Header(), R.Pose.planar(0.5 * i, 0.0, 0.0)) for i in range(5)]
    rows = path_points(R.Path(R.Header(), poses), 0.25)
    assert [r[0] for r in rows] == pytest.approx([0, 2, 4, 6, 8])
    stamped = [
        R.PoseStamped(R.Header(R.Time(10, 500_000_000 * i)), R.Pose.planar(i, 0, 0))
        for i in range(5)
    ]
    rows = path_points(R.Path(R.Header(), stamped), 0.25)
    assert [r[0] for r in rows] == pytest.approx([0, 0.5, 1.0, 1.5, 2.0])
