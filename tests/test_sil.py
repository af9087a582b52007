"""`ssmp sil` end to end: lockstep across processes over UDP and in one process over
virtual against `ssmp simulate`; a real-time run's statistics; SIGINT / SIGTERM; the
E-stop gate of `ssmp run`; bad bus options.

Every `ssmp` subprocess uses `--bus udp` (udp_multicast on loopback) on a port of its
own (`--port`); the shorthand's resolution is pinned by `test_bus_shorthands`.
"""

from __future__ import annotations

import contextlib
import gc
import itertools
import json
import logging
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from can_helpers import (
    WAIT_S,
    assert_ends_disabled,
    free_udp_port,
    group_alive,
    heartbeats,
    read_frames,
    read_summary,
    run_ssmp,
    ssmp_env,
    ssmp_process,
    udp_args,
    udp_bus,
    virtual_channel,
)

from ssmp_ctrl.cli import main
from ssmp_ctrl.core.record import COLUMNS
from ssmp_ctrl.params import Bus
from ssmp_ctrl.protocol.frames import ControllerState, Heartbeat, SsmpProtocol, StopReason, Sync
from ssmp_ctrl.runtime.bus import UDP_GROUP, UDP_PORT, BusError, open_bus, resolve
from ssmp_ctrl.runtime.replay import check, load_run_info

pytestmark = pytest.mark.slow  # SIL runs over buses, across processes, in real time

SETTINGS = (
    "--trajectory", "circle", "--duration", "20", "--initial", "0.5,-0.5,0.2",
    "--rate", "500", "--plant-friction", "coulomb", "--controller-friction", "coulomb",
)  # fmt: skip

# SIL (lockstep) vs `ssmp simulate`, 20 s circle. Measured differences: rms position
# error 2.5e-5 m, final position error 1.4e-4 m, final heading error 5.2e-5 rad, max
# lateral slip 1.9e-4 m/s (VLat is quantised to 1 mm/s), max position error and max
# torque 0 (both at t = 0); along the path |Δx|, |Δy| ≤ 0.75 mm, |Δφ| ≤ 3.4e-4 rad.
# They come from the 1 ms torque lag of the drives and the frames' quantisation.
TOLERANCE = {
    "rms_position_error_m": 1e-3,
    "final_position_error_m": 1e-3,
    "max_position_error_m": 1e-3,
    "final_abs_heading_error_rad": 1e-3,
    "max_abs_torque_Nm": 0.5,
    "max_abs_lateral_slip_mps": 1e-3,
}
PATH_TOLERANCE = {"x_m": 3e-3, "y_m": 3e-3, "phi_rad": 2e-3}


def _series(out: Path) -> np.ndarray:
    return np.loadtxt(out / "timeseries.csv", delimiter=",", skiprows=1, ndmin=2)


@pytest.fixture(scope="module")
def twenty_seconds(tmp_path_factory):
    """The same 20 s circle three ways: `ssmp sil` over UDP (controller and plant in
    two processes, lockstep), `ssmp sil` over virtual in this process, `ssmp simulate`.
    The UDP run goes on in the background while the other two run here."""
    base = tmp_path_factory.mktemp("twenty")
    udp, virtual, sim = base / "udp", base / "virtual", base / "simulate"
    args = ["sil", *udp_args(free_udp_port()), "--lockstep", *SETTINGS, "--out", str(udp)]
    with ssmp_process(args, ssmp_env()) as proc:
        channel = virtual_channel()
        assert main(["simulate", *SETTINGS, "--out", str(sim)]) == 0
        vargs = ["sil", "--bus", "virtual", "--channel", channel, "--lockstep", *SETTINGS]
        assert main([*vargs, "--out", str(virtual)]) == 0
        out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    return {"udp": udp, "virtual": virtual, "simulate": sim, "stdout": out}


