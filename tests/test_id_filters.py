"""ID filters (`ControlLoop.filter_bus`, bus.filter_ids): with them, a foreign frame and
the echo of our own frame never get past the loop's drain (`ControlLoop._drain`) to the
echo check (`TxTap.is_echo`), the log, the counts and the decode (`ControlCycle.read`);
without them (`--no-id-filter`, bus.filter_ids = false) both do, as before.

Lockstep runs over udp_multicast on loopback (its own port: it echoes every frame to its
sender), the plant in a thread on a second udp bus, a third bus sending a foreign frame
(an ID no ssmp or drive frame uses) every 2 ms meanwhile. What `TxTap.is_echo` (called
while frames of ours may come back) or else `ControlCycle.read` is given is recorded.
(SocketCAN filters in the kernel: tests/socketcan/.)"""

from __future__ import annotations

import dataclasses
import threading

import can
import pytest

from hil_sim.node import start_plant_thread
from ssmp_ctrl.core.trajectory import make_trajectory
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import SsmpProtocol
from ssmp_ctrl.runtime.bus import UDP_GROUP, filters_in_interface, id_filters
from ssmp_ctrl.runtime.cycle import ControlCycle
from ssmp_ctrl.runtime.loop import TxTap
from ssmp_ctrl.runtime.session import run_controller
from tests.can_helpers import free_udp_port, spec_for, udp_bus, virtual_channel

FOREIGN_ID = 0x555


def _foreign(port: int, stop: threading.Event) -> None:
    bus = udp_bus(port)
    try:
        msg = can.Message(arbitration_id=FOREIGN_ID, data=b"\x01\x02", is_extended_id=False)
        while not stop.wait(0.002):
            bus.send(msg)
    finally:
        bus.shutdown()


def _run(tmp_path, monkeypatch, driver: str, filter_ids: bool, frame_set: str = "classic"):
    cfg = Config()
    fd = frame_set == "fd"
    cfg = dataclasses.replace(
        cfg,
        drives=dataclasses.replace(cfg.drives, driver=driver, frame_set=frame_set),
        bus=dataclasses.replace(cfg.bus, filter_ids=filter_ids, fd=fd),
    )
    spec = spec_for(0.5)
    port = free_udp_port()
    raw, plant_bus = (
        can.Bus(interface="udp_multicast", channel=UDP_GROUP, port=port, fd=fd) for _ in range(2)
    )
    received: list[can.Message] = []
    is_echo, read = TxTap.is_echo, ControlCycle.read

    def echo_recording(self, msg: can.Message) -> bool:
        received.append(msg)
        return is_echo(self, msg)

    def read_recording(self, msg: can.Message, now_s: float) -> None:
        if not received or received[-1] is not msg:  # not already seen by is_echo
            received.append(msg)
        read(self, msg, now_s)

    monkeypatch.setattr(TxTap, "is_echo", echo_recording)
    monkeypatch.setattr(ControlCycle, "read", read_recording)
    stop = threading.Event()
    foreign = threading.Thread(target=_foreign, args=(port, stop), daemon=True)
    plant = start_plant_thread(cfg, plant_bus, spec.initial_pose, True, idle_timeout_s=None)
    foreign.start()
    try:
        _, summary = run_controller(cfg, raw, make_trajectory("circle"), spec, tmp_path / "out")
    finally:
        stop.set()
        foreign.join(5.0)
        plant.stop(5.0)
        raw.shutdown()
        plant_bus.shutdown()
    return received, summary


def _sent_ids(cfg_driver: str, tmp_path) -> set[int]:
    """IDs the controller sent, from its own frame log (direction Tx)."""
    log = tmp_path / "out" / "frames.log"
    return {m.arbitration_id for m in can.LogReader(str(log)) if not m.is_rx}


