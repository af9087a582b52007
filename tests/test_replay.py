"""Logs back: python-can's readers by suffix, `replay --check` (exact on an untouched
log, the first differing cycle on an edited one), playback onto a bus, `ssmp plot`."""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import can
import numpy as np
import pytest
from can_helpers import read_frames, run_in_process, spec_for, virtual_channel

from ssmp_ctrl.cli import main
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import (
    ControllerState,
    Heartbeat,
    SsmpProtocol,
    Sync,
    TorqueCommand,
    WheelFeedback,
)
from ssmp_ctrl.runtime.framelog import FrameLog
from ssmp_ctrl.runtime.replay import check, load_run_info, play

pytestmark = pytest.mark.slow  # SIL runs, their logs replayed

PROTOCOL = SsmpProtocol()
EDITED_CYCLE = 400  # index among RUNNING cycles
LINE = re.compile(
    r"^\((?P<ts>[\d.]+)\) (?P<ch>\S+) (?P<id>[0-9A-F]+)#(?P<data>[0-9A-F]*) (?P<d>[RT])$"
)


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    """A 2 s lockstep circle in one process over virtual."""
    out = tmp_path_factory.mktemp("lockstep")
    run = run_in_process(Config(), spec_for(2.0), out)
    assert run.summary["final_state"] == "STOPPED", run.summary["stop_message"]
    return run


# --- check ---------------------------------------------------------------------------------
def test_check_of_a_lockstep_log_is_exact(lockstep_run) -> None:
    cfg, spec = load_run_info(lockstep_run.out / "run.json")
    assert spec.lockstep and spec.duration_s == 2.0
    res = check(lockstep_run.log, cfg, spec)
    assert res.exact and res.max_diff_Nm == 0.0 and res.first_diff_cycle is None
    assert res.cycles == len(lockstep_run.result.series) == 1000
    assert set(res.per_cycle_diff_Nm) == {0.0}
    # the recomputed run is the run, bit for bit
    assert res.series is not None
    assert np.array_equal(res.series.array(), lockstep_run.result.series.array())


def test_replay_check_cli_exit_0_on_the_untouched_log(lockstep_run, capsys) -> None:
    assert main(["replay", str(lockstep_run.log), "--check"]) == 0
    assert "1000 cycles recomputed; largest torque difference 0 N·m" in capsys.readouterr().out


def _running_segments(lines: list[str]) -> list[list[int]]:
    """Line numbers of the rx frames read in each RUNNING cycle (as `check` delimits
    cycles: by the controller's SYNC; RUNNING = the last heartbeat said so and the
    cycle sent four enabled torque commands)."""
    segments, rx, running, enabled = [], [], False, 0
    for i, line in enumerate(lines):
        m = LINE.match(line)
        assert m, line
        msg = can.Message(
            arbitration_id=int(m["id"], 16), data=bytes.fromhex(m["data"]), is_extended_id=False
        )
        if m["d"] == "R":
            rx.append(i)
            continue
        frame = PROTOCOL.decode(msg)
        if isinstance(frame, Heartbeat):
            running = frame.state == ControllerState.RUNNING
        elif isinstance(frame, TorqueCommand) and frame.enable:
            enabled += 1
        elif isinstance(frame, Sync):
            if running and enabled == 4:
                segments.append(rx)
            rx, enabled = [], 0
    return segments


