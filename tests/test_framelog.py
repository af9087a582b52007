"""Logs you can trust: time order within each cycle, no own echoes logged as received,
relative `.asc` times, the bus's channel on every frame; read back with python-can's
readers and with can-utils' `log2asc` (skipped where can-utils is not installed).
And the log off the hot path: snapshots of sent frames, flushes on a timer, and a log
that a SIGKILL leaves readable up to its last flush."""

from __future__ import annotations

import copy
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from ssmp_ctrl.cli import main
from ssmp_ctrl.runtime.bus import UDP_GROUP
from ssmp_ctrl.runtime.framelog import FrameLog
from ssmp_ctrl.runtime.loop import TxTap
from tests.can_helpers import free_udp_port, run_ssmp, ssmp_env, udp_args, virtual_channel

DRIVERS = ("generic", "cia402", "odrive")


def _msg(t: float, fid: int, rx: bool) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=fid, data=b"\x01", is_extended_id=False,
                       is_rx=rx)  # fmt: skip


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_a_batch_is_written_in_timestamp_order(tmp_path, suffix: str) -> None:
    log = FrameLog(tmp_path / f"f{suffix}", "vcan7")
    for t in (3.0, 1.0, 2.0):
        log.rx(_msg(1000.0 + t, 0x181, True))
    log.tx(_msg(0, 0x101, False), 1000.5)  # sent between the received ones
    log.write_cycle()
    log.close()
    got = list(can.LogReader(str(tmp_path / f"f{suffix}")))
    times = [m.timestamp for m in got]
    assert times == sorted(times)
    assert [m.arbitration_id for m in got] == [0x101, 0x181, 0x181, 0x181]
    assert {m.is_rx for m in got[1:]} == {True} and not got[0].is_rx


def test_asc_times_stay_relative_for_an_early_frame(tmp_path) -> None:
    """A frame stamped before the first one written would be an epoch time in python-can's
    ASCWriter; it is written at the first frame's time instead."""
    path = tmp_path / "f.asc"
    log = FrameLog(path, "can0")
    log.rx(_msg(1_700_000_000.5, 0x181, True))
    log.write_cycle()
    log.rx(_msg(1_700_000_000.2, 0x182, True))  # from before the first frame
    log.rx(_msg(1_700_000_000.9, 0x183, True))
    log.close()
    assert log.clamped == 1
    stamps = [float(m.group(1)) for m in re.finditer(r"^\s*(\d+\.\d+) 1 ", path.read_text(), re.M)]
    assert stamps == pytest.approx([0.0, 0.0, 0.4])


def test_txtap_tells_echoes_by_their_bytes() -> None:
    bus = can.Bus(interface="virtual", channel=virtual_channel())
    try:
        tap = TxTap(bus, None)
        sent = _msg(0, 0x080, False)
        tap.send(sent)
        tap.send(sent)
        echo = _msg(0, 0x080, True)
        assert tap.is_echo(echo) and tap.is_echo(echo)  # one echo per send
        assert not tap.is_echo(echo)  # a third one is somebody else's
        assert not tap.is_echo(_msg(0, 0x081, True))
        # SocketCAN gives is_rx = False to every frame sent on this host (MSG_DONTROUTE),
        # another process's too: only our own bytes make an echo
        assert not tap.is_echo(_msg(0, 0x123, False))
        assert tap.echoes == 2
    finally:
        bus.shutdown()


def _frames(path):
    return list(can.LogReader(str(path)))


@pytest.mark.parametrize("driver", DRIVERS)
def test_lockstep_log_is_in_time_order_on_the_bus_channel(tmp_path, driver: str) -> None:
    out = tmp_path / "out"
    channel = virtual_channel()
    args = ["sil", "--bus", "virtual", "--channel", channel, "--lockstep", "--driver", driver]
    assert main([*args, "--duration", "1", "--out", str(out)]) == 0
    msgs = _frames(out / "frames.log")
    assert_time_ordered_per_cycle(msgs, strict=driver == "generic")
    assert {m.channel for m in msgs} == {channel}


def assert_time_ordered_per_cycle(msgs: list[can.Message], strict: bool) -> None:
    """Each cycle's batch (its received frames, then what it sent) is in time order; the
    log steps back only where a frame received while the previous cycle computed follows
    that cycle's last sent frame. `strict`: not even there (nothing answers off-cycle)."""
    for a, b in itertools.pairwise(msgs):
        if b.timestamp < a.timestamp:
            assert not strict, (a, b)
            assert b.is_rx and not a.is_rx, (a, b)


