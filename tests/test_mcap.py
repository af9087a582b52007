"""MCAP export (issue 15, point 3), read back by independent readers: `mcap`'s reader,
rosbags' CDR deserializer on the schemas stored in the file, and Foxglove's own
`mcap_ros2` decoder; counts and values against the frame log and timeseries.csv."""

from __future__ import annotations

import csv
import math
import subprocess

import can
import pytest
from can_helpers import run_in_process, spec_for, ssmp_argv, ssmp_env

from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import Heartbeat, SsmpProtocol, Sync, WheelFeedback

mcap_reader = pytest.importorskip("mcap.reader")
typesys = pytest.importorskip("rosbags.typesys")
mcap_ros2_decoder = pytest.importorskip("mcap_ros2.decoder")
pytest.importorskip("cyclonedds")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from ssmp_ctrl.runtime.mcap_export import export_mcap

    out = tmp_path_factory.mktemp("mcap-run")
    run = run_in_process(Config(), spec_for(2.0), out)
    assert run.result.state.name == "STOPPED"
    counts = export_mcap(out, out / "run.mcap")
    return out, counts


def _read(path):
    """(topic, log_time_ns, rosbags message, mcap_ros2 message) of every message."""
    store = typesys.get_typestore(typesys.Stores.EMPTY)
    out = []
    with path.open("rb") as fh:
        reader = mcap_reader.make_reader(fh, decoder_factories=[mcap_ros2_decoder.DecoderFactory()])
        summary = reader.get_summary()
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg"
            store.register(typesys.get_types_from_msg(schema.data.decode(), schema.name))
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert channel.message_encoding == "cdr"
            msg = store.deserialize_cdr(message.data, schema.name)
            out.append((channel.topic, message.log_time, msg, decoded))
    return out, summary


def test_mcap_counts_and_values_match_the_frame_log(exported):
    out, counts = exported
    messages, summary = _read(out / "run.mcap")
    frames = list(can.LogReader(str(out / "frames.log")))
    protocol = SsmpProtocol()
    decoded = [protocol.decode(m) if m.arbitration_id in _ids(protocol) else None for m in frames]
    by_topic: dict[str, list] = {}
    for topic, t_ns, msg, dec in messages:
        by_topic.setdefault(topic, []).append((t_ns, msg, dec))
    n_rx = sum(m.is_rx for m in frames)
    syncs = [m for m, d in zip(frames, decoded) if isinstance(d, Sync)]
    hbs = [m for m, d in zip(frames, decoded) if isinstance(d, Heartbeat)]
    with (out / "timeseries.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    expected = {
        "/can/rx": n_rx,
        "/can/tx": len(frames) - n_rx,
        "/joint_states": len(syncs),
        "/diagnostics": len(hbs),
        "/odom": len(rows),
        "/tf": len(rows),
        "/desired_pose": len(rows),
        "/tracking_error": len(rows),
        "/desired_path": 1,
    }
    print("MCAP read back:", {t: len(v) for t, v in sorted(by_topic.items())})
    assert {t: len(v) for t, v in by_topic.items()} == expected
    assert counts == expected
    assert summary.statistics.message_count == sum(expected.values())
    # raw frames: same IDs, bytes and log times, in order
    rx = [m for m in frames if m.is_rx]
    for m, (t_ns, msg, dec) in zip(rx, by_topic["/can/rx"]):
        assert msg.id == m.arbitration_id == dec.id
        assert bytes(msg.data[: m.dlc]) == bytes(m.data) and msg.dlc == m.dlc
        assert t_ns == round(m.timestamp * 1e9)
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == t_ns
    # each joint state: the wheel speeds of the last feedback before its SYNC
    speeds = [0.0] * 4
    js = iter(by_topic["/joint_states"])
    for m, d in zip(frames, decoded):
        if isinstance(d, WheelFeedback):
            speeds[d.wheel] = d.speed_rad_s
        elif isinstance(d, Sync):
            t_ns, msg, _ = next(js)
            assert t_ns == round(m.timestamp * 1e9)
            assert list(msg.velocity) == pytest.approx(speeds, abs=1e-12)
    # odometry: the controller's measured pose of each cycle, at its SYNC's time
    sync_times = {round(m.timestamp * 1e9) for m in syncs}
    for row, (t_ns, msg, dec) in zip(rows, by_topic["/odom"]):
        assert t_ns in sync_times
        assert msg.pose.pose.position.x == float(row["x_m"])
        assert dec.pose.pose.position.y == float(row["y_m"])
        q = msg.pose.pose.orientation
        assert 2 * math.atan2(q.z, q.w) == pytest.approx(float(row["phi_rad"]))
        assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
    states = [d.status[0].message for _, d, _ in by_topic["/diagnostics"]]
    assert states[0] == "ENABLING" and "RUNNING" in states and states[-1] == "STOPPED"
    path = by_topic["/desired_path"][0][1]
    assert len(path.poses) == len(rows)  # a 2 s run: every cycle


def _ids(protocol: SsmpProtocol) -> set[int]:
    return {c.frame_id for c in protocol.codecs}


def test_sil_mcap_flag_and_export_command(tmp_path):
    out = tmp_path / "run"
    args = ["sil", "--bus", "virtual", "--lockstep", "--duration", "0.5", "--out", str(out)]
    r = subprocess.run(
        ssmp_argv(*args, "--mcap", str(tmp_path / "a.mcap")),
        env=ssmp_env(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stdout and "/odom 250" in r.stdout
    r2 = subprocess.run(
        ssmp_argv("export", str(out), "--mcap", str(tmp_path / "b.mcap")),
        env=ssmp_env(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r2.returncode == 0, r2.stderr
    a, _ = _read(tmp_path / "a.mcap")
    b, _ = _read(tmp_path / "b.mcap")
    assert [(t, n) for t, n, *_ in a] == [(t, n) for t, n, *_ in b]
    bad = subprocess.run(
        ssmp_argv("export", str(tmp_path), "--mcap", str(tmp_path / "c.mcap")),
        env=ssmp_env(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert bad.returncode == 2 and "run.json" in bad.stderr
