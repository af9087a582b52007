"""CiA 301 / CiA 402 behaviour of the emulated drive, checked with raw frames built from
the specifications (no canopen on the master side), and drivers.cia402 against a drive
built from a third-party EDS (canopen's own example `e35.eds`).

Raw frames: SDO expedited transfers (CiA 301 §7.2.4.3), NMT (0x000), SYNC (0x080),
heartbeat (0x700 + node, one byte: the NMT state), EMCY (0x080 + node: error code,
error register, 5 bytes), RPDO2 = controlword + target torque (0x300 + node), TPDO1 =
statusword + position + torque actual (0x180 + node). Lockstep plants (one step per
SYNC) where a test follows states; real-time plants where the drive's own clock
matters (heartbeat consumer, RPDO event timer).
"""

from __future__ import annotations

import dataclasses
import itertools
import struct
import sys
import tarfile
import time
import uuid
import warnings
from collections.abc import Iterator
from pathlib import Path

import can
import canopen
import pytest
from test_cia402 import assert_tracks_like_generic, sil, with_driver

from drivers.cia402 import Cia402Driver, DriveStartupError, EdsWarning, state_name
from hil_sim.node import start_plant_thread
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import DriveState

pytestmark = pytest.mark.slow  # CANopen drives emulated on buses, with their timers

NODE = 1  # the drive the tests look at
NODES = (1, 2, 3, 4)
MASTER = 0x7F  # the heartbeat producer of these tests: COB-ID 0x77F
ABORT_VALUE_RANGE, ABORT_BAD_COMMAND = 0x06090030, 0x05040001
# Real-time tests: the consumer time and RPDO event timer they set, long enough that a
# loaded machine (one master cycle took up to 30 ms here) does not trip them early.
HB_MS = 500


class RawMaster:
    """A CANopen master of raw frames on its own bus object (a third node on the bus)."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.seen: list[can.Message] = []  # everything received, in order

    def send(self, cob_id: int, data: bytes = b"") -> None:
        self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

    def recv_until(self, want, timeout_s: float = 2.0) -> can.Message:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is None:
                break
            self.seen.append(msg)
            if want(msg):
                return msg
        raise AssertionError("frame not received in time")

    def drain(self) -> None:
        while (msg := self.bus.recv(0)) is not None:
            self.seen.append(msg)

    def setup(self, index: int, sub: int, value: int, size: int) -> None:
        """The same SDO download to all four drives."""
        for node in NODES:
            assert self.download(index, sub, value, size, node) == 0

    def sdo(self, request: bytes, node: int = NODE) -> bytes:
        self.drain()
        self.send(0x600 + node, request)
        return bytes(self.recv_until(lambda m: m.arbitration_id == 0x580 + node).data)

    def upload(self, index: int, sub: int = 0, node: int = NODE) -> int:
        answer = self.sdo(struct.pack("<BHB4x", 0x40, index, sub), node)
        assert answer[0] & 0xE3 == 0x43, f"upload 0x{index:04X}:{sub}: {answer.hex()}"
        size = 4 - ((answer[0] >> 2) & 3)
        return int.from_bytes(answer[4 : 4 + size], "little", signed=False)

    def download(self, index: int, sub: int, value: int, size: int, node: int = NODE) -> int:
        """0 when confirmed, else the abort code."""
        cmd = 0x23 | ((4 - size) << 2)
        data = value.to_bytes(size, "little", signed=value < 0).ljust(4, b"\0")
        answer = self.sdo(struct.pack("<BHB", cmd, index, sub) + data, node)
        if answer[0] == 0x80:
            return int.from_bytes(answer[4:8], "little")
        assert answer[0] == 0x60 and answer[1:4] == struct.pack("<HB", index, sub)
        return 0

    def cycle(self, cw: int | None, torque: int = 0, heartbeat: bool = True) -> str:
        """One master cycle: heartbeat, RPDO (unless `cw` is None), SYNC; the state the
        drive's TPDO1 reports for that SYNC."""
        if heartbeat:
            self.send(0x700 + MASTER, bytes([0x05]))
            self.last_heartbeat_s = time.monotonic()
        if cw is not None:  # the same to all four drives
            for node in NODES:
                self.send(0x300 + node, struct.pack("<Hh", cw, torque))
        self.send(0x080)
        tpdo = self.recv_until(lambda m: m.arbitration_id == 0x180 + NODE)
        self.last_tpdo = struct.unpack("<Hih", bytes(tpdo.data))
        return state_name(self.last_tpdo[0])

    def enable(self, **kw) -> None:
        for cw in (0x06, 0x07, 0x0F):
            self.cycle(cw, **kw)
        assert self.cycle(0x0F, **kw) == "OPERATION ENABLED"

    def emcy(self, node: int = NODE) -> list[int]:
        """Error codes of the EMCY frames of `node` seen so far."""
        return [
            int.from_bytes(m.data[:2], "little")
            for m in self.seen
            if m.arbitration_id == 0x80 + node and len(m.data) == 8
        ]


