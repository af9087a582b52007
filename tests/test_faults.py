"""Fault injection (hil_sim.faults) and the controller's reaction to each fault.

Every row of `ssmp_ctrl.reports.fault_matrix.ROWS` is a lockstep SIL run (controller and plant
in this process on a `virtual` bus of their own) that must end in the documented state,
stop reason and wheel, within the documented latency in cycles, with the drives
disabled by the last torque frames of the log and no traceback. Then: 1 % frame loss on
a circle, the plant process SIGKILLed over udp, corrupt logs given to `replay --check`
and `plot`, a bad DBC file, and the spec grammar.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import signal
import time
import uuid
from pathlib import Path

import can
import pytest
from can_helpers import (
    UDP_GROUP,
    WAIT_S,
    assert_ends_disabled,
    free_udp_port,
    read_summary,
    ssmp_env,
    ssmp_process,
    udp_args,
)

from hil_sim.faults import (
    KINDS,
    FaultInjector,
    FaultSpecError,
    parse_fault,
    parse_faults,
    wrap_controller_bus,
)
from hil_sim.node import spawn_plant
from ssmp_ctrl.cli import main
from ssmp_ctrl.core.trajectory import make_trajectory, offset_start
from ssmp_ctrl.params import Config, ConfigError
from ssmp_ctrl.protocol.frames import ControllerState, FrameError, SsmpProtocol, WheelFeedback
from ssmp_ctrl.reports.fault_matrix import ROWS, START_S, Row, read_log_facts, run_row
from ssmp_ctrl.runtime.session import RunSpec, run_controller

pytestmark = pytest.mark.slow  # every fault in a SIL run

CFG = Config()
PROTOCOL = SsmpProtocol()
DT = 1.0 / CFG.controller.rate_hz
EXIT = {"STOPPED": 0, "FAULT": 1, "ESTOP": 3}


# --- the spec grammar ------------------------------------------------------------------------
def test_parse_examples() -> None:
    f = parse_fault("drop:0.01@0.5+2")
    assert (f.kind, f.value, f.target, f.start_s, f.duration_s) == ("drop", 0.01, "all", 0.5, 2.0)
    f = parse_fault("drop:1,w3@1")
    assert (f.value, f.target, f.duration_s) == (1.0, "w3", None)
    f = parse_fault("corrupt:2,fb,p=0.5,seed=7@0")
    assert (f.value, f.target, f.p, f.seed) == (2, "fb", 0.5, 7)
    f = parse_fault("drive-fault:w2,overcurrent@0.1")
    assert (f.value, f.target, f.word) == (1, "w2", "overcurrent")
    f = parse_fault("flood:20,ext,id=0x7ff@0")
    assert (f.value, f.word, f.frame_id) == (20, "ext", 0x7FF)
    assert parse_fault("dlc:w1@0").value is None  # one byte short of the DBC length
    assert parse_fault("bus-error:0.5,recv@0").word == "recv"
    assert parse_fault("ctrl-send-error@2").side == "controller"
    assert parse_fault("corrupt:1,0x200@0").target == "0x200"
    assert [f.kind for f in parse_faults(["estop@1", "loc-lost@0"])] == ["estop", "loc-lost"]
    assert parse_faults(None) == ()


@pytest.mark.parametrize(
    "text",
    [
        "", "drop", "drop:0.1", "drop@", "drop@x", "drop@-1", "drop@nan", "drop@1+0",
        "drop@1+-2", "bogus@1", "drop:2@1", "drop:0@1", "drop:0.1,0.2@1", "delay@1",
        "delay:-5@1", "silent@1", "silent:fb@1", "silent:w5@1", "range:all@1", "freeze:w1,x@1",
        "corrupt:0@1", "corrupt:1.5@1", "corrupt:1,p=2@1", "corrupt:1,q=1@1", "dlc:9@1",
        "flood:all@1", "flood:5,id=zz@1", "drive-fault:w1,melted@1", "drive-fault:w1,5@1",
        "bus-error:recv,w1@1", "estop:1@1", "loc-lost:w1@1", "drop:,@1", "drop:w1,w2@1",
        "drop:0x800@1", "drop@1+2+3",
    ],
)  # fmt: skip
def test_parse_errors_are_one_line_config_errors(text: str) -> None:
    with pytest.raises(FaultSpecError) as exc:
        parse_fault(text)
    assert isinstance(exc.value, ConfigError)  # the CLI's handler: one line, exit code 2
    message = str(exc.value)
    assert "\n" not in message and message.startswith("--fault ")


def test_every_kind_parses_with_its_defaults() -> None:
    for name, kind in KINDS.items():
        arg = ":w1" if kind.targets == "wheel" else (":5" if name == "delay" else "")
        assert parse_fault(f"{name}{arg}@0").kind == name


# --- the injector alone ----------------------------------------------------------------------
class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _pair(lockstep: bool, faults: list[str], clock=time.monotonic):
    channel = f"test-{uuid.uuid4().hex[:12]}"
    plant_raw = can.Bus(interface="virtual", channel=channel)
    ctrl = can.Bus(interface="virtual", channel=channel)
    inj = FaultInjector(plant_raw, parse_faults(faults), CFG, lockstep, clock=clock)
    return inj, ctrl


def _feedback(wheel: int, counter: int) -> can.Message:
    return PROTOCOL.encode_feedback(WheelFeedback(wheel, 0, 1.0, 0.0, 1, 0, counter))


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m)
    return out


def test_lockstep_time_is_the_sync_cycle_and_sim_step_is_never_touched() -> None:
    inj, ctrl = _pair(True, ["drop:1@0.01", "bus-error:1@0.01", "delay:100@0.01"])
    try:
        inj.send(_feedback(0, 0))  # before the first SYNC: no fault is on
        assert len(_drain(ctrl)) == 1
        for c in range(10):
            ctrl.send(PROTOCOL.encode_sync(c))
            assert inj.recv(1.0) is not None
            assert inj.now() == pytest.approx((c + 1) * DT)
        for w in range(4):  # cycle 10 = 0.02 s: every fault on; drop wins
            inj.send(_feedback(w, 11))
        inj.send(PROTOCOL.encode_sim_step(9))
        got = _drain(ctrl)
        assert [m.arbitration_id for m in got] == [PROTOCOL.sim_step.frame_id]
        assert [r.first_cycle for r in inj.records] == [10, None, None]
    finally:
        inj.shutdown()
        ctrl.shutdown()


def test_realtime_delay_holds_frames_for_the_wall_time() -> None:
    clock = _Clock()
    inj, ctrl = _pair(False, ["delay:50@1+1"], clock)
    try:
        ctrl.send(PROTOCOL.encode_sync(0))
        inj.recv(1.0)  # t = 0 at the first SYNC
        clock.t += 1.0
        inj.send(_feedback(0, 1))  # t = 1.0: delayed to t = 1.05
        clock.t += 0.049
        inj.recv(0.0)
        assert _drain(ctrl) == []
        clock.t += 0.002
        inj.recv(0.0)
        assert [m.arbitration_id for m in _drain(ctrl)] == [PROTOCOL.feedback[0].frame_id]
        clock.t += 1.0  # t = 2.051: the window is over
        inj.send(_feedback(0, 2))
        assert len(_drain(ctrl)) == 1
    finally:
        inj.shutdown()
        ctrl.shutdown()


def test_frame_rewrites_keep_valid_checksums() -> None:
    inj, ctrl = _pair(True, ["range:w1@0", "drive-fault:w2,overtemp@0", "corrupt:1,w3@0"])
    try:
        ctrl.send(PROTOCOL.encode_sync(0))
        inj.recv(1.0)
        for w in range(4):
            inj.send(_feedback(w, 1))
        got = {m.arbitration_id: m for m in _drain(ctrl)}
        fb = [PROTOCOL.feedback[w].frame_id for w in range(4)]
        w1 = PROTOCOL.decode(got[fb[0]])
        w2 = PROTOCOL.decode(got[fb[1]])
        assert isinstance(w1, WheelFeedback) and w1.speed_rad_s == pytest.approx(32.767)
        assert isinstance(w2, WheelFeedback) and (w2.drive_state, w2.fault_code) == (2, 2)
        with pytest.raises(FrameError, match="checksum"):
            PROTOCOL.decode(got[fb[2]])  # one flipped bit never passes the checksum
        assert PROTOCOL.decode(got[fb[3]]) == PROTOCOL.decode(_feedback(3, 1))
    finally:
        inj.shutdown()
        ctrl.shutdown()


def test_estop_goes_to_the_bus_and_to_the_plant_itself() -> None:
    inj, ctrl = _pair(True, ["estop@0"])
    try:
        ctrl.send(PROTOCOL.encode_sync(0))
        assert inj.recv(1.0).arbitration_id == PROTOCOL.sync.frame_id
        assert inj.recv(0.0).arbitration_id == PROTOCOL.estop.frame_id  # the drives see it
        frames = [PROTOCOL.decode(m) for m in _drain(ctrl)]
        assert len(frames) == 1 and frames[0].active  # type: ignore[union-attr]
    finally:
        inj.shutdown()
        ctrl.shutdown()


# --- every fault in a lockstep SIL run -------------------------------------------------------
LOCKSTEP_ROWS = [r for r in ROWS if r.kill_at_s is None]


@pytest.mark.parametrize("row", [pytest.param(r, id=r.name) for r in LOCKSTEP_ROWS])
def test_fault_ends_in_the_documented_reaction(row: Row, tmp_path: Path) -> None:
    run = run_row(row, tmp_path)
    assert (run.state, run.reason, run.wheel) == (row.state, row.reason, row.wheel), run.message
    assert run.exit_code == (4 if row.reason == "FOLLOWING_ERROR" else EXIT[row.state])
    assert run.records or not row.specs  # the fault was injected…
    assert all(r.hits > 0 for r in run.records)  # …and touched frames
    assert run.log.ends_disabled and not run.log.nonfinite_torque
    assert_ends_disabled(run.out / "frames.log")
    events = run.summary["events"]
    assert events[-1]["kind"] == row.state and events[-1]["wheel"] == row.wheel
    assert row.reason in events[-1]["reason"]
    if row.state == "STOPPED":  # tolerated: ran to the end and tracked
        assert row.bound_cycles is None
        assert run.summary["cycles"] >= round(row.duration_s / DT) - 1
        return
    assert run.first_cycle is not None and run.log.stop_cycle is not None
    assert run.latency_cycles is not None and run.latency_cycles >= 0
    if row.bound_cycles is not None:  # a documented bound, well inside the run
        assert row.bound_cycles < round((row.duration_s - START_S) / DT)
        assert run.latency_cycles <= row.bound_cycles
    if row.wheel is not None:
        assert f"wheel {row.wheel} " in run.message
    if row.reason == "BAD_FRAMES":  # every discarded frame is an event with its wheel
        discarded = [e for e in events if e["kind"] == "discarded"]
        assert len(discarded) == CFG.safety.max_bad_frames
        assert {e["wheel"] for e in discarded} == {row.wheel}
        assert run.summary["loop"]["frames_rejected"] >= CFG.safety.max_bad_frames


def test_lockstep_fault_runs_are_deterministic(tmp_path: Path) -> None:
    row = next(r for r in ROWS if r.specs == ("drop:0.01@0.5",))
    a, b = run_row(row, tmp_path / "a"), run_row(row, tmp_path / "b")
    assert [r.hits for r in a.records] == [r.hits for r in b.records]
    assert (a.out / "timeseries.csv").read_text() == (b.out / "timeseries.csv").read_text()


def test_one_percent_loss_on_every_wheel_still_tracks_the_circle(tmp_path: Path) -> None:
    """5 s of the circle, 1 % of all feedback and localization frames lost (seeded).

    Measured: rms position error 0.32505 m with and without the loss, final (mean of the
    last 10 %) 0.07899 m vs 0.07900 m, max 0.7071 m (the start offset) in both; 155 of
    15,000 frames lost. (10 s: rms 0.25429 m in both, final 0.03582 vs 0.03583 m.)"""
    ok = ("STOPPED", "NONE", None, None)
    ref = run_row(Row("ref", (), "", "", *ok, duration_s=5.0), tmp_path / "ref")
    lossy = run_row(Row("loss", ("drop:0.01@0",), "", "", *ok, duration_s=5.0), tmp_path / "l")
    assert (lossy.state, lossy.reason) == ("STOPPED", "NONE")
    lost = lossy.records[0].hits
    assert 0.005 < lost / (6 * 2500) < 0.015
    for key, tol in (("rms_position_error_m", 1e-3), ("final_position_error_m", 1e-3)):
        assert lossy.summary[key] == pytest.approx(ref.summary[key], abs=tol), key


def test_permanent_controller_send_failure_still_returns(tmp_path: Path) -> None:
    row = Row("send fails for good", ("ctrl-send-error@0.5+10",), "", "", "FAULT",
              "SEND_FAILED", None, 0)  # fmt: skip
    run = run_row(row, tmp_path)
    assert (run.state, run.reason) == ("FAULT", "SEND_FAILED")


def test_faults_reach_a_plant_in_a_child_process(tmp_path: Path) -> None:
    """spawn_plant(faults=…): the injector runs in the child (udp, lockstep)."""
    port = free_udp_port()
    kwargs = {"interface": "udp_multicast", "channel": UDP_GROUP, "port": port}
    traj = make_trajectory("circle")
    spec = RunSpec("circle", None, 1.0, offset_start(traj), True)
    with spawn_plant(
        CFG, kwargs, spec.initial_pose, True, idle_timeout_s=None, faults=["silent:w2@0.3"]
    ) as plant:
        assert plant.wait_ready(WAIT_S), plant.error
        bus = can.Bus(**kwargs)
        try:
            _, summary = run_controller(CFG, bus, traj, spec, tmp_path)
        finally:
            bus.shutdown()
    assert (summary["final_state"], summary["stop_reason"]) == ("FAULT", "FEEDBACK_TIMEOUT")
    assert summary["events"][-1]["wheel"] == 2
    facts = read_log_facts(tmp_path / "frames.log", PROTOCOL)
    assert facts.stop_cycle is not None
    assert 0 <= facts.stop_cycle - round(0.3 / DT) <= round(CFG.drives.feedback_timeout_s / DT)
    assert facts.ends_disabled


def test_controller_bus_wrapper_is_the_bus_itself_without_ctrl_faults() -> None:
    bus = can.Bus(interface="virtual", channel=f"test-{uuid.uuid4().hex[:12]}")
    try:
        assert wrap_controller_bus(bus, parse_faults(["drop@0"]), CFG, True) is bus
        assert isinstance(wrap_controller_bus(bus, ["ctrl-send-error@0"], CFG, True), FaultInjector)
    finally:
        bus.shutdown()


# --- the plant process killed ----------------------------------------------------------------
def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        with contextlib.suppress(OSError):
            stat = Path(f"/proc/{entry}/stat").read_text()
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(entry))
    return kids


def test_plant_killed_mid_run_over_udp_stops_the_controller(tmp_path: Path) -> None:
    """`ssmp sil` in real time over udp; its plant child gets SIGKILL while RUNNING.
    The drives' own command timeout is off: a controller stall must not end it first."""
    out = tmp_path / "out"
    log = out / "frames.log"
    config = tmp_path / "no-drive-timeout.toml"
    config.write_text("[sil]\ncommand_timeout_s = 0.0\n")
    # SCHED_FIFO (the plant child inherits it): on a loaded machine the run may
    # otherwise end on its own feedback watchdog before the kill
    args = ("sil", *udp_args(free_udp_port()), "--config", str(config), "--duration", "20")
    args += ("--rt-priority", "10")
    args += ("--out", str(out))
    with ssmp_process(args, ssmp_env()) as proc:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and not (log.exists() and log.stat().st_size > 1e5):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)  # about 0.4 s of RUNNING cycles in the log
        kids = _children(proc.pid)
        assert len(kids) == 1, kids
        os.kill(kids[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 1, err
    assert "Traceback" not in err
    summary = read_summary(out)
    assert (summary["final_state"], summary["stop_reason"]) == ("FAULT", "FEEDBACK_TIMEOUT")
    assert summary["cycles"] > 100  # it was RUNNING
    frames = list(can.LogReader(str(log)))  # python-can reads the whole log
    assert len(frames) > 1000
    assert_ends_disabled(log)
    facts = read_log_facts(log, PROTOCOL)
    late_s = summary["loop"]["lateness_us"]["max"] * 1e-6
    bound_s = CFG.drives.feedback_timeout_s + late_s + 2 * DT
    assert facts.stop_time_s is not None and facts.last_feedback_time_s is not None
    assert 0 < facts.stop_time_s - facts.last_feedback_time_s <= bound_s
    assert main(["replay", "--check", str(log)]) in (0, 1)  # readable, recomputable


# --- bad files -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def good_log(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("good")
    row = Row("short", (), "", "", "STOPPED", "NONE", None, None, duration_s=0.3)
    run_row(row, out)
    return out / "frames.log"


def _bad_logs(good: Path, where: Path) -> dict[str, Path]:
    text = good.read_bytes()
    cut = text[: len(text) * 2 // 3]
    cut = cut[: cut.rfind(b"\n") + 12]  # mid-line
    files = {
        "truncated.log": cut,
        "garbage.log": random.Random(1).randbytes(4000),
        "garbage.asc": random.Random(2).randbytes(4000),
        "garbage.blf": random.Random(3).randbytes(4000),
        "candump-as.blf": text,
        "candump-as.asc": text,
        "empty.log": b"",
        "unknown.xyz": b"x",
    }
    paths = {}
    for name, data in files.items():
        (where / name).write_bytes(data)
        paths[name] = where / name
    paths["missing.log"] = where / "missing.log"
    return paths


BAD_LOGS = [
    "truncated.log", "garbage.log", "garbage.asc", "garbage.blf", "candump-as.blf",
    "candump-as.asc", "empty.log", "unknown.xyz", "missing.log",
]  # fmt: skip


CASES = [
    pytest.param(name, command, id=f"{name}-{command}")
    for name in BAD_LOGS
    for command in ("replay --check", "plot", "plot (no run.json)")
]  # fmt: skip


@pytest.mark.parametrize(("name", "command"), CASES)
def test_corrupt_log_gives_one_error_line_and_exit_2(
    good_log: Path, tmp_path: Path, capsys, name: str, command: str
) -> None:
    path = _bad_logs(good_log, tmp_path)[name]
    info = ["--run-info", str(good_log.parent / "run.json")]
    argv = {
        "replay --check": ["replay", "--check", str(path), *info],
        "plot": ["plot", str(path), "--out", str(tmp_path / "plot"), *info],
        "plot (no run.json)": ["plot", str(path), "--out", str(tmp_path / "plot")],
    }[command]
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("ssmp: error: "), err


BAD_DBC = {
    "garbage": "garbage here\n",
    "empty": "",
    "truncated": None,  # the first 2000 characters of dbc/ssmp.dbc
    "missing": None,
}


@pytest.mark.parametrize("name", BAD_DBC)
def test_bad_dbc_file_is_one_line_config_error(name: str, tmp_path: Path) -> None:
    path = tmp_path / f"{name}.dbc"
    if name == "truncated":
        from dbc import dbc_path

        path.write_text(dbc_path().read_text()[:2000])
    elif BAD_DBC[name] is not None:
        path.write_text(BAD_DBC[name])  # type: ignore[arg-type]
    with pytest.raises(ConfigError) as exc:
        SsmpProtocol(dbc_file=path)
    assert "\n" not in str(exc.value)


# --- the CLI, once `ssmp sil --fault` is wired ----------------------------------------------
def test_cli_bad_fault_spec_is_one_line_exit_2(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    code = main(["sil", "--bus", "virtual", "--lockstep", "--fault", "drop:7@1", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--fault 'drop:7@1'" in err[0]
    assert not (out / "summary.json").exists()


def test_cli_sil_fault_silent_wheel(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    argv = ["sil", "--bus", "virtual", "--lockstep", "--duration", "1", "--out", str(out)]
    # unfiltered (--no-id-filter), so that the flood reaches the loop and is counted
    code = main([*argv, "--no-id-filter", "--fault", "silent:w2@0.5", "--fault", "flood:2@0"])
    assert code == 1
    summary = read_summary(out)
    assert (summary["stop_reason"], summary["events"][-1]["wheel"]) == ("FEEDBACK_TIMEOUT", 2)
    assert summary["loop"]["frames_unknown"] > 0
    assert_ends_disabled(out / "frames.log")
    assert math.isfinite(summary["rms_position_error_m"])
    assert ControllerState[summary["final_state"]] == ControllerState.FAULT
