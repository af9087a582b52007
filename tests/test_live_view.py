"""The telemetry ring (bounded, oldest dropped, never blocking the loop) and the `--live`
Foxglove WebSocket server (issue 15, point 4), seen by a client speaking Foxglove's
WebSocket protocol (the `websockets` library, not foxglove-sdk)."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import subprocess
import time

import pytest
from can_helpers import ssmp_argv, ssmp_env, ssmp_process

from ssmp_ctrl.protocol.frames import ControllerState
from ssmp_ctrl.runtime.telemetry import FIELDS, SLOTS, TelemetryReader, TelemetryWriter

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")


def record(k: int, **values) -> tuple[float, ...]:
    row = dict.fromkeys(FIELDS, 0.0)
    row.update(t_s=k * 0.002, cycles=float(k), state=float(ControllerState.RUNNING))
    row.update(e_x_m=0.001 * k, tau1_Nm=float(k), wall_time_s=1.7e9 + k * 0.002, **values)
    return tuple(row[f] for f in FIELDS)


def test_ring_hands_over_records_and_drops_the_oldest():
    w = TelemetryWriter()
    r = TelemetryReader(w.path)
    try:
        assert r.read_new() == []
        for k in range(10):
            w.write(record(k))
        got = r.read_new()
        assert [g["cycles"] for g in got] == list(range(10)) and r.dropped == 0
        # a reader far behind: the writer never waits, the oldest are lost and counted
        for k in range(10, 10 + 3 * SLOTS):
            w.write(record(k))
        got = r.read_new()
        assert got[-1]["cycles"] == 10 + 3 * SLOTS - 1
        assert len(got) == SLOTS - 1 and r.dropped == 3 * SLOTS - len(got)
        assert [g["cycles"] for g in got] == sorted(g["cycles"] for g in got)
        # a slot caught mid-write (its sequence numbers disagree) is dropped, not torn
        off = 24 + ((w.written - 1) % SLOTS) * (16 + 8 * len(FIELDS))
        struct.pack_into("<q", w._map, off, -1)
        r.next -= 1
        assert r.read_new() == [] and r.dropped == 3 * SLOTS - len(got) + 1
        assert not r.closed
    finally:
        w.close()
    assert r.closed and w.path.exists()
    w.remove()
    assert not w.path.exists()
    r.close()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _subscribe_and_read(port: int, topics: set[str], timeout_s: float = 60.0) -> dict:
    """Connect as a Foxglove client; the first message of each topic, decoded."""
    uri = f"ws://127.0.0.1:{port}"
    async with websockets.connect(uri, subprotocols=["foxglove.sdk.v1"]) as ws:
        channels: dict[int, dict] = {}
        got: dict[str, dict] = {}
        subscribed: dict[int, str] = {}
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and set(got) != topics:
            frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, end - time.monotonic()))
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    for ch in msg["channels"]:
                        channels[ch["id"]] = ch
                    subs = []
                    for ch in msg["channels"]:
                        if ch["topic"] in topics and ch["id"] not in subscribed.values():
                            sid = len(subscribed) + 1
                            subscribed[sid] = ch["topic"]
                            subs.append({"id": sid, "channelId": ch["id"]})
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif frame[0] == 0x01:  # messageData: op, subscription id, log time, payload
                sid, log_time = struct.unpack_from("<IQ", frame, 1)
                topic = subscribed[sid]
                ch = next(c for c in channels.values() if c["topic"] == topic)
                if ch["encoding"] == "json" and topic not in got:
                    got[topic] = {"log_time": log_time, **json.loads(frame[13:])}
        return got


def test_live_view_serves_the_ring_to_a_foxglove_client():
    port = _free_port()
    w = TelemetryWriter()
    try:
        cmd = ["live-view", "--telemetry", str(w.path), "--port", str(port), "--rate", "50"]
        with ssmp_process(cmd, ssmp_env()) as proc:
            line = proc.stdout.readline()
            assert f"ws://127.0.0.1:{port}" in line, line + proc.stderr.read()

            async def feed_and_read():
                async def feed():
                    for k in range(2000):
                        w.write(record(k))
                        await asyncio.sleep(0.002)

                feeder = asyncio.create_task(feed())
                got = await _subscribe_and_read(
                    port, {"/ssmp/errors", "/ssmp/state", "/ssmp/torques"}
                )
                feeder.cancel()
                return got

            got = asyncio.run(feed_and_read())
            w.close()  # the run ends: the view ends by itself
            proc.wait(timeout=60)
            rest = proc.stdout.read()
        assert proc.returncode == 0
    finally:
        w.remove()
    state, errors, torques = got["/ssmp/state"], got["/ssmp/errors"], got["/ssmp/torques"]
    assert state["state"] == "RUNNING" and state["cycles"] >= 0
    k = round(errors["e_x_m"] / 0.001)
    assert errors["log_time"] == round((1.7e9 + k * 0.002) * 1e9)
    assert torques["tau1_Nm"] >= 0 and torques["saturated"] is False
    assert "live-view: {'records':" in rest


def test_sil_with_live_starts_and_ends_its_view(tmp_path):
    port = _free_port()
    args = ["sil", "--bus", "virtual", "--lockstep", "--duration", "1", "--out", str(tmp_path)]
    r = subprocess.run(
        ssmp_argv(*args, "--live", str(port)), env=ssmp_env(), capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert f"live-view: ws://127.0.0.1:{port}" in r.stdout
    assert "live-view: {'records': " in r.stdout


def test_the_foxglove_layout_shows_only_what_the_live_view_sends():
    """examples/foxglove_layout.json: the path, the errors, the torques and the loop
    state, every topic and field of it one that `ssmp_ctrl.runtime.live_view` logs."""
    import re
    from pathlib import Path

    from ssmp_ctrl.runtime.live_view import CHANNELS

    layout = json.loads(
        (Path(__file__).resolve().parents[1] / "examples" / "foxglove_layout.json").read_text()
    )
    panels = layout["configById"]
    text = json.dumps(panels)
    used = set(re.findall(r'"(/ssmp/[a-z_]+(?:\.[A-Za-z0-9_]+)?)"', text))
    sent_paths = {"/ssmp/path", "/ssmp/desired_path"}
    for ref in used:
        topic, _, fieldname = ref.partition(".")
        assert topic in CHANNELS or topic in sent_paths, ref
        if fieldname:
            assert fieldname in CHANNELS[topic]["properties"], ref
    assert {"/ssmp/errors.e_y_m", "/ssmp/torques.tau4_Nm", "/ssmp/state.state"} <= used
    assert set(panels["3D!path"]["topics"]) == sent_paths

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