@pytest.fixture(params=[True], ids=["lockstep"])
def drive(request) -> Iterator[tuple]:
    """Four emulated drives on a fresh channel (lockstep unless parametrised), and a raw
    master set up as `ssmp` would: mode 10 (CST), NMT PRE-OPERATIONAL."""
    lockstep = request.param
    channel = f"ssmp-test-{uuid.uuid4().hex}"
    pbus = can.Bus(interface="virtual", channel=channel)
    plant = start_plant_thread(with_driver("cia402"), pbus, lockstep=lockstep, idle_timeout_s=None)
    master = RawMaster(channel)
    try:
        master.recv_until(lambda m: m.arbitration_id == 0x700 + NODE)  # boot-up
        master.setup(0x6060, 0, 10, 1)
        yield plant, master
    finally:
        plant.stop(5.0)
        master.bus.shutdown()
        pbus.shutdown()


realtime = pytest.mark.parametrize("drive", [False], ids=["real-time"], indirect=True)


def _start(master: RawMaster) -> None:
    master.send(0x000, bytes([0x01, 0]))  # NMT start, all nodes
    master.recv_until(lambda m: m.arbitration_id == 0x700 + NODE and m.data[0] == 0x05)


# --- quick stop: 0x605A ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("option", "states"),
    [
        (0, ["SWITCH ON DISABLED"] * 3),  # disable drive function: at once
        (2, ["QUICK STOP ACTIVE", "SWITCH ON DISABLED", "SWITCH ON DISABLED"]),  # standing
        (5, ["QUICK STOP ACTIVE"] * 3),
        (6, ["QUICK STOP ACTIVE"] * 3),  # issue 12: fell to SWITCH ON DISABLED
        (7, ["QUICK STOP ACTIVE"] * 3),
    ],
)
def test_quick_stop_follows_0x605a(drive, option: int, states: list[str]) -> None:
    plant, master = drive
    master.setup(0x605A, 0, option, 2)
    _start(master)
    master.enable()
    seen = [master.cycle(0x0B) for _ in range(3)]  # quick stop held (CiA 402 transition 11)
    assert seen == states
    assert plant.node.motors[0].setpoint_Nm == 0.0
    if option >= 5:  # transition 16: enable operation resumes from QUICK STOP ACTIVE
        assert master.cycle(0x0F) == "OPERATION ENABLED"
    else:
        assert master.cycle(0x0F) == "SWITCH ON DISABLED"  # only shutdown leaves it
    if states[-1] == "SWITCH ON DISABLED":
        assert plant.node.motors[0].state == DriveState.DISABLED


