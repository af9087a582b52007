"""The loop's stop paths, in one process over `virtual`: whatever ends a run, the last
frames are zero torque with the drives disabled, and the exit code, final state and
stop reason say what happened. Lockstep runs are exact (cycle numbers are asserted);
real-time runs assert outcomes only, never speed."""

from __future__ import annotations

import os
import signal

import can
import pytest
from can_helpers import (
    FakeDrives,
    assert_ends_disabled,
    heartbeats,
    hooked_node,
    read_summary,
    run_in_process,
    spec_for,
    virtual_channel,
)

from ssmp_ctrl.cli import main
from ssmp_ctrl.core.controller import Controller
from ssmp_ctrl.params import Config, Drives, Sil
from ssmp_ctrl.protocol.frames import (
    ControllerState,
    DriveFault,
    DriveState,
    EStop,
    Heartbeat,
    SsmpProtocol,
    StopReason,
    Sync,
)
from ssmp_ctrl.runtime.loop import LoopStats
from ssmp_ctrl.runtime.session import EXIT_ESTOP, EXIT_FAULT, exit_code

pytestmark = pytest.mark.slow  # the loop's stop paths over buses, some in real time

NODES = (11, 12, 13, 14)


def _stopping_index(rows) -> int:
    """Index in the log of the STOPPING heartbeat."""
    return next(
        i
        for i, r in enumerate(rows)
        if not r.msg.is_rx
        and isinstance(r.frame, Heartbeat)
        and r.frame.state == ControllerState.STOPPING
    )


def _final_heartbeat(rows, state: ControllerState, reason: StopReason) -> None:
    hb = heartbeats(rows)
    assert (hb[-1].state, hb[-1].fault_code) == (state, reason)
    assert ControllerState.STOPPING in [h.state for h in hb]


def _check_summary(run, state: str, reason: str) -> dict:
    s = read_summary(run.out)
    assert (s["final_state"], s["stop_reason"]) == (state, reason), s["stop_message"]
    assert s["stop_message"] == run.result.message
    assert s["events"][-1]["kind"] == state
    return s


# --- an exception in the controller --------------------------------------------------------
def test_exception_in_controller_step_stops_safely(tmp_path, monkeypatch) -> None:
    n = 100  # the 100th RUNNING cycle raises
    calls = []
    original = Controller.step

    def step(self, m, t, dt):
        calls.append(t)
        if len(calls) == n:
            raise RuntimeError("injected")
        return original(self, m, t, dt)

    monkeypatch.setattr(Controller, "step", step)
    run = run_in_process(Config(), spec_for(5.0), tmp_path)
    assert len(calls) == n
    assert run.result.state == ControllerState.FAULT
    assert run.result.reason == StopReason.EXCEPTION
    assert exit_code(run.result) == EXIT_FAULT == 1
    # RUNNING starts at cycle 1 in lockstep (the drives answer the first SYNC enabled)
    assert run.result.message == f"exception in cycle {n}: RuntimeError: injected"
    assert len(run.result.series) == n - 1
    _check_summary(run, "FAULT", "EXCEPTION")
    rows = assert_ends_disabled(run.log)
    _final_heartbeat(rows, ControllerState.FAULT, StopReason.EXCEPTION)
    enabled = [r.frame for r in rows if getattr(r.frame, "enable", False) and not r.msg.is_rx]
    assert any(f.torque_Nm != 0 for f in enabled)  # it was driving before
    assert run.plant is not None and run.plant.stats is not None
    assert run.plant.stats.state.eta[0] != 0.0


# --- the plant gone silent -----------------------------------------------------------------
def _stop_plant_after(steps: int):
    def hook(node) -> None:
        if node.stats.steps == steps:
            node.plant_thread.stop_event.set()  # answers this SYNC, then the thread ends

    return hooked_node(hook)


def test_lockstep_plant_gone_silent_times_out(tmp_path) -> None:
    run = run_in_process(Config(), spec_for(5.0), tmp_path, node_cls=_stop_plant_after(300))
    assert run.result.state == ControllerState.FAULT
    assert run.result.reason == StopReason.FEEDBACK_TIMEOUT
    assert exit_code(run.result) == 1
    msg = run.result.message
    assert msg.startswith("lockstep: no answer to SYNC 300 within 1 s: missing ")
    for name in ("wheel 1 (node 1) feedback", "wheel 4 (node 4) feedback", "SSMP_LocPose"):
        assert name in msg
    assert f"(counter {301 & 0xF})" in msg
    assert len(run.result.series) == 300 - 1 + 1  # cycles 1..300 computed
    _check_summary(run, "FAULT", "FEEDBACK_TIMEOUT")
    rows = assert_ends_disabled(run.log)
    _final_heartbeat(rows, ControllerState.FAULT, StopReason.FEEDBACK_TIMEOUT)
    assert run.plant is not None and run.plant.stats.steps == 300