@pytest.mark.parametrize("transport", ["udp", "virtual"])
def test_lockstep_sil_matches_simulate(twenty_seconds, transport: str) -> None:
    sil, sim = read_summary(twenty_seconds[transport]), read_summary(twenty_seconds["simulate"])
    assert (sil["final_state"], sil["stop_reason"]) == ("STOPPED", "NONE")
    assert sil["loop"]["lockstep"] is True and sil["loop"]["frames_rejected"] == 0
    for key in ("trajectory", "initial_pose", "rate_hz", "plant_friction", "controller_friction"):
        assert sil[key] == sim[key], key
    assert sil["cycles"] == sim["cycles"] == 10000  # t in [0, 20) at 500 Hz
    assert sil["duration_s"] == sim["duration_s"]
    assert sil["diverged"] is sim["diverged"] is False
    for key, tol in TOLERANCE.items():
        assert sil[key] == pytest.approx(sim[key], abs=tol), key
    a, b = _series(twenty_seconds[transport]), _series(twenty_seconds["simulate"])
    assert np.array_equal(a[:, 0], b[:, 0])
    for name, tol in PATH_TOLERANCE.items():
        i = COLUMNS.index(name)
        assert np.max(np.abs(a[:, i] - b[:, i])) <= tol, name


def test_lockstep_is_the_same_over_udp_and_virtual(twenty_seconds) -> None:
    """Two processes over UDP or one over virtual: the very same run, bit for bit."""
    udp, virtual = read_summary(twenty_seconds["udp"]), read_summary(twenty_seconds["virtual"])
    for key in (*TOLERANCE, "cycles", "duration_s"):
        assert udp[key] == virtual[key], key
    assert np.array_equal(_series(twenty_seconds["udp"]), _series(twenty_seconds["virtual"]))
    assert udp["loop"]["cycles"] == virtual["loop"]["cycles"]
    assert "plant: " in twenty_seconds["stdout"]  # the child's statistics came back


# --- real time -----------------------------------------------------------------------------
def _pct_ok(p: dict) -> None:
    assert set(p) == {"p50", "p99", "max"}
    assert all(isinstance(p[k], float) and p[k] >= 0 for k in p), p
    assert p["p50"] <= p["p99"] <= p["max"]


def test_realtime_run_writes_its_statistics(tmp_path) -> None:
    """10 s at 500 Hz, plant in a child process. On a loaded machine the 20 ms feedback
    watchdog (a plant stall) or the drives' 50 ms command timeout (a controller stall)
    may end the run in FAULT; either way the statistics are written and sane and the log
    ends with the drives disabled. Nothing here depends on speed."""
    out = tmp_path / "rt"
    args = ["sil", *udp_args(free_udp_port()), "--duration", "10", "--out", str(out)]
    res = run_ssmp(args, ssmp_env())
    assert res.returncode in (0, 1), res.stderr
    s = read_summary(out)
    loop = s["loop"]
    assert loop["lockstep"] is False
    assert loop["cycles"] > 0
    _pct_ok(loop["lateness_us"])
    _pct_ok(loop["compute_us"])
    rows = read_frames(out / "frames.log")
    assert loop["frames_in"] == sum(r.msg.is_rx for r in rows) > 0
    assert loop["frames_out"] == sum(not r.msg.is_rx for r in rows) > 0
    assert loop["frames_rejected"] == 0 and loop["frames_unknown"] == 0
    assert_ends_disabled(out / "frames.log")
    syncs = [r.frame.cycle for r in rows if isinstance(r.frame, Sync)]
    # every cycle run and every deadline skipped is on the grid the SYNCs count
    assert syncs == sorted(syncs) and len(set(syncs)) == len(syncs)
    # the overruns are the deadlines skipped: the gaps between the SYNCs' cycle indices
    assert sum(b - a - 1 for a, b in itertools.pairwise(syncs)) == loop["overruns"]
    last_hb = heartbeats(rows)[-1]
    if res.returncode == 0:
        assert (s["final_state"], s["stop_reason"]) == ("STOPPED", "NONE")
        assert last_hb.state == ControllerState.STOPPED
        assert s["cycles"] > 0 and s["duration_s"] <= 10.0
        assert loop["cycles"] + loop["overruns"] >= 10.0 * 500
    else:
        stalled = ("FAULT", "FEEDBACK_TIMEOUT")
        drive_timeout = s["stop_reason"] == "DRIVE_FAULT" and "COMMAND_TIMEOUT" in s["stop_message"]
        assert (s["final_state"], s["stop_reason"]) == stalled or drive_timeout, s
        assert last_hb.state == ControllerState.FAULT
        assert last_hb.fault_code == StopReason[s["stop_reason"]]
    # the real-time log recomputes exactly too (the SYNC gives each cycle's instant)
    cfg, spec = load_run_info(out / "run.json")
    chk = check(out / "frames.log", cfg, spec, s)  # (held cycles after a stall, overruns)
    assert chk.cycles == s["cycles"] and chk.max_diff_Nm == 0.0


