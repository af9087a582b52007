"""drivers.cia402 against the SIL plant's emulated CiA 402 drives (hil_sim.cia402_drive).

Lockstep circles over `virtual` (plant in a thread) and `udp` (plant in another process)
are compared with the generic driver's run of the same circle; the emulated drive is
also brought up by canopen's own `BaseNode402`, an independent master. Every wait is
bounded. The helpers here serve tests/test_odrive.py too.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import socket
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import can
import canopen
import pytest

from drivers.cia402 import Cia402Driver, DriveStartupError, eds_path, next_controlword, state_name
from hil_sim.node import PlantNode, spawn_plant, start_plant_thread
from ssmp_ctrl.core.trajectory import make_trajectory, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import DriveFault, DriveState, StopReason
from ssmp_ctrl.runtime.bus import UDP_GROUP
from ssmp_ctrl.runtime.session import RunSpec, run_controller

pytestmark = pytest.mark.slow  # CANopen drives over buses

DURATION_S = 3.0  # of each lockstep circle
# Tracking figures of summary.json compared with the generic driver's: position errors
# within TOL_M, the largest torque (the start from rest) within TOL_NM. Measured
# differences: ≤ 3.6e-7 m over these 3 s, ≤ 3.1e-5 m over 5 s (`ssmp sil --lockstep`),
# torque identical; they come from the resolutions (CiA 402 velocity 1 increment/s =
# 1.5e-3 rad/s against the generic 1e-3 rad/s; ODrive float32 against 0.01 N·m).
TOL_M = 1e-4
TOL_NM = 0.05
FIGURES = ("rms_position_error_m", "final_position_error_m", "max_position_error_m")


def with_driver(driver: str, **drives: object) -> Config:
    cfg = Config()
    return dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, driver=driver, **drives))


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


@dataclasses.dataclass
class Run:
    summary: dict
    state: str
    reason: StopReason
    message: str
    wall_s: float
    plant: PlantNode | None  # in-process runs: the plant, its drives as they ended
    plant_exit: str | None


def sil(
    cfg: Config,
    out: Path,
    transport: str = "virtual",
    duration_s: float = DURATION_S,
    before: Callable[[PlantNode], None] | None = None,
    during: Callable[[PlantNode], None] | None = None,
    plant_cfg: Config | None = None,
) -> Run:
    """`ssmp sil --lockstep` in-process (run_controller + a plant), circle from the CLI's
    default start. `before(node)` runs before the controller starts, `during(node)` in a
    thread while it runs (virtual only)."""
    traj = make_trajectory("circle", None)
    spec = RunSpec("circle", None, duration_s, offset_start(traj), True)
    pcfg = plant_cfg or cfg
    t0 = time.monotonic()
    if transport == "virtual":
        channel = f"ssmp-test-{uuid.uuid4().hex}"
        pbus = can.Bus(interface="virtual", channel=channel)
        # the controller's bus first, so what the plant sends at power-on reaches it
        # (else whether the axes' first heartbeat is seen in cycle 0 or 1 is a race)
        bus = can.Bus(interface="virtual", channel=channel)
        plant = start_plant_thread(
            pcfg, pbus, spec.initial_pose, True, idle_timeout_s=None, grace_s=0.05
        )
        if before is not None:
            before(plant.node)
        helper = None
        if during is not None:
            helper = threading.Thread(target=during, args=(plant.node,), daemon=True)
            helper.start()
        ran = False
        try:
            result, summary = run_controller(cfg, bus, traj, spec, out)
            ran = True
        finally:
            stats = plant.join(5.0) if ran else None  # it ends once the drives are off
            stats = stats or plant.stop(5.0)
            bus.shutdown()
            pbus.shutdown()
            if helper is not None:
                helper.join(5.0)
        return Run(
            summary, result.state.name, result.reason, result.message,
            time.monotonic() - t0, plant.node, stats.exit_reason if stats else None,
        )  # fmt: skip
    kwargs = {"interface": "udp_multicast", "channel": UDP_GROUP, "port": free_udp_port()}
    proc = spawn_plant(
        pcfg, kwargs, spec.initial_pose, True, start_timeout_s=30.0, idle_timeout_s=10.0,
        grace_s=0.05,
    )  # fmt: skip
    try:
        assert proc.wait_ready(30.0), proc.join(1.0) or proc.error
        bus = can.Bus(**kwargs)  # type: ignore[arg-type]
        try:
            result, summary = run_controller(cfg, bus, traj, spec, out)
        finally:
            bus.shutdown()
        stats = proc.join(10.0)
    finally:
        proc.stop(5.0)
    assert proc.error is None, proc.error
    return Run(
        summary, result.state.name, result.reason, result.message, time.monotonic() - t0,
        None, stats.exit_reason if stats else None,
    )  # fmt: skip


@functools.cache
def generic_summary() -> dict:
    """The generic driver's lockstep circle: the figures the others must reproduce."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        run = sil(Config(), Path(tmp))
    assert run.state == "STOPPED", run.message
    return run.summary