def test_realtime_plant_gone_silent_trips_the_feedback_watchdog(tmp_path) -> None:
    """The plant stops after 0.5 s of a 30 s run: the only possible end is the 20 ms
    feedback watchdog (on a loaded machine it may trip earlier, for the same reason).
    The drives' own command timeout is off: a controller stall must not end it first."""
    cfg = Config(sil=Sil(command_timeout_s=0.0))
    run = run_in_process(
        cfg, spec_for(30.0, lockstep=False), tmp_path, node_cls=_stop_plant_after(250)
    )
    assert run.result.state == ControllerState.FAULT
    assert run.result.reason == StopReason.FEEDBACK_TIMEOUT, run.result.message
    assert exit_code(run.result) == 1
    assert "last feedback" in run.result.message and "(limit 20 ms)" in run.result.message
    s = _check_summary(run, "FAULT", "FEEDBACK_TIMEOUT")
    assert s["loop"]["lockstep"] is False and s["loop"]["cycles"] > 0
    rows = assert_ends_disabled(run.log)
    _final_heartbeat(rows, ControllerState.FAULT, StopReason.FEEDBACK_TIMEOUT)


# --- a drive fault -------------------------------------------------------------------------
def test_drive_fault_mid_run_stops_naming_the_wheel(tmp_path) -> None:
    def hook(node) -> None:
        if node.stats.steps == 150:
            node.inject_fault(1, DriveFault.OVERTEMP)

    run = run_in_process(Config(), spec_for(5.0), tmp_path, node_cls=hooked_node(hook))
    assert (run.result.state, run.result.reason) == (ControllerState.FAULT, StopReason.DRIVE_FAULT)
    assert run.result.message == "wheel 2 (node 2): drive reports FAULT (OVERTEMP)"
    assert len(run.result.series) == 149  # cycle 150 reads the FAULT and stops
    s = _check_summary(run, "FAULT", "DRIVE_FAULT")
    assert s["events"][-1]["wheel"] == 2
    assert_ends_disabled(run.log)


# --- drives that never enable --------------------------------------------------------------
def test_drives_that_never_enable_fail_startup_naming_them(tmp_path) -> None:
    """Lockstep: a peer answers every SYNC, wheel 3 ENABLED, the others DISABLED."""
    timeout_s = 0.1
    cfg = Config(drives=Drives(node_ids=NODES, enable_timeout_s=timeout_s))
    channel = virtual_channel()
    states = [DriveState.DISABLED, DriveState.DISABLED, DriveState.ENABLED, DriveState.DISABLED]
    fake = FakeDrives(channel, cfg, states, lockstep=True)
    run = run_in_process(
        cfg, spec_for(5.0), tmp_path, node_cls=None, channel=channel, peer=lambda _: fake
    )
    assert (run.result.state, run.result.reason) == (ControllerState.FAULT, StopReason.DRIVE_FAULT)
    assert exit_code(run.result) == 1
    assert run.result.message == (
        "drives not enabled within 0.1 s: wheel 1 (node 11) DISABLED, wheel 2 (node 12) "
        "DISABLED, wheel 3 (node 13) ENABLED, wheel 4 (node 14) DISABLED"
    )
    assert len(run.result.series) == 0  # never RUNNING
    protocol = SsmpProtocol(cfg.frames, NODES)
    rows = assert_ends_disabled(run.log, protocol)
    assert ControllerState.RUNNING not in [h.state for h in heartbeats(rows)]
    _final_heartbeat(rows, ControllerState.FAULT, StopReason.DRIVE_FAULT)
    # it gave up after enable_timeout_s of cycles (lockstep: cycles · period), not later
    stopping = _stopping_index(rows)
    enabling_syncs = [r.frame for r in rows[:stopping] if isinstance(r.frame, Sync)]
    rate = cfg.controller.rate_hz
    assert timeout_s * rate <= len(enabling_syncs) <= timeout_s * rate + 1
    # while ENABLING it asked for enable with zero torque; nothing was left enabled
    for w in range(4):
        cmds = fake.commands[w]
        assert cmds and all(c.torque_Nm == 0.0 for c in cmds)
        assert not cmds[-1].enable
    _check_summary(run, "FAULT", "DRIVE_FAULT")