# --- signals -------------------------------------------------------------------------------
def _wait_running(port: int, proc, cycles: int = 100) -> None:
    """Listen on the run's bus until it is RUNNING and `cycles` SYNCs later."""
    protocol = SsmpProtocol()
    bus = udp_bus(port)
    try:
        deadline = time.monotonic() + WAIT_S
        running, first = False, None
        while time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            msg = bus.recv(0.1)
            try:
                frame = None if msg is None else protocol.decode(msg)
            except ValueError:
                continue
            if isinstance(frame, Heartbeat) and frame.state == ControllerState.RUNNING:
                running = True
            elif isinstance(frame, Sync) and running:
                first = frame.cycle if first is None else first
                if frame.cycle - first >= cycles:
                    return
        raise AssertionError("the run did not reach RUNNING")
    finally:
        bus.shutdown()


def test_sigint_and_sigterm_mid_run_stop_with_the_drives_disabled(tmp_path) -> None:
    """Two lockstep runs side by side (a port each): Ctrl-C (SIGINT to the process
    group: controller and plant child) and SIGTERM to the controller alone."""
    cases = {signal.SIGINT: True, signal.SIGTERM: False}  # signal: to the whole group
    with contextlib.ExitStack() as stack:
        runs = {}
        for signum in cases:
            port, out = free_udp_port(), tmp_path / signal.Signals(signum).name
            args = ["sil", *udp_args(port), "--lockstep", "--duration", "120", "--out", str(out)]
            runs[signum] = (port, out, stack.enter_context(ssmp_process(args, ssmp_env())))
        for signum, group in cases.items():
            port, _, proc = runs[signum]
            _wait_running(port, proc)
            (os.killpg if group else os.kill)(proc.pid, signum)
        results = {}
        for signum, (_, _, proc) in runs.items():
            results[signum] = proc.communicate(timeout=WAIT_S)
            assert not group_alive(proc.pid)  # the plant child is gone too
    for signum, (_, out, proc) in runs.items():
        name = signal.Signals(signum).name
        stdout, stderr = results[signum]
        assert proc.returncode == 130, stderr
        assert f"STOPPED: stopped by {name}" in stdout
        s = read_summary(out)
        assert (s["final_state"], s["stop_reason"], s["stop_message"]) == (
            "STOPPED", "SIGNAL", f"stopped by {name}",
        )  # fmt: skip
        assert 100 <= s["cycles"] < 60000  # signalled mid-run
        rows = assert_ends_disabled(out / "frames.log")
        hb = heartbeats(rows)[-1]
        assert (hb.state, hb.fault_code) == (ControllerState.STOPPED, StopReason.SIGNAL)