@pytest.mark.parametrize("option", [3, 4, 2])
def test_quick_stop_while_moving_stops_the_motor_before_switch_on_disabled(
    drive, option: int
) -> None:
    """Options 1–4 leave QUICK STOP ACTIVE only once the motor stands: 3 and 4 brake at
    the torque limit (torque actual against the motion), 1 and 2 take the torque away."""
    plant, master = drive
    master.setup(0x605A, 0, option, 2)
    master.setup(0x6072, 0, 1000, 2)  # torque limit 100 % of rated
    _start(master)
    master.enable()
    for _ in range(250):  # 0.5 s at 10 N·m (1000 ‰ of 10 N·m) on all four: ~1.6 rad/s
        master.cycle(0x0F, 1000)
    speeds, torques, states = [], [], []
    for _ in range(600):
        states.append(master.cycle(0x0B))
        speeds.append(abs(plant.node.drives.drives[0]._motor_speed_rad_s()))
        torques.append(master.last_tpdo[2])
        if states[-1] != "QUICK STOP ACTIVE":
            break
    assert states[0] == "QUICK STOP ACTIVE" and speeds[0] > 1.0
    assert states[-1] == "SWITCH ON DISABLED"  # once the motor stands
    assert speeds[-1] < 0.1 < 1.0 < speeds[0]
    if option == 2:  # no brake: zero torque while the platform coasts to a stand
        assert all(abs(t) < 5 for t in torques[5:])
    else:  # at the torque limit, against the motion
        assert all(t == -1000 for t in torques[5:-2])


# --- loss of the master: 0x1016, 0x1401:5, 0x6007, 0x1003 ----------------------------------
@realtime
@pytest.mark.parametrize(
    ("option", "after"),
    [
        (0, "OPERATION ENABLED"),  # no action: EMCY only
        (1, "FAULT"),  # fault signal (through FAULT REACTION ACTIVE)
        (2, "SWITCH ON DISABLED"),  # disable voltage
        (3, "QUICK STOP ACTIVE"),  # quick stop (0x605A = 6: stays)
    ],
)
def test_heartbeat_consumer_timeout_sends_emcy_0x8130_and_reacts_per_0x6007(
    drive, option: int, after: str
) -> None:
    plant, master = drive
    assert master.download(0x1016, 1, (MASTER << 16) | HB_MS, 4) == 0
    assert master.download(0x6007, 0, option, 2) == 0
    assert master.download(0x605A, 0, 6, 2) == 0
    _start(master)
    master.enable()
    for _ in range(20):
        assert master.cycle(0x0F, 400) == "OPERATION ENABLED"
    master.recv_until(lambda m: m.arbitration_id == 0x80 + NODE, timeout_s=2.0)
    assert time.monotonic() - master.last_heartbeat_s > HB_MS / 1000  # not before its time
    assert set(master.emcy()) == {0x8130}
    states = [master.cycle(None, heartbeat=False) for _ in range(3)]  # SYNC only
    if after == "FAULT":  # the fault reaction may still be reported at the first SYNC
        states = states[1:] if states[0] == "FAULT REACTION ACTIVE" else states
    assert set(states) == {after}
    motor = plant.node.motors[0]
    time.sleep(0.05)  # the plant steps on (real time): the motor's torque lag settles
    assert master.cycle(None, heartbeat=False) == after
    if after == "OPERATION ENABLED":
        assert motor.setpoint_Nm == pytest.approx(4.0)
    else:
        assert motor.setpoint_Nm == 0.0 and abs(master.last_tpdo[2]) <= 1  # ‰
        if after != "QUICK STOP ACTIVE":
            assert motor.state == DriveState.DISABLED
    # 0x1003: the error, newest first; writing 0 to sub 0 clears it, anything else aborts
    assert master.upload(0x1003, 0) >= 1 and master.upload(0x1003, 1) == 0x8130
    assert master.download(0x1003, 0, 1, 1) == ABORT_VALUE_RANGE
    assert master.download(0x1003, 0, 0, 1) == 0
    assert master.upload(0x1003, 0) == 0


