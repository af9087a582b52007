"""Orphans and leftovers (issue 13, point 4), with `ssmp sil` in real subprocesses over
udp: the plant child dies with its parent (SIGKILL, or SIGTERM during start-up); a
second Ctrl-C soon after the first gives exit 130, a summary and no traceback; a frame
log on a full disk (/dev/full) gives one line, a summary and the stop frames, seen by a
third node on the bus."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from pathlib import Path

import can
import pytest
from can_helpers import (
    WAIT_S,
    free_udp_port,
    read_summary,
    ssmp_env,
    ssmp_process,
    udp_args,
    udp_bus,
)

from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import FrameError, SsmpProtocol, TorqueCommand

PROTOCOL = SsmpProtocol(Config().frames, Config().drives.node_ids)


def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError):
                stat = Path(f"/proc/{entry}/stat").read_text()
                if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                    kids.append(int(entry))
    return kids


def _alive(pid: int) -> bool:
    """Running and not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _wait_child(proc, timeout_s: float = WAIT_S) -> int:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        kids = _children(proc.pid)
        if kids:
            return kids[0]
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.005)
    raise AssertionError("no plant child appeared")


def _gone_after(pid: int, timeout_s: float = 10.0) -> float:
    t0 = time.monotonic()
    while _alive(pid):
        assert time.monotonic() - t0 < timeout_s, f"plant child {pid} still running"
        time.sleep(0.005)
    return time.monotonic() - t0


def _wait_log(proc, out: Path, size: float = 1e5) -> None:
    """Until the frame log holds about 0.4 s of RUNNING cycles."""
    log = out / "frames.log"
    end = time.monotonic() + WAIT_S
    while not (log.exists() and log.stat().st_size > size):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < end, "the run never got going"
        time.sleep(0.02)


def test_sigkill_of_sil_ends_the_plant_child(tmp_path: Path) -> None:
    out = tmp_path / "out"
    # SCHED_FIFO, or on this shared machine the run may end on its watchdog first
    args = ["sil", *udp_args(free_udp_port()), "--duration", "30", "--rt-priority", "10"]
    with ssmp_process([*args, "--out", str(out)], ssmp_env()) as proc:
        child = _wait_child(proc)
        _wait_log(proc, out)  # RUNNING: the platform is moving
        os.kill(proc.pid, signal.SIGKILL)
        gone_s = _gone_after(child)
    print(f"plant child gone {gone_s * 1e3:.0f} ms after the SIGKILL of its parent")


def test_sigterm_during_start_up_ends_the_plant_child(tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = ["sil", *udp_args(free_udp_port()), "--duration", "30", "--out", str(out)]
    with ssmp_process(args, ssmp_env()) as proc:
        child = _wait_child(proc)  # the child is importing; the parent spawns or waits
        t0 = time.monotonic()
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=WAIT_S)
        exit_s = time.monotonic() - t0
        gone_s = _gone_after(child, 1.0)  # the parent waited for it
    print(
        f"SIGTERM in start-up: parent exit after {exit_s * 1e3:.0f} ms (rc {proc.returncode}), "
        f"plant child gone {gone_s * 1e3:.0f} ms after that"
    )
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert err.strip().count("\n") == 0, err


@pytest.mark.parametrize("gap_ms", [15, 40, 80])
def test_a_second_ctrl_c_soon_after_the_first(tmp_path: Path, gap_ms: int) -> None:
    """Both SIGINTs to the whole process group, as a terminal sends them."""
    out = tmp_path / "out"
    args = ["sil", *udp_args(free_udp_port()), "--lockstep", "--duration", "60"]
    with ssmp_process([*args, "--out", str(out)], ssmp_env()) as proc:
        _wait_log(proc, out)
        os.killpg(proc.pid, signal.SIGINT)
        time.sleep(gap_ms / 1e3)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    s = read_summary(out)
    assert (s["final_state"], s["stop_reason"]) == ("STOPPED", "SIGNAL")


class _Observer:
    def __init__(self, port: int):
        self.bus = udp_bus(port)
        self.torques: list[TorqueCommand] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, daemon=True)
        self._thread.start()

    def _main(self) -> None:
        while not self._stop.is_set():
            with contextlib.suppress(can.CanError, FrameError):
                msg = self.bus.recv(0.05)
                frame = None if msg is None else PROTOCOL.decode(msg)
                if isinstance(frame, TorqueCommand):
                    self.torques.append(frame)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_frame_log_on_a_full_disk(tmp_path: Path) -> None:
    full = tmp_path / "full.log"
    full.symlink_to("/dev/full")
    out = tmp_path / "out"
    port = free_udp_port()
    obs = _Observer(port)
    try:
        args = ["sil", *udp_args(port), "--lockstep", "--duration", "2", "--log", str(full)]
        with ssmp_process([*args, "--out", str(out)], ssmp_env()) as proc:
            _, err = proc.communicate(timeout=120)
        time.sleep(0.2)
    finally:
        obs.close()
    assert proc.returncode == 2, err
    assert err.count("\n") == 1 and err.startswith("ssmp: error: "), err
    assert "No space left on device" in err
    s = read_summary(out)
    assert s["final_state"] == "FAULT" and "frame log" in s["stop_message"]
    assert "No space left on device" in s["frame_log_error"]
    last = obs.torques[-4:]
    assert sorted(f.wheel for f in last) == [0, 1, 2, 3], obs.torques[-8:]
    assert all(not f.enable and f.torque_Nm == 0.0 for f in last)
    assert s["shutdown"]["complete"] is True