def assert_tracks_like_generic(summary: dict) -> None:
    ref = generic_summary()
    for key in FIGURES:
        assert summary[key] == pytest.approx(ref[key], abs=TOL_M), key
    assert summary["max_abs_torque_Nm"] == pytest.approx(ref["max_abs_torque_Nm"], abs=TOL_NM)
    assert summary["duration_s"] == pytest.approx(ref["duration_s"])
    assert summary["loop"]["frames_rejected"] == 0
    assert summary["loop"]["frames_unknown"] == 0


def statuswords(log: Path, cob_id: int) -> list[int]:
    """Statusword (first two bytes) of every frame with `cob_id` in a candump log."""
    out = []
    for line in log.read_text().splitlines():
        frame = line.split()[2]
        cid, data = frame.split("#")
        if int(cid, 16) == cob_id and len(data) >= 4:
            out.append(int.from_bytes(bytes.fromhex(data[:4]), "little"))
    return out


# --- units, state machine ------------------------------------------------------------------
def test_state_machine_steps_follow_canopen_tables() -> None:
    assert state_name(0x0250) == "SWITCH ON DISABLED"
    assert state_name(0x0231) == "READY TO SWITCH ON"
    assert state_name(0x1237) == "OPERATION ENABLED"
    assert state_name(0x0218) == "FAULT"
    assert state_name(0x0217) == "QUICK STOP ACTIVE"
    assert next_controlword("SWITCH ON DISABLED", 0) == 0x06
    assert next_controlword("READY TO SWITCH ON", 0x06) == 0x07
    assert next_controlword("SWITCHED ON", 0x07) == 0x0F
    assert next_controlword("OPERATION ENABLED", 0x0F) == 0x0F
    assert next_controlword("FAULT", 0x00) == 0x80  # rising edge of bit 7
    assert next_controlword("FAULT", 0x80) == 0x00  # … and again two cycles later
    assert next_controlword("QUICK STOP ACTIVE", 0x02) == 0x00


def test_cob_ids_that_are_ssmp_frames_are_refused() -> None:
    cfg = with_driver("cia402", node_ids=(1, 2, 3, 0x20))  # TPDO1 of node 0x20 = 0x1A0
    with pytest.raises(DriveStartupError, match="0x1A0"):
        Cia402Driver(cfg, can.Bus(interface="virtual", channel="x"), {0x1A0: 8})


# --- the whole run -----------------------------------------------------------------------
@pytest.mark.parametrize("transport", ["virtual", "udp"])
def test_lockstep_circle_tracks_like_the_generic_driver(transport: str, tmp_path: Path) -> None:
    run = sil(with_driver("cia402"), tmp_path, transport)
    assert run.state == "STOPPED", run.message
    assert_tracks_like_generic(run.summary)
    # Start-up over PDOs, one transition per SYNC, then OPERATION ENABLED in CST (bit 12).
    sw = statuswords(tmp_path / "frames.log", 0x181)
    states = [state_name(s) for s in sw[:3]]
    assert states == ["READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"]
    assert sw[2] == 0x1237 and all(s == 0x1237 for s in sw[2:])
    if run.plant is not None:  # shutdown: power stage off on all four, nothing enabled
        drives = run.plant.drives.drives  # type: ignore[union-attr]
        assert [d.state for d in drives] == ["READY TO SWITCH ON"] * 4
        assert all(m.state == DriveState.DISABLED for m in run.plant.motors)
    else:
        assert run.plant_exit == "controller_stopped"


def test_drive_fault_while_running_stops_all_four_and_names_the_wheel(tmp_path: Path) -> None:
    def overcurrent_at_step_800(node: PlantNode) -> None:
        deadline = time.monotonic() + 20.0
        while node.stats.steps < 800 and time.monotonic() < deadline:
            time.sleep(0.001)
        node.inject_fault(2, DriveFault.OVERCURRENT)

    run = sil(with_driver("cia402"), tmp_path, during=overcurrent_at_step_800)
    assert (run.state, run.reason) == ("FAULT", StopReason.DRIVE_FAULT)
    # The EMCY (sent at once) or the next statusword (FAULT, at the next SYNC), whichever
    # the controller sees first; the drive is in FAULT either way.
    assert run.message.startswith("wheel 3 (node 3): "), run.message
    assert "EMCY Code 0x2310, Current (error register 0x03)" in run.message
    assert 1.5 < run.summary["duration_s"] < DURATION_S
    assert run.summary["events"][-1]["wheel"] == 3
    drives = run.plant.drives.drives  # type: ignore[union-attr]
    assert [d.state for d in drives] == ["READY TO SWITCH ON"] * 2 + ["FAULT", "READY TO SWITCH ON"]
    assert all(m.state != DriveState.ENABLED for m in run.plant.motors)  # type: ignore[union-attr]