def test_realtime_drive_never_answering_fails_startup_naming_it(tmp_path) -> None:
    timeout_s = 0.2
    cfg = Config(drives=Drives(node_ids=NODES, enable_timeout_s=timeout_s))
    channel = virtual_channel()
    states = [DriveState.ENABLED, DriveState.ENABLED, DriveState.DISABLED, None]
    fake = FakeDrives(channel, cfg, states, lockstep=False)
    run = run_in_process(
        cfg,
        spec_for(5.0, lockstep=False),
        tmp_path,
        node_cls=None,
        channel=channel,
        peer=lambda _: fake,
    )
    assert (run.result.state, run.result.reason) == (ControllerState.FAULT, StopReason.DRIVE_FAULT)
    assert run.result.message.startswith("drives not enabled within 0.2 s: ")
    assert "wheel 3 (node 13) DISABLED" in run.result.message
    assert "wheel 4 (node 14) no feedback" in run.result.message
    assert "wheel 1 (node 11) ENABLED" in run.result.message
    protocol = SsmpProtocol(cfg.frames, NODES)
    rows = assert_ends_disabled(run.log, protocol)
    # cycle indices are on the deadline grid (skipped deadlines count): the last
    # ENABLING cycle is within the time-out, the stop comes at the first one past it
    stopping = _stopping_index(rows)
    syncs = [r.frame.cycle for r in rows if isinstance(r.frame, Sync)]
    before = [r.frame.cycle for r in rows[:stopping] if isinstance(r.frame, Sync)]
    rate = cfg.controller.rate_hz
    assert before[-1] <= timeout_s * rate < syncs[len(before)]
    for w in range(4):
        assert fake.commands[w] and not fake.commands[w][-1].enable
        assert all(c.torque_Nm == 0.0 for c in fake.commands[w])


def test_a_booting_drive_is_reported_as_booting(tmp_path) -> None:
    cfg = Config(drives=Drives(node_ids=NODES, enable_timeout_s=0.02))
    channel = virtual_channel()
    fake = FakeDrives(channel, cfg, [DriveState.BOOTING] * 4, lockstep=True)
    run = run_in_process(
        cfg, spec_for(1.0), tmp_path, node_cls=None, channel=channel, peer=lambda _: fake
    )
    assert run.result.reason == StopReason.DRIVE_FAULT
    assert "wheel 1 (node 11) BOOTING" in run.result.message


# --- the E-stop ----------------------------------------------------------------------------
def test_estop_frame_latches_estop_exit_code_3(tmp_path, monkeypatch, capsys) -> None:
    """`ssmp sil` (in-process, virtual, lockstep); an E-stop button on the bus presses
    once during the plant's 200th step: ESTOP, exit 3, the drives disabled."""
    from hil_sim.node import PlantNode

    channel = virtual_channel()
    button = can.Bus(interface="virtual", channel=channel)
    protocol = SsmpProtocol()
    original = PlantNode.step

    def step(self) -> None:
        original(self)
        if self.stats.steps == 200:
            button.send(protocol.encode_estop(True, 0))

    monkeypatch.setattr(PlantNode, "step", step)
    out = tmp_path / "out"
    try:
        code = main(
            [
                *("sil", "--bus", "virtual", "--channel", channel, "--lockstep"),
                *("--duration", "5", "--out", str(out)),
            ]
        )
    finally:
        button.shutdown()
    printed = capsys.readouterr().out
    assert code == EXIT_ESTOP == 3
    assert "ESTOP: E-stop frame received" in printed
    s = read_summary(out)
    assert (s["final_state"], s["stop_reason"]) == ("ESTOP", "ESTOP")
    assert s["cycles"] == 199  # the cycle that reads the frame stops: RUNNING cycles 1..199
    rows = assert_ends_disabled(out / "frames.log")
    _final_heartbeat(rows, ControllerState.ESTOP, StopReason.ESTOP)
    estops = [r for r in rows if isinstance(r.frame, EStop)]
    assert len(estops) == 1 and estops[0].msg.is_rx and estops[0].frame.active


# --- statistics ----------------------------------------------------------------------------
def test_loop_stats_percentiles_are_ordered_and_in_microseconds() -> None:
    stats = LoopStats()
    for i in range(1000):
        stats.lateness_s.append(i * 1e-6)
        stats.compute_s.append((1000 - i) * 1e-6)
    d = stats.as_dict()
    for key in ("lateness_us", "compute_us"):
        p = d[key]
        assert p["p50"] <= p["p99"] <= p["max"]
    assert d["lateness_us"]["max"] == pytest.approx(999.0)
    assert d["lateness_us"]["p50"] == pytest.approx(500.0)
    assert d["compute_us"]["max"] == pytest.approx(1000.0)
    empty = LoopStats().as_dict()  # lockstep: no clock, no percentiles
    assert empty["lateness_us"] == {"p50": None, "p99": None, "max": None}


