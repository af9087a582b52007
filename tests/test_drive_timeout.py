"""The generic drives' command timeout (dbc/ssmp.dbc, SSMP_TorqueCmd): the drive model,
the SIL node in lockstep, and the driver's reset of a timed-out drive.

The real-time proof (controller SIGKILLed / SIGSTOPped, watched from a third node) is
tests/test_controller_death.py.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from can_helpers import lockstep_master, read_frames, run_in_process, spec_for, tx_frames

from hil_sim.motor import Motor, MotorParams
from hil_sim.node import PlantNode
from ssmp_ctrl.params import Config, Sil
from ssmp_ctrl.protocol.frames import (
    DriveFault,
    DriveState,
    SsmpProtocol,
    TorqueCommand,
    WheelFeedback,
)

DT = 0.002


def test_enabled_drive_times_out_to_zero_torque_and_a_fault() -> None:
    m = Motor(MotorParams(torque_lag_s=0.0, command_timeout_s=0.02))
    m.command(12.0, True)
    for _ in range(10):  # 10 periods = 20 ms: not yet beyond the timeout
        assert m.step(DT) == 12.0
    assert m.state == DriveState.ENABLED
    assert m.step(DT) == 0.0  # 22 ms without a command
    assert (m.state, m.fault, m.torque_Nm) == (DriveState.FAULT, DriveFault.COMMAND_TIMEOUT, 0.0)


def test_commands_feed_the_timeout() -> None:
    m = Motor(MotorParams(torque_lag_s=0.0, command_timeout_s=0.02))
    for _ in range(100):
        m.command(5.0, True)
        for _ in range(9):
            m.step(DT)
    assert m.state == DriveState.ENABLED and m.torque_Nm == 5.0


def test_skipped_time_counts() -> None:
    """A real-time plant that drops steps after a stall still ages the commands."""
    m = Motor(MotorParams(torque_lag_s=0.0, command_timeout_s=0.05))
    m.command(4.0, True)
    m.elapse(0.049)
    assert m.state == DriveState.ENABLED
    m.step(DT)
    assert m.fault == DriveFault.COMMAND_TIMEOUT


def test_disabled_drive_and_timeout_off_never_time_out() -> None:
    disabled = Motor(MotorParams(command_timeout_s=0.02))
    off = Motor(MotorParams(torque_lag_s=0.0, command_timeout_s=0.0))
    off.command(3.0, True)
    for _ in range(1000):
        disabled.step(DT)
        off.step(DT)
    assert disabled.state == DriveState.DISABLED and disabled.fault == DriveFault.NONE
    assert off.state == DriveState.ENABLED and off.torque_Nm == 3.0


def test_timeout_fault_ignores_enable_and_clears_on_disable() -> None:
    m = Motor(MotorParams(torque_lag_s=0.0, command_timeout_s=0.01))
    m.command(7.0, True)
    for _ in range(6):
        m.step(DT)
    assert m.fault == DriveFault.COMMAND_TIMEOUT
    m.command(7.0, True)  # a controller resuming after a stall: not re-enabled
    assert m.step(DT) == 0.0 and m.state == DriveState.FAULT
    m.command(0.0, False)  # the reset: Enable = 0
    assert (m.state, m.fault) == (DriveState.DISABLED, DriveFault.NONE)
    m.command(7.0, True)
    assert m.step(DT) == 7.0 and m.state == DriveState.ENABLED


def test_other_faults_are_not_cleared_by_disable() -> None:
    m = Motor(MotorParams(command_timeout_s=0.01))
    m.set_fault(DriveFault.OVERTEMP)
    m.command(0.0, False)
    assert (m.state, m.fault) == (DriveState.FAULT, DriveFault.OVERTEMP)


def test_timeout_applies_to_the_generic_drives_only() -> None:
    assert MotorParams.from_config(Config()).command_timeout_s == 0.05
    for driver in ("cia402", "odrive"):
        cfg = Config()
        cfg = dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, driver=driver))
        assert MotorParams.from_config(cfg).command_timeout_s == 0.0


@pytest.mark.slow
def test_lockstep_node_reports_the_timeout_in_its_feedback() -> None:
    """SYNCs go on, torque commands stop: the 11th period without one (22 ms > 20 ms)
    answers FAULT COMMAND_TIMEOUT with zero torque, on every wheel."""
    cfg = Config(sil=Sil(torque_lag_s=0.0, command_timeout_s=0.02))
    protocol = SsmpProtocol(cfg.frames, cfg.drives.node_ids)

    def answers_of(cycle: int):
        def done(frames) -> bool:
            return len({f.wheel for f in frames if is_answer(f)}) == 4

        def is_answer(f) -> bool:
            return isinstance(f, WheelFeedback) and f.counter == (cycle + 1) & 0xF

        got = sync(protocol.encode_sync(cycle), done)
        return {f.wheel: (f.drive_state, f.fault_code, f.torque_Nm) for f in got if is_answer(f)}

    with lockstep_master(cfg, protocol.decode) as (master, sync):
        for w in range(4):
            master.send(protocol.encode_torque(w, 10.0, True, 0))
        answers = [answers_of(c) for c in range(12)]
    enabled = (int(DriveState.ENABLED), int(DriveFault.NONE), 10.0)
    timed_out = (int(DriveState.FAULT), int(DriveFault.COMMAND_TIMEOUT), 0.0)
    assert all(a == {w: enabled for w in range(4)} for a in answers[:10])
    assert all(a == {w: timed_out for w in range(4)} for a in answers[10:])


class TimedOutDrives(PlantNode):
    """The SIL plant, its drives in FAULT COMMAND_TIMEOUT at power-on (a controller died
    before this one started)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        for m in self.motors:
            m.set_fault(DriveFault.COMMAND_TIMEOUT)


@pytest.mark.slow
def test_a_new_controller_resets_timed_out_drives_and_runs(tmp_path: Path) -> None:
    run = run_in_process(Config(), spec_for(0.5), tmp_path, node_cls=TimedOutDrives)
    assert run.result.state.name == "STOPPED", run.result.message
    cmds = tx_frames(read_frames(run.log), TorqueCommand)
    assert [c.enable for c in cmds[:4]] == [False] * 4  # the reset first
    assert all(c.enable for c in cmds[4:8])  # then enable