def _edit_feedback(src: Path, dst: Path, cycle: int, delta_rad_s: float) -> WheelFeedback:
    """Copy the log, changing wheel 1's feedback read in RUNNING cycle `cycle`: its
    WheelSpeed + delta, checksum recomputed through SsmpProtocol. Returns the new frame."""
    lines = src.read_text().splitlines()
    segment = _running_segments(lines)[cycle]
    for i in segment:
        m = LINE.match(lines[i])
        if int(m["id"], 16) == PROTOCOL.feedback[0].frame_id:
            break
    else:
        raise AssertionError(f"no SSMP_Feedback_W1 in RUNNING cycle {cycle}")
    old = PROTOCOL.decode(
        can.Message(arbitration_id=0x181, data=bytes.fromhex(m["data"]), is_extended_id=False)
    )
    assert isinstance(old, WheelFeedback)
    new = WheelFeedback(
        old.wheel, old.encoder_count, old.speed_rad_s + delta_rad_s, old.torque_Nm,
        old.drive_state, old.fault_code, old.counter,
    )  # fmt: skip
    data = bytes(PROTOCOL.encode_feedback(new).data).hex().upper()
    assert data != m["data"]
    lines[i] = f"({m['ts']}) {m['ch']} {m['id']}#{data} R"
    dst.write_text("\n".join(lines) + "\n")
    return new


def test_an_edited_feedback_frame_differs_at_its_cycle(lockstep_run, tmp_path, capsys) -> None:
    edited = tmp_path / "frames.log"
    shutil.copy(lockstep_run.out / "run.json", tmp_path / "run.json")
    new = _edit_feedback(lockstep_run.log, edited, EDITED_CYCLE, 1.0)
    # the edited frame is well-formed: python-can reads it, the checksum holds
    rows = read_frames(edited)
    assert all(r.error is None for r in rows)
    assert sum(1 for r in rows if r.frame == new) == 1

    cfg, spec = load_run_info(tmp_path / "run.json")
    res = check(edited, cfg, spec)
    assert res.cycles == 1000 and not res.exact
    assert res.first_diff_cycle == EDITED_CYCLE
    assert set(res.per_cycle_diff_Nm[:EDITED_CYCLE]) == {0.0}
    assert res.per_cycle_diff_Nm[EDITED_CYCLE] > 0.0
    assert res.max_diff_Nm >= res.per_cycle_diff_Nm[EDITED_CYCLE]

    assert main(["replay", str(edited), "--check"]) == 1
    out = capsys.readouterr().out
    assert f"first at cycle {EDITED_CYCLE}" in out


def test_run_info_option_points_at_the_run(lockstep_run, tmp_path) -> None:
    """A log moved away from its run.json is checked with --run-info."""
    moved = tmp_path / "elsewhere.log"
    shutil.copy(lockstep_run.log, moved)
    assert (
        main(["replay", str(moved), "--check", "--run-info", str(lockstep_run.out / "run.json")])
        == 0
    )