@realtime
def test_heartbeat_consumer_waits_for_the_first_heartbeat_and_ignores_other_nodes(drive) -> None:
    _plant, master = drive
    assert master.download(0x1016, 1, (MASTER << 16) | 30, 4) == 0
    _start(master)
    master.enable(heartbeat=False)  # monitoring starts with the first heartbeat (CiA 301)
    for _ in range(40):  # 0.2 s, heartbeats of node 0x7E only
        master.send(0x77E, b"\x05")
        assert master.cycle(0x0F, heartbeat=False) == "OPERATION ENABLED"
        time.sleep(0.005)
    assert master.emcy() == []


@realtime
def test_rpdo_event_timer_sends_emcy_0x8250_and_faults(drive) -> None:
    plant, master = drive
    assert master.download(0x1401, 5, HB_MS, 2) == 0
    _start(master)
    master.enable()
    master.cycle(0x0F, 400)
    master.recv_until(lambda m: m.arbitration_id == 0x80 + NODE, timeout_s=2.0)
    assert master.emcy() == [0x8250]
    states = [master.cycle(None) for _ in range(3)]
    assert states[1:] == ["FAULT", "FAULT"] and states[0] in ("FAULT REACTION ACTIVE", "FAULT")
    assert plant.node.motors[0].state == DriveState.DISABLED
    assert master.upload(0x603F) == 0x8250 and master.upload(0x1001) == 0x11


def test_fault_reaction_active_comes_before_fault(drive) -> None:
    plant, master = drive
    _start(master)
    master.enable()
    master.cycle(0x0F, 400)
    with plant.node._lock:
        plant.node.drives.drives[0].lost_master((0x8130, 0x11))
    assert [master.cycle(0x0F, 400) for _ in range(2)] == ["FAULT REACTION ACTIVE", "FAULT"]
    assert plant.node.motors[0].state == DriveState.DISABLED


# --- SDO ------------------------------------------------------------------------------------
def test_abort_of_a_bad_command_specifier_names_the_requests_index(drive) -> None:
    _plant, master = drive
    assert master.upload(0x1000) == 0x00020192  # a previous transfer of another index
    answer = master.sdo(struct.pack("<BHB4x", 0xE0, 0x6041, 0))  # ccs 7: no such command
    assert answer[0] == 0x80
    assert struct.unpack("<HBI", answer[1:8]) == (0x6041, 0, ABORT_BAD_COMMAND)


# --- drivers.cia402 -------------------------------------------------------------------------
def test_the_controller_produces_an_nmt_heartbeat_every_master_heartbeat_ms(monkeypatch) -> None:
    clock = [100.0]
    monkeypatch.setattr("drivers.cia402.time.monotonic", lambda: clock[0])
    sent: list[can.Message] = []

    class Sink:
        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            sent.append(msg)

    c = dataclasses.replace(Config().drives.cia402, master_node_id=0x55, master_heartbeat_ms=20)
    driver = Cia402Driver(with_driver("cia402", cia402=c), Sink())
    driver.use_eds_mapping()
    beats = []
    for _ in range(50):  # 5 ms cycles for 0.25 s
        sent.clear()
        driver.write((1.0, 1.0, 1.0, 1.0), True)
        beats += [(clock[0], bytes(m.data)) for m in sent if m.arbitration_id == 0x755]
        clock[0] += 0.005
    assert beats[0][0] == 100.0 and {b for _, b in beats} == {b"\x05"}  # OPERATIONAL
    gaps = [round(b[0] - a[0], 4) for a, b in itertools.pairwise(beats)]
    assert len(beats) >= 11 and set(gaps) <= {0.02, 0.025}  # every 20 ms, on a 5 ms cycle
    assert 0x755 in driver.cob_ids()