def test_a_drive_stuck_before_operation_enabled_fails_start_up_in_bounded_time(
    tmp_path: Path,
) -> None:
    def no_main_power_on_wheel_2(node: PlantNode) -> None:
        node.drives.drives[1].dc_link_ok = False  # type: ignore[union-attr]

    run = sil(with_driver("cia402"), tmp_path, before=no_main_power_on_wheel_2)
    assert (run.state, run.reason) == ("FAULT", StopReason.DRIVE_FAULT)
    assert "drives not enabled within 2 s" in run.message
    assert "wheel 2 (node 2) did not reach OPERATION ENABLED: stuck in READY TO SWITCH ON" in (
        run.message
    )
    assert "wheel 1 (node 1) OPERATION ENABLED" in run.message
    assert run.wall_s < 20.0
    drives = run.plant.drives.drives  # type: ignore[union-attr]
    assert all(d.state != "OPERATION ENABLED" for d in drives)
    assert all(m.state != DriveState.ENABLED for m in run.plant.motors)  # type: ignore[union-attr]


def test_a_node_that_never_answers_fails_set_up_naming_it(tmp_path: Path) -> None:
    cfg = with_driver(
        "cia402",
        node_ids=(1, 2, 3, 5),
        cia402=dataclasses.replace(Config().drives.cia402, setup_timeout_s=1.0),
    )
    t0 = time.monotonic()
    with pytest.raises(DriveStartupError) as err:
        sil(cfg, tmp_path, plant_cfg=with_driver("cia402"))  # the plant has nodes 1–4
    assert time.monotonic() - t0 < 8.0
    assert str(err.value).startswith("node 5: SDO upload 0x1000 (device type): No SDO response")
    assert "no heartbeat seen" in str(err.value)


# --- the emulated drive alone ----------------------------------------------------------------
@pytest.fixture
def lone_plant():
    """The plant in real-time mode with four CiA 402 drives, as `ssmp plant --driver cia402`."""
    channel = f"ssmp-test-{uuid.uuid4().hex}"
    pbus = can.Bus(interface="virtual", channel=channel)
    master_bus = can.Bus(interface="virtual", channel=channel)
    plant = start_plant_thread(with_driver("cia402"), pbus, lockstep=False, idle_timeout_s=None)
    yield plant, master_bus
    plant.stop(5.0)
    master_bus.shutdown()
    pbus.shutdown()


def test_drives_boot_pre_operational_and_heartbeat_every_100_ms(lone_plant) -> None:
    _plant, bus = lone_plant
    seen: dict[int, list[float]] = {}
    t0 = time.monotonic()
    boot: dict[int, bytes] = {}
    while time.monotonic() - t0 < 0.55:
        msg = bus.recv(0.05)
        if msg is not None and 0x701 <= msg.arbitration_id <= 0x704:
            if msg.arbitration_id not in boot:
                boot[msg.arbitration_id] = bytes(msg.data)  # the boot-up message
                continue
            assert bytes(msg.data) == b"\x7f"  # PRE-OPERATIONAL
            seen.setdefault(msg.arbitration_id, []).append(msg.timestamp)
    assert boot == dict.fromkeys((0x701, 0x702, 0x703, 0x704), b"\x00")
    for stamps in seen.values():  # the median gap: one stall of a loaded machine aside
        gaps = sorted(b - a for a, b in itertools.pairwise(stamps))
        assert 3 <= len(stamps) <= 7 and 0.05 < gaps[len(gaps) // 2] < 0.2, stamps


def test_base_node_402_brings_the_emulated_drive_up_and_commands_torque(lone_plant) -> None:
    plant, bus = lone_plant
    network = canopen.Network(bus)
    network.connect()
    try:
        node = canopen.BaseNode402(1, str(eds_path()))
        network.add_node(node)
        node.nmt.state = "PRE-OPERATIONAL"
        assert node.sdo[0x1008].raw == "ssmp-ctrl SIL CiA 402 wheel drive"  # segmented upload
        assert node.sdo[0x1000].raw == 0x00020192  # expedited
        node.setup_402_state_machine()  # reads the PDO mapping by SDO
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        assert node.sdo[0x6061].raw == 10
        node.nmt.state = "OPERATIONAL"
        network.sync.start(0.005)
        node.rpdo[2].start(0.005)  # the controlword / target torque RPDO, synchronous
        node.state = "OPERATION ENABLED"
        assert plant.node.drives.drives[0].state == "OPERATION ENABLED"
        node.rpdo[2]["Target torque"].raw = 500  # ‰ of 10 N·m rated, gear 1: 5 N·m
        deadline = time.monotonic() + 3.0
        while node.tpdo_values.get(0x6077, 0) < 480 and time.monotonic() < deadline:
            node.tpdo[1].wait_for_reception(0.1)
        assert plant.node.motors[0].setpoint_Nm == pytest.approx(5.0)
        assert node.tpdo_values[0x6077] == pytest.approx(500, abs=20)  # torque actual
        node.state = "SWITCH ON DISABLED"
        assert plant.node.motors[0].state == DriveState.DISABLED
    finally:
        network.sync.stop()
        for pdo in node.rpdo.values():
            pdo.stop()
        network.disconnect()