@pytest.mark.parametrize("driver", DRIVERS)
def test_udp_echoes_are_not_logged_as_received(tmp_path, driver: str) -> None:
    """udp_multicast returns every frame to its sender: none of ours is logged as rx, and
    the log's rx count is the loop's frames_in. The channel is the udp group's."""
    out = tmp_path / "out"
    port = free_udp_port()
    res = run_ssmp(
        ["sil", *udp_args(port), "--lockstep", "--driver", driver, "--duration", "0.5",
         "--out", str(out)],
        ssmp_env(),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    msgs = _frames(out / "frames.log")
    sent = {(m.arbitration_id, bytes(m.data)) for m in msgs if not m.is_rx}
    received = [m for m in msgs if m.is_rx]
    sent_ids = {m.arbitration_id for m in msgs if not m.is_rx}
    assert received and not [m for m in received if m.arbitration_id in sent_ids]
    assert sent  # and the controller did send
    loop = json.loads((out / "summary.json").read_text())["loop"]
    if driver != "cia402":  # its set-up answers (SDO, heartbeats) are logged before the loop
        assert loop["frames_in"] == len(received)
    assert {m.channel for m in msgs} == {UDP_GROUP}
    assert_time_ordered_per_cycle(msgs, strict=False)


@pytest.mark.skipif(shutil.which("log2asc") is None, reason="can-utils' log2asc not installed")
def test_log2asc_reads_every_frame_on_the_bus_channel(tmp_path) -> None:
    out = tmp_path / "out"
    args = ["sil", "--bus", "virtual", "--channel", "vcan3", "--lockstep", "--duration", "0.5"]
    assert main([*args, "--out", str(out)]) == 0
    msgs = _frames(out / "frames.log")
    asc = tmp_path / "frames.asc"
    # log2asc keeps only the frames of the interfaces named: the log's channel
    subprocess.run(["log2asc", "-I", str(out / "frames.log"), "-O", str(asc), "vcan3"], check=True)
    lines = [ln for ln in asc.read_text().splitlines() if re.match(r"^\s*\d+\.\d+ 1 ", ln)]
    assert len(lines) == len(msgs)
    dirs = [ln.split()[3] for ln in lines]
    assert dirs.count("Rx") == sum(m.is_rx for m in msgs)
    assert dirs.count("Tx") == sum(not m.is_rx for m in msgs)
    back = list(can.LogReader(str(asc)))  # and python-can reads log2asc's output
    assert len(back) == len(msgs)


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_a_channel_name_a_numbered_format_cannot_hold(tmp_path, suffix: str) -> None:
    """.asc/.blf number channels from the name's trailing digits (16 bits in BLF): a
    virtual channel named test-421599 is written as the default channel 1, and read."""
    log = FrameLog(tmp_path / f"f{suffix}", "test-421599")
    log.rx(_msg(1000.0, 0x181, True))
    log.close()
    assert len(list(can.LogReader(str(tmp_path / f"f{suffix}")))) == 1


def _on_disk(path: Path) -> list[can.Message]:
    """What another process would read now (python-can's own reader)."""
    return list(can.LogReader(str(path)))


def test_a_reused_message_is_logged_as_it_was_sent(tmp_path) -> None:
    log = FrameLog(tmp_path / "f.log")
    msg = can.Message(arbitration_id=0x101, data=b"\x01\x02", is_extended_id=False)
    log.tx(msg, 1.0)
    msg.data = bytearray(b"\x03\x04")
    log.tx(msg, 2.0)
    log.rx(can.Message(timestamp=3.0, arbitration_id=0x181, data=b"\x05", is_extended_id=False))
    log.close()
    got = _on_disk(tmp_path / "f.log")
    assert [(m.timestamp, m.arbitration_id, bytes(m.data), m.is_rx) for m in got] == [
        (1.0, 0x101, b"\x01\x02", False),
        (2.0, 0x101, b"\x03\x04", False),
        (3.0, 0x181, b"\x05", True),
    ]


def test_frames_reach_the_disk_on_the_flush_timer(tmp_path) -> None:
    path = tmp_path / "f.log"
    log = FrameLog(path, flush_interval_s=0.05)
    for k in range(10):  # 10 cycles of 2 ms: 18 ms, not yet due
        log.tx(can.Message(arbitration_id=0x20, data=bytes([k, 0])), float(k))
        log.write_cycle(now_s=k * 0.002)
    assert _on_disk(path) == []
    log.tx(can.Message(arbitration_id=0x20, data=b"\x0a\x00"), 10.0)
    log.write_cycle(now_s=0.05)  # 50 ms after the oldest unflushed frame
    assert len(_on_disk(path)) == 11 and log.flushes == 1
    log.tx(can.Message(arbitration_id=0x20, data=b"\x0b\x00"), 11.0)
    log.write_cycle(now_s=0.06)
    assert len(_on_disk(path)) == 11  # the next one waits for its own 50 ms
    log.close()
    assert len(_on_disk(path)) == 12


def test_a_killed_run_leaves_its_log_readable_up_to_the_last_flush(tmp_path) -> None:
    """SIGKILL a running `ssmp sil`: every line on disk parses, the last is whole, and
    the newest frame is at most 100 ms older than the kill. (Lockstep: frames flow
    without pause however loaded the machine, and no watchdog ends the run first; the
    flush timer is on the monotonic clock either way.)"""
    out = tmp_path / "out"
    cmd = [
        sys.executable, "-m", "ssmp_ctrl.cli", "sil", "--bus", "virtual", "--lockstep",
        "--channel", virtual_channel(), "--duration", "600", "--out", str(out),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = out / "frames.log"
    try:
        give_up = time.monotonic() + 30
        while not (log.exists() and log.stat().st_size > 0):
            assert proc.poll() is None and time.monotonic() < give_up, "no log written"
            time.sleep(0.05)
        time.sleep(1.0)  # running by now
        assert proc.poll() is None, "the run ended before the kill"
        killed_at = time.time()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = log.read_text()
    assert text.endswith("\n")
    frames = _on_disk(log)
    assert len(frames) == text.count("\n") > 100
    newest = max(m.timestamp for m in frames)
    assert killed_at - newest <= 0.1, f"newest frame on disk {killed_at - newest:.3f} s old"


def test_candump_lines_are_python_cans_own(tmp_path) -> None:
    """`.log` lines are formatted by FrameLog itself (a third of the writer's cost): the
    same text as python-can's CanutilsLogWriter gives for the same frames, in order,
    classic and FD (with and without BRS), 11- and 29-bit, received and sent, remote and
    error frames, and a frame stamped before the first."""
    rx = [
        can.Message(timestamp=10.5, arbitration_id=0x181, data=b"\x01\xab", is_extended_id=False),
        can.Message(timestamp=10.25, arbitration_id=0x1ABCDEF0, data=b"", is_extended_id=True),
        can.Message(timestamp=10.75, arbitration_id=0x182, is_extended_id=False,
                    is_remote_frame=True, dlc=2),
        can.Message(timestamp=10.8, is_error_frame=True),
        can.Message(timestamp=10.9, arbitration_id=0x190, data=bytes(range(12)), is_fd=True,
                    bitrate_switch=True, is_extended_id=False),
        can.Message(timestamp=10.95, arbitration_id=0x191, data=bytes(16), is_fd=True,
                    is_extended_id=False, error_state_indicator=True),
    ]  # fmt: skip
    tx = [
        (can.Message(arbitration_id=0x101, data=b"\x00\x10", is_extended_id=False), 10.6),
        (can.Message(arbitration_id=0x120, data=bytes(range(12)), is_fd=True,
                     bitrate_switch=False, is_extended_id=False), 10.7),
    ]  # fmt: skip
    log = FrameLog(tmp_path / "ours.log", "vcan3")
    for m in rx:
        log.rx(copy.copy(m))
    for m, t in tx:
        log.tx(m, t)
    log.write_cycle()
    log.rx(can.Message(timestamp=9.0, arbitration_id=0x183, data=b"\x02", is_extended_id=False))
    log.close()
    # python-can's writer on the same frames in the same (time) order
    theirs = tmp_path / "theirs.log"
    writer = can.CanutilsLogWriter(str(theirs), channel="vcan3")
    expect = [copy.copy(m) for m in rx]
    for m, t in tx:
        c = copy.copy(m)
        c.timestamp, c.is_rx = t, False
        expect.append(c)
    expect.sort(key=lambda m: m.timestamp)
    expect.append(
        can.Message(timestamp=9.0, arbitration_id=0x183, data=b"\x02", is_extended_id=False)
    )
    for m in expect:
        m.channel = "vcan3"
        writer.on_message_received(m)
    writer.stop()
    assert (tmp_path / "ours.log").read_text() == theirs.read_text()
    assert log.clamped == 1  # the frame at 9.0, before the first one (10.25)