def test_check_without_run_json_is_a_one_line_error(lockstep_run, tmp_path, capsys) -> None:
    moved = tmp_path / "frames.log"
    shutil.copy(lockstep_run.log, moved)
    assert main(["replay", str(moved), "--check"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ssmp: error: ") and "run.json" in err[0]


def test_an_unreadable_log_is_a_one_line_error(lockstep_run, tmp_path, capsys) -> None:
    bad = tmp_path / "frames.log"
    bad.write_text("this is not a candump log\n")
    shutil.copy(lockstep_run.out / "run.json", tmp_path / "run.json")
    code = main(["replay", str(bad), "--check"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("ssmp: error: ") and "frames.log" in err[0]


# --- formats -------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_framelog_writes_what_logreader_reads(tmp_path, suffix: str) -> None:
    """Both directions, in order, with their data and relative timing."""
    path = tmp_path / f"frames{suffix}"
    log = FrameLog(path, "can0")
    t0 = time.time()
    sent = []
    for k in range(50):
        for w in range(4):
            msg = PROTOCOL.encode_torque(w, 10.0 * w - k, k % 2 == 0, k)
            log.tx(msg, t0 + k * 0.002 + w * 1e-5)
            sent.append((msg, False, t0 + k * 0.002 + w * 1e-5))
        fb = PROTOCOL.encode_feedback(WheelFeedback(k % 4, 40 * k, 0.5 * k, -1.0, 1, 0, k))
        fb.timestamp = t0 + k * 0.002 + 1e-3
        log.rx(fb)
        sent.append((fb, True, fb.timestamp))
        log.write_cycle()
    log.close()
    got = list(can.LogReader(str(path)))
    assert len(got) == len(sent)
    for m, (want, is_rx, _ts) in zip(got, sent):
        assert m.arbitration_id == want.arbitration_id and not m.is_extended_id
        assert bytes(m.data) == bytes(want.data) and m.dlc == len(want.data)
        assert m.is_rx == is_rx
        assert PROTOCOL.decode(m) == PROTOCOL.decode(want)
    dt_got = np.diff([m.timestamp for m in got])
    dt_want = np.diff([ts for _, _, ts in sent])
    assert np.allclose(dt_got, dt_want, atol=2e-6)


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_sil_log_option_and_check_in_other_formats(tmp_path, suffix: str, capsys) -> None:
    """`ssmp sil --log F.asc|F.blf` writes that format; `replay --check` reads it back."""
    out = tmp_path / "out"
    log = tmp_path / f"frames{suffix}"
    args = ["--bus", "virtual", "--channel", virtual_channel(), "--lockstep", "--duration", "1"]
    assert main(["sil", *args, "--out", str(out), "--log", str(log)]) == 0
    assert log.exists() and not (out / "frames.log").exists()
    capsys.readouterr()
    assert main(["replay", str(log), "--check", "--run-info", str(out / "run.json")]) == 0
    assert "500 cycles recomputed; largest torque difference 0 N·m" in capsys.readouterr().out


def test_a_log_format_without_direction_is_refused(tmp_path, capsys) -> None:
    """python-can's CSV keeps no frame direction, so `replay --check` could not use it."""
    args = ["--bus", "virtual", "--channel", virtual_channel(), "--lockstep", "--duration", "1"]
    code = main(["sil", *args, "--out", str(tmp_path / "out"), "--log", str(tmp_path / "f.csv")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "f.csv: a frame log is .log, .asc, .blf" in err[0]


def test_check_reads_a_recording_without_direction(lockstep_run, tmp_path) -> None:
    """`candump -L` writes no R/T flag (python-can then reads every frame as received):
    the controller's frames are known by their IDs, and the recomputation stays exact."""
    lines = lockstep_run.log.read_text().splitlines()
    bare = tmp_path / "candump.log"
    bare.write_text("".join(line.rsplit(" ", 1)[0] + "\n" for line in lines))
    assert all(m.is_rx for m in can.LogReader(str(bare)))
    cfg, spec = load_run_info(lockstep_run.out / "run.json")
    res = check(bare, cfg, spec)
    assert res.cycles == 1000 and res.exact


# --- playback ------------------------------------------------------------------------------
def test_play_sends_every_frame_in_order_with_its_gaps(lockstep_run) -> None:
    channel = virtual_channel()
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    logged = list(can.LogReader(str(lockstep_run.log)))[:600]
    part = lockstep_run.log.parent / "part.log"
    with can.Logger(str(part)) as w:
        for m in logged:
            w.on_message_received(m)
    speed = 4.0
    try:
        start = time.monotonic()
        n = play(part, tx, speed)
        elapsed = time.monotonic() - start
        got = []
        while (m := rx.recv(0.5)) is not None:
            got.append(m)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert n == len(got) == len(logged)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in logged
    ]
    span = logged[-1].timestamp - logged[0].timestamp
    assert elapsed >= 0.8 * span / speed  # it waited (a lower bound only)


# --- plot ----------------------------------------------------------------------------------
PNG = b"\x89PNG\r\n\x1a\n"


def test_plot_with_run_json_writes_the_four_figures(lockstep_run, tmp_path, capsys) -> None:
    out = tmp_path / "plot"
    assert main(["plot", str(lockstep_run.log), "--out", str(out)]) == 0
    names = {"path.png", "errors.png", "torques.png", "slip.png"}
    assert {p.name for p in out.iterdir()} == names
    assert all((out / n).read_bytes()[:8] == PNG for n in names)


def test_plot_without_run_json_writes_path_and_signals(lockstep_run, tmp_path) -> None:
    log = tmp_path / "frames.log"
    shutil.copy(lockstep_run.log, log)
    out = tmp_path / "plot"
    assert main(["plot", str(log), "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {"path.png", "signals.png"}
    assert all(p.read_bytes()[:8] == PNG for p in out.iterdir())


def test_run_json_holds_the_config_and_spec(lockstep_run) -> None:
    info = json.loads((lockstep_run.out / "run.json").read_text())
    cfg, spec = load_run_info(lockstep_run.out / "run.json")
    assert cfg == Config()
    assert info["spec"]["initial_pose"] == list(spec.initial_pose) == [0.5, -0.5, 0.2]


# --- check: every frame the controller sent (issue 13, point 5) ----------------------------
def _edit_log(src: Path, dst: Path, edit) -> None:
    """Rewrite a candump log line by line: `edit(match, line)` -> line(s) to keep."""
    out = []
    for line in src.read_text().splitlines():
        m = LINE.match(line)
        out += edit(m, line) if m else [line]
    dst.write_text("\n".join(out) + "\n")


def _stop_index(lines: list[str]) -> int:
    """The line of the STOPPING heartbeat."""
    for i, line in enumerate(lines):
        m = LINE.match(line)
        if m and int(m["id"], 16) == 0x300 and int(m["data"][:2], 16) & 0xF == 3:
            return i
    raise AssertionError("no STOPPING heartbeat")


@pytest.mark.parametrize("checksum", ["recomputed", "stale"])
def test_stop_frames_edited_to_keep_enable_fail_the_check(
    lockstep_run, tmp_path, capsys, checksum: str
) -> None:
    src = lockstep_run.log
    lines = src.read_text().splitlines()
    stop = _stop_index(lines)
    edited = []
    for i, line in enumerate(lines):
        m = LINE.match(line)
        if i > stop and m and 0x101 <= int(m["id"], 16) <= 0x104:
            msg = can.Message(
                arbitration_id=int(m["id"], 16),
                data=bytes.fromhex(m["data"]),
                is_extended_id=False,
            )
            cmd = PROTOCOL.decode(msg)
            assert isinstance(cmd, TorqueCommand) and not cmd.enable
            if checksum == "recomputed":  # a careful edit: a valid frame with Enable = 1
                data = bytes(PROTOCOL.encode_torque(cmd.wheel, 0.0, True, cmd.counter).data)
            else:  # the Enable bit flipped, the checksum left as it was
                data = bytes(msg.data[:2]) + bytes([msg.data[2] | 0x01]) + bytes(msg.data[3:])
            line = f"({m['ts']}) {m['ch']} {m['id']}#{data.hex().upper()} {m['d']}"
        edited.append(line)
    path = tmp_path / "frames.log"
    path.write_text("\n".join(edited) + "\n")
    shutil.copy(lockstep_run.out / "run.json", tmp_path / "run.json")
    res = check(path, *load_run_info(tmp_path / "run.json"))
    assert not res.exact
    assert res.max_diff_Nm == 0.0  # every RUNNING torque is as recomputed
    assert res.problems
    assert main(["replay", str(path), "--check"]) == 1
    out = capsys.readouterr().out
    assert "after the stop" in out or "no stop frames" in out, out


def test_a_deleted_last_running_cycle_fails_the_check(lockstep_run, tmp_path, capsys) -> None:
    """The frames of the last RUNNING cycle (its rx, torques and SYNC) cut out."""
    lines = lockstep_run.log.read_text().splitlines()
    stop = _stop_index(lines)
    syncs = [
        i
        for i, line in enumerate(lines[:stop])
        if LINE.match(line) and f"{Config().frames.sync:03X}#" in line
    ]
    first, last = syncs[-2] + 1, syncs[-1]  # the lines of the last RUNNING cycle
    kept = lines[:first] + lines[last + 1 :]
    path = tmp_path / "frames.log"
    path.write_text("\n".join(kept) + "\n")
    shutil.copy(lockstep_run.out / "run.json", tmp_path / "run.json")
    res = check(path, *load_run_info(tmp_path / "run.json"))
    assert not res.exact
    assert any("missing" in p for p in res.problems), res.problems
    assert main(["replay", str(path), "--check"]) == 1
    assert "missing" in capsys.readouterr().out


def test_a_log_cut_mid_run_fails_the_check(lockstep_run, tmp_path) -> None:
    """Cut in the middle of a payload: no stop frames, and the cut frame is no set-point."""
    lines = lockstep_run.log.read_text().splitlines()
    i = next(i for i in range(len(lines) // 2, len(lines)) if "101#" in lines[i])
    path = tmp_path / "frames.log"
    cut = lines[i][: lines[i].index("#") + 5]  # two of the four payload bytes
    path.write_text("\n".join([*lines[:i], cut]) + "\n")
    shutil.copy(lockstep_run.out / "run.json", tmp_path / "run.json")
    res = check(path, *load_run_info(tmp_path / "run.json"))
    assert not res.exact
    assert any("without the controller's stop" in p for p in res.problems), res.problems


# --- playback safety (issue 13, point 5) ---------------------------------------------------
def test_replay_of_enabling_frames_onto_can0_needs_the_estop(lockstep_run, capsys) -> None:
    """No bus is opened: the refusal comes first (can0 does not exist here anyway)."""
    assert main(["replay", str(lockstep_run.log), "--bus", "can0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "E-stop" in err and "--i-have-estop" in err, err


def test_which_buses_count_as_simulated() -> None:
    from ssmp_ctrl.runtime.bus import is_simulated

    assert is_simulated({"interface": "virtual", "channel": "x"})
    assert is_simulated({"interface": "udp_multicast", "channel": "239.74.163.2"})
    assert not is_simulated({"interface": "socketcan", "channel": "can-does-not-exist"})
    assert not is_simulated({"interface": "pcan", "channel": "PCAN_USBBUS1"})
    assert not is_simulated({})  # python-can's own configuration decides: may be a robot


def test_replay_onto_a_real_bus_confirmed_ends_with_the_stop_frames(
    lockstep_run, tmp_path, monkeypatch, capsys
) -> None:
    """A log cut mid-run (drives enabled, torque on) replayed onto a bus taken as real;
    a third node on it sees the stop frames last."""
    import ssmp_ctrl.cli.replay as replay_cli

    lines = lockstep_run.log.read_text().splitlines()
    cut = tmp_path / "frames.log"
    cut.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    shutil.copy(lockstep_run.out / "run.json", tmp_path / "run.json")
    monkeypatch.setattr(replay_cli, "is_simulated", lambda kwargs: False)
    channel = virtual_channel()
    bus_args = ["--interface", "virtual", "--channel", channel, "--speed", "50"]
    assert main(["replay", str(cut), *bus_args]) == 2  # not confirmed: nothing sent
    assert "E-stop" in capsys.readouterr().err
    observer = can.Bus(interface="virtual", channel=channel)
    try:
        assert main(["replay", str(cut), *bus_args, "--i-have-estop"]) == 0
        seen = []
        while (msg := observer.recv(0.0)) is not None:
            seen.append(msg)
    finally:
        observer.shutdown()
    assert "then the stop frames" in capsys.readouterr().out
    torques = [f for f in map(PROTOCOL.decode, seen) if isinstance(f, TorqueCommand)]
    assert any(f.enable and f.torque_Nm for f in torques)  # the log drove them
    last = torques[-4:]
    assert sorted(f.wheel for f in last) == [0, 1, 2, 3]
    assert all(not f.enable and f.torque_Nm == 0.0 for f in last)
