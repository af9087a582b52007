"""drivers.odrive against the SIL plant's emulated ODrive axes (hil_sim.odrive_axis).

The harness (`sil`, the generic driver's reference figures) is tests/test_cia402.py's.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import cantools
import odrive_can
import pytest
from test_cia402 import DURATION_S, assert_tracks_like_generic, sil, with_driver

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import odrive_dbc

from dbc import dbc_path
from drivers.cia402 import DriveStartupError
from drivers.odrive import OdriveDriver, OdriveProtocol
from hil_sim.node import PlantNode, start_plant_thread
from ssmp_ctrl.params import Config, load_config
from ssmp_ctrl.protocol.frames import DriveFault, DriveState, SsmpProtocol, StopReason

OFFICIAL = cantools.database.load_file(str(odrive_dbc.official_path()), strict=True)
OURS = cantools.database.load_file(str(dbc_path("odrive-cansimple.dbc")), strict=True)

pytestmark = pytest.mark.slow  # ODrive axes over buses


def _signal(s: cantools.database.Signal) -> tuple:
    return (
        s.name, s.start, s.length, s.byte_order, s.is_signed, s.is_float, s.scale, s.offset,
        s.minimum, s.maximum, s.unit, tuple(s.receivers),
        None if s.choices is None else {int(k): str(v) for k, v in s.choices.items()},
        s.is_multiplexer,
    )  # fmt: skip


def test_dbc_is_odrives_own_file_signal_by_signal() -> None:
    """Every message of dbc/odrive-cansimple.dbc is in odrive-can's
    odrive-cansimple-0.6.10.dbc (ODrive's file) with the same ID, name, DLC, senders,
    cycle time and signals (layout, signedness, float, scale, unit, value table)."""
    assert odrive_can.__version__ == "2.1.0"
    for m in OURS.messages:
        ref = OFFICIAL.get_message_by_frame_id(m.frame_id)
        assert (m.name, m.length, m.senders, m.cycle_time, m.is_extended_frame) == (
            ref.name, ref.length, ref.senders, ref.cycle_time, ref.is_extended_frame,
        ), m.name  # fmt: skip
        assert [_signal(s) for s in m.signals] == [_signal(s) for s in ref.signals], m.name
    # the list: DLC 1, unsigned floats, SENSORLESS_CONTROL, Get_Error/Reboot tables
    assert OURS.get_message_by_name("Axis0_Clear_Errors").length == 1
    assert OURS.get_message_by_name("Axis0_Reboot").length == 1
    floats = [s for m in OURS.messages for s in m.signals if s.is_float]
    assert floats and not any(s.is_signed for s in floats)
    hb = OURS.get_message_by_name("Axis1_Heartbeat").get_signal_by_name("Axis_State")
    assert hb.choices[5] == "SENSORLESS_CONTROL"
    err = OURS.get_message_by_name("Axis0_Get_Error").get_signal_by_name("Disarm_Reason")
    assert err.choices[0x1000000] == "WATCHDOG_TIMER_EXPIRED"
    action = OURS.get_message_by_name("Axis0_Reboot").get_signal_by_name("Action")
    assert action.choices[1] == "save_configuration"
    # up to date with its generator (compared parsed: another cantools may format it otherwise)
    rebuilt = cantools.database.load_string(odrive_dbc.build(), strict=True)
    assert [
        (m.name, m.comment, [(_signal(s), s.comment) for s in m.signals]) for m in OURS.messages
    ] == [
        (m.name, m.comment, [(_signal(s), s.comment) for s in m.signals]) for m in rebuilt.messages
    ]


def test_dbc_has_every_message_used_for_every_configured_node() -> None:
    p = OdriveProtocol()
    used = {c.cmd for c in p.codecs.values()} | {p.set_input_pos.frame_id}
    assert used == set(odrive_dbc.COMMANDS)
    configs = [Config()] + [load_config(f) for f in sorted(Path("examples").glob("*.toml"))]
    ids = {m.frame_id for m in OURS.messages}
    for cfg in configs:
        for n in cfg.drives.node_ids:
            assert {n << 5 | c for c in used} <= ids, n
    # the struct codecs agree with cantools on ODrive's own file
    msg = p.set_input_torque.message(3, 0.75)
    assert msg.arbitration_id == 3 << 5 | 0x0E
    assert OFFICIAL.decode_message(msg.arbitration_id, msg.data)["Input_Torque"] == 0.75
    hb = p.heartbeat.message(2, 0x1000, 8, 3, 1)
    decoded = OFFICIAL.decode_message(hb.arbitration_id, hb.data, decode_choices=False)
    assert decoded == {"Axis_Error": 0x1000, "Axis_State": 8, "Procedure_Result": 3,
                       "Trajectory_Done_Flag": 1}  # fmt: skip
    assert p.error_names(0x1000 | 0x1000000) == "CURRENT_LIMIT_VIOLATION|WATCHDOG_TIMER_EXPIRED"


def test_our_dbc_decodes_our_own_sil_log(tmp_path: Path) -> None:
    run = sil(with_driver("odrive"), tmp_path, duration_s=0.5)
    assert run.state == "STOPPED", run.message
    ssmp = cantools.database.load_file(str(dbc_path()), strict=True)
    unknown, odrive_frames = set(), 0
    ssmp_ids = {m.frame_id for m in ssmp.messages}
    for line in (tmp_path / "frames.log").read_text().splitlines():
        cid_s, data_s = line.split()[2].split("#")
        cid = int(cid_s, 16)
        if data_s.startswith("R"):
            continue
        data = bytes.fromhex(data_s)
        ours = cid >> 5 in (1, 2, 3, 4) and (cid not in ssmp_ids or len(data) == 8)
        db = OURS if ours else ssmp  # SSMP_Sync/SimStep share node 1's IDs (DLC 2 there)
        try:
            db.decode_message(cid, data)
        except KeyError:
            unknown.add(cid)
        odrive_frames += db is OURS
    assert not unknown and odrive_frames > 1000, (unknown, odrive_frames)


def test_ids_shared_with_ssmp_frames_of_the_same_dlc_are_refused() -> None:
    cfg = with_driver("odrive", node_ids=(16, 2, 3, 4))  # node 16's heartbeat = 0x201
    bus = can.Bus(interface="virtual", channel="x")
    with pytest.raises(DriveStartupError, match="0x201"):
        OdriveDriver(cfg, bus, {0x201: 8})
    OdriveDriver(with_driver("odrive"), bus, {0x020: 2, 0x021: 2})  # node 1: DLCs differ
    bus.shutdown()


@pytest.mark.parametrize("transport", ["virtual", "udp"])
def test_lockstep_circle_tracks_like_the_generic_driver(transport: str, tmp_path: Path) -> None:
    run = sil(with_driver("odrive"), tmp_path, transport)
    assert run.state == "STOPPED", run.message
    assert_tracks_like_generic(run.summary)
    states = []  # the axis state of node 2's heartbeats (0x041), as the controller got them
    for line in (tmp_path / "frames.log").read_text().splitlines():
        cid, data = line.split()[2].split("#")
        if cid == "041" and line.endswith(" R"):
            states.append(bytes.fromhex(data)[4])
    assert states[0] == 1 and 8 in states  # IDLE, then CLOSED_LOOP_CONTROL
    if run.plant is not None:  # shutdown: every axis IDLE, no power stage on
        axes = run.plant.drives.axes  # type: ignore[union-attr]
        assert [a.state for a in axes] == [1, 1, 1, 1]
        assert all(m.state == DriveState.DISABLED for m in run.plant.motors)
    else:
        assert run.plant_exit == "controller_stopped"


def test_axis_error_while_running_stops_all_four_and_names_the_wheel(tmp_path: Path) -> None:
    def overcurrent_at_step_800(node: PlantNode) -> None:
        deadline = time.monotonic() + 20.0
        while node.stats.steps < 800 and time.monotonic() < deadline:
            time.sleep(0.001)
        node.inject_fault(1, DriveFault.OVERCURRENT)

    run = sil(with_driver("odrive"), tmp_path, during=overcurrent_at_step_800)
    assert (run.state, run.reason) == ("FAULT", StopReason.DRIVE_FAULT)
    assert run.message == (
        "wheel 2 (node 2): axis error 0x00001000 (CURRENT_LIMIT_VIOLATION) in IDLE"
    ), run.message
    assert 1.5 < run.summary["duration_s"] < DURATION_S
    axes = run.plant.drives.axes  # type: ignore[union-attr]
    assert [a.state for a in axes] == [1, 1, 1, 1]
    assert all(m.state != DriveState.ENABLED for m in run.plant.motors)  # type: ignore[union-attr]


def test_an_axis_that_never_arms_fails_start_up_in_bounded_time(tmp_path: Path) -> None:
    def dc_bus_low_on_axis_4(node: PlantNode) -> None:
        node.drives.axes[3].dc_bus_low = True  # type: ignore[union-attr]

    run = sil(with_driver("odrive"), tmp_path, before=dc_bus_low_on_axis_4)
    assert (run.state, run.reason) == ("FAULT", StopReason.DRIVE_FAULT)
    assert "drives not enabled within 2 s" in run.message
    assert "wheel 1 (node 1) CLOSED_LOOP_CONTROL" in run.message
    wheel4 = run.message.split("wheel 4 (node 4) ")[1]
    # Clear_Errors clears it, the next CLOSED_LOOP_CONTROL request raises it again.
    assert "did not reach CLOSED_LOOP_CONTROL: stuck in IDLE for 2.00 s" in wheel4
    assert "DC_BUS_UNDER_VOLTAGE" in wheel4
    assert "procedure result DISARMED" in run.message
    assert run.wall_s < 20.0
    axes = run.plant.drives.axes  # type: ignore[union-attr]
    assert [a.state for a in axes] == [1, 1, 1, 1]
    assert all(m.state != DriveState.ENABLED for m in run.plant.motors)  # type: ignore[union-attr]


# --- the emulated axes alone, as `ssmp plant --driver odrive` ----------------------------------
@contextlib.contextmanager
def lone_axes(**odrive: object) -> Iterator[tuple[PlantNode, can.BusABC, can.BusABC]]:
    """The plant in real time with four emulated axes; a master's bus and an observer's."""
    cfg = with_driver("odrive", odrive=dataclasses.replace(Config().drives.odrive, **odrive))
    channel = f"ssmp-test-{uuid.uuid4().hex}"
    pbus, master, observer = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    plant = start_plant_thread(cfg, pbus, lockstep=False, idle_timeout_s=None)
    try:
        yield plant.node, master, observer
    finally:
        plant.stop(5.0)
        for b in (master, observer, pbus):
            b.shutdown()


def _frames(bus: can.BusABC, seconds: float) -> list[can.Message]:
    out, t_end = [], time.monotonic() + seconds
    while (left := t_end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is not None:
            out.append(msg)
    return out


def test_axes_alone_idle_at_odrive_default_rates() -> None:
    """IDLE, no error, heartbeat every 100 ms and encoder estimates every 10 ms."""
    p = OdriveProtocol()
    with lone_axes() as (_node, _master, observer):
        frames = [m for m in _frames(observer, 0.5) if m.arbitration_id >> 5 == 2]
    counts = collections.Counter(m.arbitration_id & 0x1F for m in frames)
    assert 3 <= counts[p.heartbeat.cmd] <= 7, counts  # loose: a loaded machine is slower
    assert counts[p.encoder.cmd] >= 4 * counts[p.heartbeat.cmd], counts
    beats = [p.heartbeat.codec.decode(m.data) for m in frames if m.arbitration_id == 0x41]
    assert all(b[:3] == (0, 1, 0) for b in beats)  # no error, IDLE, SUCCESS


def test_every_get_rtr_is_answered_with_the_dbc_layout() -> None:
    with lone_axes() as (_node, master, _observer):
        for m in OURS.messages:
            if m.frame_id >> 5 != 3 or m.senders != ["ODrive_Axis3"]:
                continue
            master.send(can.Message(arbitration_id=m.frame_id, is_remote_frame=True,
                                    is_extended_id=False))  # fmt: skip
            deadline = time.monotonic() + 1.0
            while (msg := master.recv(1.0)) is not None and time.monotonic() < deadline:
                if msg.arbitration_id == m.frame_id and not msg.is_remote_frame:
                    break
            assert msg is not None and msg.arbitration_id == m.frame_id, m.name
            assert len(msg.data) == m.length, m.name
            values = m.decode(msg.data, decode_choices=False)
            if m.name.endswith("Get_Version"):
                assert values["Protocol_Version"] == 2 and values["Fw_Version_Minor"] == 6
            if m.name.endswith("Get_Bus_Voltage_Current"):
                assert values["Bus_Voltage"] == 24.0


def _arm(master: can.BusABC, node: int, torque_Nm: float) -> None:
    p = OdriveProtocol()
    master.send(p.set_controller_mode.message(node, 1, 1))  # TORQUE_CONTROL, PASSTHROUGH
    master.send(p.set_axis_state.message(node, 8))  # CLOSED_LOOP_CONTROL
    master.send(p.set_input_torque.message(node, torque_Nm))


def _wait(pred, timeout_s: float = 2.0, keep_alive=None) -> bool:
    """Until `pred()`; `keep_alive()` (e.g. a frame to the node) every 5 ms meanwhile."""
    deadline = time.monotonic() + timeout_s
    while not pred() and time.monotonic() < deadline:
        if keep_alive is not None:
            keep_alive()
        time.sleep(0.005)
    return pred()


def test_watchdog_is_fed_by_every_frame_to_the_node_even_rtr_polls() -> None:
    """As ODrive's can_simple.cpp: watchdog_feed() on any frame addressed to the node.
    RTR polls alone keep an armed axis armed; when they stop, it disarms, not before."""
    p = OdriveProtocol()
    timeout_s = 0.1
    with lone_axes(watchdog_timeout_s=timeout_s) as (node, master, _observer):
        axis = node.drives.axes[1]  # type: ignore[union-attr]
        assert _wait(lambda: axis.error == 0x1000000)  # nobody spoke: it ran out in IDLE
        assert axis.state == 1 and axis.disarm_reason == 0  # IDLE: nothing was disarmed
        poll = can.Message(arbitration_id=2 << 5 | 0x17, is_remote_frame=True,
                           is_extended_id=False)  # Get_Bus_Voltage_Current  # fmt: skip
        master.send(p.clear_errors.message(2, 0))
        _arm(master, 2, 1.0)
        assert _wait(lambda: axis.state == 8, keep_alive=lambda: master.send(poll))
        t_end = time.monotonic() + 0.4
        while time.monotonic() < t_end:
            master.send(poll)
            time.sleep(0.01)
            assert (axis.state, axis.error) == (8, 0)  # on polls alone: still armed
        assert node.motors[1].target_Nm == 1.0
        master.send(poll)
        t_quiet = time.monotonic()
        assert _wait(lambda: axis.state == 1)
        assert time.monotonic() - t_quiet >= timeout_s - 0.005  # the last poll fed it
        assert axis.error == 0x1000000 and axis.disarm_reason == 0x1000000
        assert node.motors[1].target_Nm == 0.0 and node.motors[1].state == DriveState.DISABLED


def test_watchdog_stops_an_abandoned_axis_seen_from_a_third_node() -> None:
    """A master that goes silent mid-command (killed or frozen): the axes go IDLE with
    WATCHDOG_TIMER_EXPIRED and zero torque; an observer that only listens sees it in the
    heartbeat and in Get_Torques (torques_msg_rate_ms = 10) within 100 ms."""
    p = OdriveProtocol()
    with lone_axes(watchdog_timeout_s=0.05, heartbeat_msg_rate_ms=10, torques_msg_rate_ms=10) as (
        node,
        master,
        observer,
    ):
        axes = node.drives.axes  # type: ignore[union-attr]

        def command() -> None:  # a controller at 200 Hz; it re-arms an axis that left
            for a in axes:  # CLOSED_LOOP (this test thread stalled beyond the watchdog)
                if a.state != 8:
                    master.send(p.clear_errors.message(a.node_id, 0))
                    _arm(master, a.node_id, 0.5)
                else:
                    master.send(p.set_input_torque.message(a.node_id, 0.5))

        def armed_for(seconds: float) -> bool:  # every axis in CLOSED_LOOP throughout
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                command()
                if not all(a.state == 8 for a in axes):
                    return False
                time.sleep(0.005)
            return True

        for _ in range(5):  # a loaded machine's stall of this thread disarms them: again
            assert _wait(lambda: all(a.state == 8 for a in axes), keep_alive=command)
            if armed_for(0.3):
                break
        assert all(a.state == 8 for a in axes)
        last_cmd = time.time()  # python-can timestamps are epoch seconds
        while observer.recv(0) is not None:
            pass
        stopped: dict[int, float] = {}  # node: when idle, no error-free state, zero torque
        idle, zero = set(), set()
        for msg in _frames(observer, 0.2):
            n, cmd = msg.arbitration_id >> 5, msg.arbitration_id & 0x1F
            if cmd == p.heartbeat.cmd:
                error, state, _, _ = p.heartbeat.codec.decode(msg.data)
                if state == 1 and error & 0x1000000:
                    idle.add(n)
            elif cmd == p.torques.cmd:
                target, estimate = p.torques.codec.decode(msg.data)
                if target == 0.0 and abs(estimate) < 0.005:  # the current loop's lag: 1 %
                    zero.add(n)
            if n in idle and n in zero and n not in stopped:
                stopped[n] = msg.timestamp - last_cmd
    assert sorted(stopped) == [1, 2, 3, 4], (idle, zero)
    assert max(stopped.values()) < 0.1, stopped


def test_watchdog_in_lockstep_counts_steps() -> None:
    """Lockstep: steps * dt without a frame to the node (SSMP_Sync is not the axis's)."""
    cfg = with_driver("odrive", odrive=dataclasses.replace(
        Config().drives.odrive, watchdog_timeout_s=0.02))  # fmt: skip
    channel = f"ssmp-test-{uuid.uuid4().hex}"
    pbus, bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    plant = start_plant_thread(cfg, pbus, lockstep=True, idle_timeout_s=None)
    proto = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
    try:
        axis = plant.node.drives.axes[2]  # type: ignore[union-attr]
        _arm(bus, 3, 0.2)
        assert _wait(lambda: axis.state == 8)
        for k in range(10):  # 10 steps of 2 ms = 20 ms: not yet
            bus.send(proto.encode_sync(k))
            assert _wait(lambda k=k: plant.node.stats.steps >= k + 1)
        assert axis.state == 8
        bus.send(proto.encode_sync(10))
        assert _wait(lambda: axis.state == 1)
        assert axis.error == 0x1000000
    finally:
        plant.stop(5.0)
        bus.shutdown()
        pbus.shutdown()


# --- independent masters and devices: odrive-can's ODriveCAN and its mock ------------------------
def test_odrive_can_master_against_the_emulated_axis() -> None:
    """odrive-can's `ODriveCAN` (its own DBC, ODrive's file) drives an emulated axis: every
    getter answers, torque control arms, the watchdog disarms it once the master is
    silent, Get_Error names the reason, Clear_Errors clears it."""
    from odrive_can.odrive import DriveError, ODriveCAN

    async def master(bus: can.BusABC, node: PlantNode) -> dict:
        drv = ODriveCAN(axis_id=2, can_bus=bus)
        await asyncio.wait_for(drv.start(), 5.0)
        got = {name: await drv._request(name) for name in (
            "Get_Version", "Get_Error", "Get_Encoder_Estimates", "Get_Iq", "Get_Temperature",
            "Get_Bus_Voltage_Current", "Get_Torques", "Get_Powers",
        )}  # fmt: skip
        drv.clear_errors()
        drv.set_controller_mode("TORQUE_CONTROL", "PASSTHROUGH")
        await drv.set_axis_state("CLOSED_LOOP_CONTROL")
        for _ in range(20):  # 0.4 s of set-points, as a master does
            drv.set_input_torque(0.8)
            await asyncio.sleep(0.02)
        got["armed_target_Nm"] = node.motors[1].target_Nm
        drv.check_errors()  # no error while fed
        await asyncio.sleep(0.6)  # silent master: the 0.2 s watchdog runs out
        with pytest.raises(DriveError, match="WATCHDOG_TIMER_EXPIRED"):
            drv.check_errors()
        got["state_after"] = str(drv.axis_state)
        got["error_after"] = await drv._request("Get_Error")
        drv.clear_errors()
        await asyncio.sleep(0.1)
        got["cleared"] = drv._last_heartbeat.data["Axis_Error"]  # type: ignore[union-attr]
        drv.stop()
        return got

    with lone_axes(watchdog_timeout_s=0.2, heartbeat_msg_rate_ms=20) as (node, bus, _obs):
        got = asyncio.run(master(bus, node))
    v = got["Get_Version"]
    assert (v["Protocol_Version"], v["Fw_Version_Major"], v["Fw_Version_Minor"]) == (2, 0, 6)
    assert got["Get_Bus_Voltage_Current"]["Bus_Voltage"] == 24.0
    assert set(got["Get_Torques"]) == {"Torque_Target", "Torque_Estimate"}
    assert got["armed_target_Nm"] == pytest.approx(0.8 * Config().drives.gear_ratio)
    assert got["state_after"] == "IDLE"
    assert str(got["error_after"]["Disarm_Reason"]) == "WATCHDOG_TIMER_EXPIRED"
    assert str(got["cleared"]) == "NONE"


@contextlib.contextmanager
def odrive_can_mocks(nodes: tuple[int, ...]) -> Iterator[str]:
    """odrive-can's `ODriveCANMock` (one per node) on a virtual channel, in a thread."""
    from odrive_can.mock import ODriveCANMock

    channel = f"ssmp-test-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in nodes]
    loop = asyncio.new_event_loop()
    mocks = [ODriveCANMock(axis_id=n, can_bus=b) for n, b in zip(nodes, buses)]
    task: list[asyncio.Future] = []

    def run() -> None:
        asyncio.set_event_loop(loop)
        task.append(asyncio.gather(*(m.main() for m in mocks)))
        with contextlib.suppress(asyncio.CancelledError):
            loop.run_until_complete(task[0])

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield channel
    finally:
        loop.call_soon_threadsafe(lambda: task and task[0].cancel())
        thread.join(5.0)
        for m in mocks:
            m.notifier.stop()
        for b in buses:
            b.shutdown()


class _Counting:
    """A Sender that counts what it sends, by (node, cmd)."""

    def __init__(self, bus: can.BusABC):
        self.bus, self.sent = bus, collections.Counter()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        self.sent[msg.arbitration_id >> 5, msg.arbitration_id & 0x1F] += 1


def _drive(driver: OdriveDriver, bus: can.BusABC, step, seconds: float, until=None) -> float:
    """Call `step()` every 2 ms with the frames received handed to the driver."""
    t0 = time.monotonic()
    while (now := time.monotonic()) - t0 < seconds:
        while (msg := bus.recv(0)) is not None:
            driver.handle(msg, now - t0)
        if until is not None and until():
            break
        step()
        time.sleep(0.002)
    return time.monotonic() - t0


def test_driver_against_odrive_can_mock_requests_once_per_transition() -> None:
    """Our driver enabling, running and disabling four of odrive-can's mock axes (which
    take 0.5 s per state change): one Set_Controller_Mode and one Set_Axis_State per axis
    per transition, not one per cycle."""
    p = OdriveProtocol()
    nodes = (1, 2, 3, 4)
    odrive = dataclasses.replace(
        Config().drives.odrive, request_retry_s=2.0, transition_timeout_s=3.0,
        heartbeat_timeout_s=1.0,
    )  # fmt: skip
    cfg = with_driver("odrive", odrive=odrive)
    with odrive_can_mocks(nodes) as channel:
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            tx = _Counting(bus)
            driver = OdriveDriver(cfg, tx)
            enabling_s = _drive(driver, bus, driver.enable, 3.0, until=driver.ready)
            assert driver.ready(), driver.states()
            enabling = collections.Counter(tx.sent)
            tx.sent.clear()
            _drive(driver, bus, lambda: driver.write((1.0, 1.0, 1.0, 1.0), True), 0.6)
            running = collections.Counter(tx.sent)
            tx.sent.clear()
            idle = lambda: set(driver.states()) == {"IDLE"}  # noqa: E731
            _drive(driver, bus, driver.disable, 3.0, until=idle)
            stopping = collections.Counter(tx.sent)
        finally:
            bus.shutdown()
    assert 0.5 < enabling_s < 3.0
    for n in nodes:
        assert enabling[n, p.set_controller_mode.cmd] == 1, enabling
        assert enabling[n, p.set_axis_state.cmd] == 1, enabling
        assert running[n, p.set_axis_state.cmd] == running[n, p.set_controller_mode.cmd] == 0
        assert running[n, p.set_input_torque.cmd] > 50  # every cycle
        assert stopping[n, p.set_axis_state.cmd] == 1, stopping
    assert set(driver.states()) == {"IDLE"}


def test_driver_retries_a_request_the_axis_did_not_follow() -> None:
    """An axis that ignores Set_Axis_State gets it again every request_retry_s."""
    p = OdriveProtocol()
    cfg = with_driver("odrive", odrive=dataclasses.replace(
        Config().drives.odrive, request_retry_s=0.1, transition_timeout_s=5.0))  # fmt: skip
    channel = f"ssmp-test-{uuid.uuid4().hex}"
    bus, axis_bus = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    try:
        tx = _Counting(bus)
        driver = OdriveDriver(cfg, tx)
        beat = [p.heartbeat.message(n, 0, 1, 0, 0) for n in (1, 2, 3, 4)]  # IDLE for ever

        def step() -> None:
            for m in beat:
                axis_bus.send(m)
            driver.enable()

        _drive(driver, bus, step, 0.55)
    finally:
        bus.shutdown()
        axis_bus.shutdown()
    for n in (1, 2, 3, 4):  # at 0, 0.1, ..., 0.5 s: 6 (5 to 7 with this machine's jitter)
        assert 5 <= tx.sent[n, p.set_axis_state.cmd] <= 7, tx.sent
        assert tx.sent[n, p.set_input_torque.cmd] > 100


def test_run_refuses_odrive_without_the_axis_watchdog(tmp_path: Path) -> None:
    """CAN Simple cannot set the watchdog: `ssmp run` wants the config to state it."""
    from ssmp_ctrl.cli import main

    cfg = tmp_path / "robot.toml"
    cfg.write_text('i_have_estop = true\n[drives]\ndriver = "odrive"\n')
    proc = subprocess.run(
        [sys.executable, "-m", "ssmp_ctrl.cli", "run", "--config", str(cfg), "--bus", "virtual",
         "--out", str(tmp_path / "out")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "refusing to run without the axis watchdog" in lines[0]
    assert "axis.config.enable_watchdog" in lines[0]
    cfg.write_text(cfg.read_text() + "[drives.odrive]\nwatchdog_timeout_s = 0.003\n")
    with pytest.raises(DriveStartupError, match="shorter than two control periods"):
        from drivers.odrive import require_axis_watchdog

        require_axis_watchdog(load_config(cfg))
    assert callable(main)


# --- fault injection with --driver odrive (hil_sim.faults) ----------------------------------------
def test_every_plant_fault_kind_touches_the_axes_frames() -> None:
    """Each plant-side kind, aimed at wheel 2 where it takes a target, acts on node 2's
    Heartbeat / Get_Encoder_Estimates (not on the generic drives' IDs, unused here)."""
    from hil_sim.faults import KINDS, PLANT, FaultInjector, parse_fault

    cfg = with_driver("odrive")
    p, proto = OdriveProtocol(), SsmpProtocol(cfg.frames, cfg.drives.node_ids)
    for name, kind in KINDS.items():
        if kind.side != PLANT or name in ("estop", "flood", "loc-lost"):
            continue  # not of a drive's frames (the same with every driver)
        arg = {"delay": "5", "range": "30"}.get(name)
        args = ",".join(a for a in (arg, "w2" if kind.targets != "none" else None) if a)
        spec = parse_fault(f"{name}{':' + args if args else ''}@0")
        channel = f"test-{uuid.uuid4().hex[:12]}"
        raw, ctrl = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
        inj = FaultInjector(raw, [spec], cfg, lockstep=True)
        try:
            ctrl.send(proto.encode_sync(0))
            assert inj.recv(1.0) is not None  # the SYNC: lockstep time starts
            sent = [p.heartbeat.message(2, 0, 8, 0, 0), p.encoder.message(2, 1.0, 0.5)] * 2
            with contextlib.suppress(can.CanError):  # bus-error: the injected send error
                for m in [*sent, p.heartbeat.message(1, 0, 8, 0, 0)]:
                    inj.send(m)
        finally:
            raw.shutdown()
            ctrl.shutdown()
        assert inj.records[0].hits > 0, name


@pytest.mark.parametrize(
    ("spec", "state", "reason", "wheel", "says"),
    [
        ("silent:w2@0.5", "FAULT", "FEEDBACK_TIMEOUT", 2, "wheel 2 (node 2): last feedback"),
        ("drive-fault:w3,overtemp@0.5", "FAULT", "DRIVE_FAULT", 3, "MOTOR_OVER_TEMP"),
        ("range:w1@0.5", "FAULT", "BAD_FRAMES", 1, ""),
        ("flood:20@0.5", "STOPPED", "NONE", None, "completed"),  # foreign: not the axes' IDs
        ("freeze:w4@0.5", "STOPPED", "NONE", None, "completed"),  # the gap: no counter
    ],
)
def test_faults_act_with_the_odrive_driver(
    spec: str, state: str, reason: str, wheel: int | None, says: str, tmp_path: Path
) -> None:
    from ssmp_ctrl.reports.fault_matrix import Row, run_row

    row = Row(spec, (spec,), "", "", state, reason, wheel, None, duration_s=1.5)
    run = run_row(row, tmp_path, with_driver("odrive"))
    assert (run.state, run.reason, run.wheel) == (state, reason, wheel), run.message
    assert says in run.message and run.records[0].hits > 0
