"""`ssmp check`: against every SIL emulation (generic, CiA 402 on canopen's LocalNode,
ODrive), with a drive missing, with a colliding ID plan; what it sends, watched from a
third node, enables nothing."""

from __future__ import annotations

import dataclasses

import can
import pytest

from hil_sim.node import start_plant_thread
from ssmp_ctrl.cli import main
from ssmp_ctrl.params import Config, Drives, config_from_dict
from tests.can_helpers import virtual_channel

DRIVERS = ("generic", "cia402", "odrive")
IDENTITY = {
    "generic": "not reported (generic protocol)",
    "cia402": "device type 0x00020192 (CiA 402 drive)",
    "odrive": "firmware 0.6.10, hardware 4.4.58",
}


class Plant:
    """The SIL plant (real time) in a thread on a virtual channel, and a third node that
    records every frame the check sends."""

    def __init__(self, driver: str, node_ids=(1, 2, 3, 4)):
        self.cfg = Config(drives=Drives(driver=driver, node_ids=node_ids))
        self.channel = virtual_channel()

    def __enter__(self) -> Plant:
        self.plant_bus = can.Bus(interface="virtual", channel=self.channel)
        self.watch = can.Bus(interface="virtual", channel=self.channel)
        self.plant = start_plant_thread(self.cfg, self.plant_bus, (0.0, 0.0, 0.0), False,
                                        idle_timeout_s=None)  # fmt: skip
        return self

    def sent_by_check(self, ours: set[int]) -> list[can.Message]:
        """Frames on the bus that the plant does not send (those of the check)."""
        out = []
        while (msg := self.watch.recv(0.0)) is not None:
            if msg.is_remote_frame or msg.arbitration_id not in ours:
                out.append(msg)
        return out

    def __exit__(self, *exc) -> None:
        self.plant.stop()
        self.plant_bus.shutdown()
        self.watch.shutdown()


def _check(capsys, channel: str, driver: str, *extra: str) -> tuple[int, str]:
    rc = main(["check", "--bus", "virtual", "--channel", channel, "--driver", driver,
               "--listen", "1.0", *extra])  # fmt: skip
    return rc, capsys.readouterr().out


def _plant_ids(driver: str, nodes=(1, 2, 3, 4)) -> set[int]:
    """What the plant itself sends (so the rest is the check's)."""
    f = Config().frames
    ids = {f.loc_pose, f.loc_velocity, f.sim_step}
    if driver == "generic":
        ids |= {f.feedback_base + n for n in nodes}
    elif driver == "cia402":  # TPDOs, EMCY, SDO answers, heartbeats
        ids |= {b + n for n in nodes for b in (0x080, 0x180, 0x280, 0x580, 0x700)}
    else:  # every Get_* an axis answers
        ids |= {n << 5 | c for n in nodes for c in (0x01, 0x00, 0x03, 0x09, 0x1C)}
    return ids


@pytest.mark.parametrize("driver", DRIVERS)
def test_check_is_ready_against_the_sil_emulation(capsys, driver: str) -> None:
    with Plant(driver) as plant:
        rc, out = _check(capsys, plant.channel, driver)
        sent = plant.sent_by_check(_plant_ids(driver))
    print(out)
    assert rc == 0, out
    assert "READY: `ssmp run` can start" in out
    for n in (1, 2, 3, 4):
        line = next(ln for ln in out.splitlines() if ln.startswith(f"  wheel {n} node {n}: "))
        assert IDENTITY[driver] in line and "errors none" in line, line
        assert "heartbeat ?" not in line, line
    state = {"generic": "state DISABLED", "cia402": "NMT PRE-OPERATIONAL, SWITCH ON DISABLED",
             "odrive": "state IDLE"}[driver]  # fmt: skip
    assert out.count(state) == 4
    assert "localization: present" in out and "ID plan: no collisions" in out
    # enables nothing: RTRs (ODrive), SDO upload requests (CiA 402), or nothing at all
    if driver == "generic":
        assert sent == []
    elif driver == "odrive":
        assert sent and all(m.is_remote_frame for m in sent)
    else:
        assert sent and all(0x601 <= m.arbitration_id <= 0x604 for m in sent)
        # CiA 301: 0x40 initiate upload (0x60/0x70 upload segment) — never a download
        assert all(m.data[0] in (0x40, 0x60, 0x70) for m in sent), sent


@pytest.mark.parametrize("driver", DRIVERS)
def test_a_missing_drive_is_named_and_not_ready(capsys, tmp_path, driver: str) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text(f'[drives]\ndriver = "{driver}"\nnode_ids = [1, 2, 3, 5]\n')
    with Plant(driver) as plant:  # drives 1-4 on the bus, the config wants 5 for wheel 4
        rc, out = _check(capsys, plant.channel, driver, "--config", str(cfg))
    print(out)
    assert rc == 1
    assert "  wheel 4 node 5: MISSING" in out
    assert out.count("MISSING") == 1
    assert "NOT READY:" in out and "wheel 4 (node 5):" in out


def test_no_plant_at_all(capsys) -> None:
    rc, out = _check(capsys, virtual_channel(), "odrive")
    assert rc == 1 and out.count("MISSING") == 4
    assert "localization: absent" in out


def test_a_colliding_id_plan_is_not_ready(capsys, tmp_path) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text("[frames]\nsync = 0x020\nsim_step = 0x021\n")
    plant_cfg = config_from_dict({"drives": {"driver": "odrive"}})
    with Plant("odrive") as plant:
        assert dataclasses.asdict(plant.cfg.drives) == dataclasses.asdict(plant_cfg.drives)
        rc, out = _check(capsys, plant.channel, "odrive", "--config", str(cfg))
    assert rc == 1
    assert "ID plan: SSMP_Sync (0x020, frames.sync) collides with ODrive node 1 Get_Version" in out


def test_another_controller_on_the_bus_is_not_ready(capsys) -> None:
    """A controller already running (its SSMP_CtrlHeartbeat and SYNC on the bus)."""
    from ssmp_ctrl.protocol.frames import SsmpProtocol

    with Plant("generic") as plant:
        other = can.Bus(interface="virtual", channel=plant.channel)
        p = SsmpProtocol()
        tasks = [other.send_periodic(p.encode_heartbeat(2, 0), 0.1),
                 other.send_periodic(p.encode_sync(0), 0.01)]  # fmt: skip
        try:
            rc, out = _check(capsys, plant.channel, "generic")
        finally:
            for t in tasks:
                t.stop()
            other.shutdown()
    assert rc == 1
    assert "another controller is driving this bus (" in out and "SSMP_CtrlHeartbeat" in out


def test_another_cia402_controller_heartbeat_is_not_ready(capsys) -> None:
    """A CANopen master already on the bus: its heartbeat at 0x700 + master_node_id."""
    with Plant("cia402") as plant:
        other = can.Bus(interface="virtual", channel=plant.channel)
        beat = can.Message(arbitration_id=0x77F, data=[0x05], is_extended_id=False)
        task = other.send_periodic(beat, 0.01)
        try:
            rc, out = _check(capsys, plant.channel, "cia402")
        finally:
            task.stop()
            other.shutdown()
    assert rc == 1
    assert "another controller is driving this bus (" in out
    assert "CANopen controller heartbeat" in out