@pytest.mark.slow
@pytest.mark.parametrize(
    ("driver", "frame_set"),
    [("generic", "classic"), ("cia402", "classic"), ("odrive", "classic"),
     ("generic", "packed"), ("generic", "fd")],
)  # fmt: skip
def test_a_foreign_frame_and_an_echo_do_not_reach_the_loop(
    tmp_path, monkeypatch, driver: str, frame_set: str
) -> None:
    received, summary = _run(tmp_path, monkeypatch, driver, True, frame_set)
    assert summary["final_state"] == "STOPPED", summary["stop_message"]
    assert summary["loop"]["id_filters"] > 0
    sent = _sent_ids(driver, tmp_path)
    assert sent and received
    ids = {m.arbitration_id for m in received}
    assert FOREIGN_ID not in ids
    assert not ids & sent, sorted(ids & sent)  # no echo of ours: none of our IDs read
    assert summary["loop"]["frames_unknown"] == 0


@pytest.mark.slow
def test_without_filters_the_loop_reads_both(tmp_path, monkeypatch) -> None:
    """The same run unfiltered: the foreign frames and the echoes do reach the reader (so
    the test above sees their absence, not a run without them). CiA 402: its SYNC,
    RPDOs and heartbeat are not among the IDs the loop drops as its own, so their echoes
    reach `TxTap.is_echo`, which drops them."""
    received, summary = _run(tmp_path, monkeypatch, "cia402", filter_ids=False)
    assert summary["final_state"] == "STOPPED", summary["stop_message"]
    assert summary["loop"]["id_filters"] == 0
    ids = {m.arbitration_id for m in received}
    assert FOREIGN_ID in ids
    assert ids & _sent_ids("cia402", tmp_path)  # our own frames, echoed by udp_multicast
    assert summary["loop"]["frames_unknown"] > 0


def test_software_buses_are_filtered_by_the_loop_not_by_python_can() -> None:
    """python-can filters `virtual` and `udp_multicast` in software, and its `recv(0)`
    then returns None at the first frame it drops (the drain would end early): the loop
    filters those itself; SocketCAN overrides `_apply_filters` (kernel filters)."""
    channel = virtual_channel()
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        assert not filters_in_interface(bus)
    finally:
        bus.shutdown()
    from can.interfaces.socketcan import SocketcanBus

    assert SocketcanBus._apply_filters is not can.BusABC._apply_filters


def test_the_filters_pass_what_the_loop_reads_and_nothing_else() -> None:
    """`id_filters` as python-can applies them (its software check, as on virtual)."""
    cfg = Config()
    p = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
    wanted = {c.frame_id for c in p.feedback} | {p.loc_pose.frame_id, p.estop.frame_id}
    channel = virtual_channel()
    rx = can.Bus(interface="virtual", channel=channel, can_filters=id_filters(wanted))
    tx = can.Bus(interface="virtual", channel=channel)
    try:
        for fid in sorted(wanted | {p.torque[0].frame_id, p.sync.frame_id, FOREIGN_ID}):
            tx.send(can.Message(arbitration_id=fid, data=b"\x00", is_extended_id=False))
        tx.send(can.Message(arbitration_id=p.feedback[0].frame_id, data=b"", is_extended_id=True))
        got = []
        while (msg := rx.recv(0.05)) is not None:
            got.append(msg)
    finally:
        rx.shutdown()
        tx.shutdown()
    assert sorted(m.arbitration_id for m in got) == sorted(wanted)  # no 29-bit look-alike
    assert not any(m.is_extended_id for m in got)


@pytest.mark.slow
def test_check_still_sees_foreign_traffic(capsys) -> None:
    """`ssmp check` wants to see foreign traffic: it sets no filters (bus.filter_ids is
    for run/sil), so a foreign frame during its listening window is reported."""
    from ssmp_ctrl.cli import main

    cfg = Config()
    channel = virtual_channel()
    plant_bus, other = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    plant = start_plant_thread(cfg, plant_bus, (0.0, 0.0, 0.0), False, idle_timeout_s=None)
    stop = threading.Event()

    def chatter() -> None:
        msg = can.Message(arbitration_id=FOREIGN_ID, data=b"\x01", is_extended_id=False)
        while not stop.wait(0.01):
            other.send(msg)

    t = threading.Thread(target=chatter, daemon=True)
    t.start()
    try:
        main(["check", "--bus", "virtual", "--channel", channel, "--listen", "0.5"])
    finally:
        stop.set()
        t.join(5.0)
        plant.stop()
        plant_bus.shutdown()
        other.shutdown()
    out = capsys.readouterr().out
    assert f"0x{FOREIGN_ID:03X}" in out, out