# --- ssmp run ------------------------------------------------------------------------------
def test_run_refuses_without_estop(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    code = main(["run", "--bus", "virtual", "--channel", virtual_channel(), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("ssmp: error: ")
    assert "E-stop" in err[0] and "--i-have-estop" in err[0]
    assert not out.exists()  # nothing opened, nothing written


@pytest.mark.parametrize("how", ["flag", "config"])
def test_run_with_estop_confirmed_starts_and_fails_safe_without_drives(
    tmp_path, capsys, how: str
) -> None:
    """Past the gate, on a bus with no drives: start-up fails, nothing enabled."""
    cfg = tmp_path / "robot.toml"
    text = "[drives]\nenable_timeout_s = 0.1\n"
    cfg.write_text(("i_have_estop = true\n" if how == "config" else "") + text)
    out = tmp_path / "out"
    argv = ["run", "--config", str(cfg), "--bus", "virtual", "--channel", virtual_channel()]
    argv += ["--duration", "1", "--out", str(out)] + (["--i-have-estop"] if how == "flag" else [])
    assert main(argv) == 1
    s = read_summary(out)
    assert (s["final_state"], s["stop_reason"]) == ("FAULT", "DRIVE_FAULT")
    for w in range(1, 5):
        assert f"wheel {w} (node {w}) no feedback" in s["stop_message"]
    rows = assert_ends_disabled(out / "frames.log")
    assert all(r.frame.torque_Nm == 0.0 for r in rows if hasattr(r.frame, "torque_Nm"))
    assert json.loads((out / "run.json").read_text())["spec"]["lockstep"] is False


# --- bus options ---------------------------------------------------------------------------
def test_bad_bus_is_one_line_and_exit_2_in_a_subprocess(tmp_path) -> None:
    """No SocketCAN on this machine: `--bus can0` fails cleanly, nothing written."""
    out = tmp_path / "out"
    res = run_ssmp(["sil", "--bus", "can0", "--duration", "1", "--out", str(out)], ssmp_env())
    assert res.returncode == 2
    err = res.stderr.strip().splitlines()
    assert len(err) == 1, res.stderr
    assert err[0].startswith("ssmp: error: cannot open CAN bus (interface=socketcan, channel=can0)")
    assert "no SocketCAN here?" in err[0]
    assert res.stdout == "" and not out.exists()


BAD_BUSES = {
    "sil-vcan0": ["sil", "--bus", "vcan0"],
    "sil-unknown-interface": ["sil", "--interface", "nosuchbus"],
    "run-can0": ["run", "--i-have-estop", "--bus", "can0"],
    "plant-can0": ["plant", "--bus", "can0"],
}


@pytest.mark.parametrize("argv", BAD_BUSES.values(), ids=BAD_BUSES.keys())
def test_bad_bus_options_exit_2(tmp_path, capsys, argv: list[str]) -> None:
    out = ["--out", str(tmp_path / "out")] if argv[0] != "plant" else []
    assert main([*argv, *out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ssmp: error: cannot open CAN bus"), err
    assert not (tmp_path / "out").exists()


def test_bad_bus_for_playback_exit_2(tmp_path, capsys) -> None:
    log = tmp_path / "frames.log"
    log.write_text("(1.0) can0 020#0000 T\n")
    assert main(["replay", str(log), "--bus", "can0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot open CAN bus" in err[0]


def test_a_bus_that_fails_to_open_logs_nothing_more(caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="can"):
        with pytest.raises(BusError, match="cannot open CAN bus"):
            open_bus(Bus(bus="udp", channel="not-an-address"))
        gc.collect()
    assert [r.getMessage() for r in caplog.records] == []


def test_bus_shorthands() -> None:
    assert resolve(Bus(bus="udp")) == {
        "interface": "udp_multicast",
        "channel": UDP_GROUP,
        "port": UDP_PORT,
    }
    from can.interfaces.udp_multicast import UdpMulticastBus

    assert UdpMulticastBus.DEFAULT_GROUP_IPv4 == UDP_GROUP  # python-can's own default group
    assert UDP_PORT == 43113
    assert resolve(Bus(bus="virtual"))["interface"] == "virtual"
    assert resolve(Bus(bus="can0")) == {"interface": "socketcan", "channel": "can0"}
    assert resolve(Bus(bus="udp", channel="239.1.2.3"))["channel"] == "239.1.2.3"
    assert resolve(Bus(bus="virtual", bitrate=500000)) == resolve(Bus(bus="virtual"))
    assert resolve(Bus()) == {}  # python-can's own config and environment decide
    # --port: what the subprocess tests here use; udp_multicast only
    assert resolve(Bus(bus="udp", port=45123))["port"] == 45123
    assert "port" not in resolve(Bus(bus="virtual", port=45123))
    assert resolve(Bus(interface="udp_multicast", channel=UDP_GROUP, port=45123)) == {
        "interface": "udp_multicast",
        "channel": UDP_GROUP,
        "port": 45123,
    }