def test_signal_request_stops_cleanly_in_process(tmp_path) -> None:
    """A stop request (what the SIGINT/SIGTERM handler calls) at cycle 50 of a
    lockstep run: STOPPED, reason SIGNAL, exit code 130, the drives disabled."""

    def hook(node) -> None:
        # only once the run's handler is in place (the default one would end pytest)
        if node.stats.steps == 50 and signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
            os.kill(os.getpid(), signal.SIGTERM)

    run = run_in_process(Config(), spec_for(5.0), tmp_path, node_cls=hooked_node(hook))
    assert (run.result.state, run.result.reason) == (ControllerState.STOPPED, StopReason.SIGNAL)
    assert run.result.message == "stopped by SIGTERM"
    assert exit_code(run.result) == 130
    rows = assert_ends_disabled(run.log)
    _final_heartbeat(rows, ControllerState.STOPPED, StopReason.SIGNAL)
    assert 0 < len(run.result.series) < 2500


def _lockstep_loop(cfg: Config, channel: str):
    """A controller (ControlLoop over `virtual`) and a lockstep plant thread on `channel`."""
    from hil_sim.node import start_plant_thread
    from ssmp_ctrl.core.trajectory import make_trajectory, offset_start
    from ssmp_ctrl.runtime.cycle import ControlCycle
    from ssmp_ctrl.runtime.loop import ControlLoop, TxTap
    from ssmp_ctrl.runtime.session import make_driver

    traj = make_trajectory("circle")
    bus = can.Bus(interface="virtual", channel=channel)
    plant = start_plant_thread(
        cfg, can.Bus(interface="virtual", channel=channel), offset_start(traj), True,
        shutdown_bus=True, idle_timeout_s=None,
    )  # fmt: skip
    protocol = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
    tap = TxTap(bus, None)
    driver = make_driver(cfg, tap, protocol)
    cycle = ControlCycle(cfg, protocol, driver, traj, offset_start(traj))
    loop = ControlLoop(cfg, bus, tap, protocol, driver, cycle, 0.5, lockstep=True)
    return loop, bus, plant


def test_stepping_the_loop_computes_what_run_computes() -> None:
    """`begin` + `step` until a Stop (the public single-cycle entry point) gives the very
    time series `run` gives on the same lockstep plant, and the same stop."""
    cfg = Config()
    loop, bus, plant = _lockstep_loop(cfg, virtual_channel())
    try:
        result = loop.run()
    finally:
        plant.stop(5.0)
        bus.shutdown()
    stepped, bus, plant = _lockstep_loop(cfg, virtual_channel())
    try:
        stepped.begin()
        stamps: list[int] = []
        n = 0
        while (stop := stepped.step(phases_ns=stamps)) is None:
            n += 1
    finally:
        plant.stop(5.0)
        bus.shutdown()
    assert result.state == ControllerState.STOPPED and result.reason == StopReason.NONE
    assert (stop.state, stop.reason, stop.message) == (
        ControllerState.STOPPED, StopReason.NONE, "trajectory completed",
    )  # fmt: skip
    assert len(result.series) == 250 and stepped.series.data == result.series.data
    assert stepped.state == ControllerState.RUNNING  # the caller shuts down, not `step`
    assert len(stamps) == 6 * len(result.series)  # six stamps per RUNNING cycle
    assert stamps == sorted(stamps) and n == stepped.stats.cycles


def test_begin_reads_the_backlog_before_the_first_deadline() -> None:
    """Real time: the frames queued before `begin` (here 600 SSMP_Feedback frames, more
    than two cycles' MAX_DRAIN) are read by `begin`, so the first cycle on the deadline
    grid finds none of them; the driver holds the newest of each wheel."""
    from ssmp_ctrl.core.trajectory import make_trajectory, offset_start
    from ssmp_ctrl.protocol.frames import WheelFeedback
    from ssmp_ctrl.runtime.cycle import ControlCycle
    from ssmp_ctrl.runtime.loop import MAX_DRAIN, ControlLoop, TxTap
    from ssmp_ctrl.runtime.session import make_driver

    cfg = Config()
    channel = virtual_channel()
    bus, peer = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    try:
        protocol = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
        tap = TxTap(bus, None)
        driver = make_driver(cfg, tap, protocol)
        traj = make_trajectory("circle")
        cycle = ControlCycle(cfg, protocol, driver, traj, offset_start(traj))
        loop = ControlLoop(cfg, bus, tap, protocol, driver, cycle, 1.0)
        n = 150 * 4
        assert n > 2 * MAX_DRAIN
        for k in range(n // 4):
            for w in range(4):
                peer.send(protocol.encode_feedback(WheelFeedback(w, k, 0.0, 0.0, 1, 0, k & 0xF)))
        loop.begin()
        assert loop.stats.frames_in == n and bus.recv(0.0) is None
        assert [w.counter for w in driver.wheels] == [(n // 4 - 1) & 0xF] * 4
        assert loop.step(paced=False) is None  # the drives report ENABLED: RUNNING next
        assert loop.stats.frames_in == n  # the first cycle had nothing old to read
    finally:
        bus.shutdown()
        peer.shutdown()