def test_master_node_id_of_a_drive_is_refused() -> None:
    c = dataclasses.replace(Config().drives.cia402, master_node_id=3)
    with pytest.raises(DriveStartupError, match="master_node_id = 3 is also a drive's node ID"):
        Cia402Driver(with_driver("cia402", cia402=c), can.Bus(interface="virtual", channel="x"))


def test_set_up_configures_loss_of_master_monitoring_and_logs_the_answers(tmp_path: Path) -> None:
    run = sil(with_driver("cia402"), tmp_path, duration_s=0.2)
    assert run.state == "STOPPED", run.message
    for d in run.plant.drives.drives:  # type: ignore[union-attr]
        assert d.value(0x1016, 1) == (127 << 16) | 50  # node 0x7F, 50 ms
        assert d.value(0x1401, 5) == 50
        assert d.value(0x6007) == 1
    rows = [line.split() for line in (tmp_path / "frames.log").read_text().splitlines()]
    ids = [(int(r[2].split("#")[0], 16), r[-1] if len(r) > 3 else "") for r in rows]
    answers = [i for i, (cid, _) in enumerate(ids) if 0x581 <= cid <= 0x584]
    assert len(answers) > 4 * 20  # every SDO answer of the set-up, from all four
    first_sync = next(i for i, (cid, _) in enumerate(ids) if cid == 0x080)
    assert answers[0] < first_sync  # logged before the loop started
    heartbeats = [i for i, (cid, _) in enumerate(ids) if cid == 0x77F]
    assert heartbeats and all(rows[i][2] == "77F#05" for i in heartbeats)


# --- a drive built from a third-party EDS ---------------------------------------------------
def third_party_eds(tmp_path: Path) -> Path:
    """canopen's example `examples/eds/e35.eds` from the canopen sdist of the installed
    version (`make install` downloads it into the venv; it is not in the wheel)."""
    sdist = Path(sys.prefix) / "third-party" / f"canopen-{canopen.__version__}.tar.gz"
    if not sdist.exists():
        pytest.skip(f"{sdist} missing: `make install` downloads canopen's sdist")
    with tarfile.open(sdist) as tar:
        member = tar.extractfile(f"canopen-{canopen.__version__}/examples/eds/e35.eds")
        assert member is not None
        path = tmp_path / "e35.eds"
        path.write_bytes(member.read())
    return path


def e35_config(eds: Path, **kw) -> Config:
    c = dataclasses.replace(
        Config().drives.cia402,
        eds=str(eds),
        rated_torque_Nm=10.0,  # e35: 0x6076 = 310 mN·m, 0x6072 = 1000 ‰
        max_torque_permille=32767,
        producer_heartbeat_ms=100,  # e35: 0x1017 = 0 (off)
        **kw,
    )
    return with_driver("cia402", cia402=c)


def test_a_drive_built_from_e35_eds_tracks_and_lacking_objects_are_said_once(
    tmp_path: Path,
) -> None:
    """e35.eds: a CiA 402 device (0x1000 = 0x20192, CST in 0x6502) without 0x1016,
    0x6007 and an RPDO event-timer sub-index (0x1401 has sub-indices 0–3)."""
    cfg = e35_config(third_party_eds(tmp_path), require_master_monitoring=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = sil(cfg, tmp_path / "run")
    assert run.state == "STOPPED", run.message
    assert_tracks_like_generic(run.summary)
    said = [str(w.message) for w in caught if issubclass(w.category, EdsWarning)]
    assert len(said) == 1, said
    assert (
        "no 0x1016 (consumer heartbeat time), no 0x1401:5 (RPDO event timer), no 0x6007"
        in (said[0])
    )


def test_a_drive_without_master_monitoring_is_refused_when_the_config_demands_it(
    tmp_path: Path,
) -> None:
    cfg = e35_config(third_party_eds(tmp_path))  # require_master_monitoring = true: default
    with pytest.raises(DriveStartupError, match="would not notice a dead controller"):
        sil(cfg, tmp_path / "run")
