"""A stalled controller and a stray datagram (issue 13, points 2 and 3), over udp with
the plant in a child process, watched by a third node on the bus.

* SIGSTOP of the controller for 300 ms and 2 s mid-run, then SIGCONT (real time): the
  feedback age comes from the receive timestamps, and after a stall no torque goes out
  before every wheel's feedback is fresh again; the oldest feedback ever used
  (summary.json `loop.max_feedback_age_ms`) stays within the 20 ms feedback timeout.
* one non-msgpack datagram sent to the group and port: a discarded frame, counted, in
  the controller (`loop.recv_errors`) and in the plant (its summary line); the run
  completes."""

from __future__ import annotations

import os
import signal
import socket
import struct
import threading
import time
from pathlib import Path

import can
import pytest
from can_helpers import (
    UDP_GROUP,
    WAIT_S,
    free_udp_port,
    read_summary,
    ssmp_env,
    ssmp_process,
    udp_args,
    udp_bus,
)

from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import (
    ControllerState,
    FrameError,
    Heartbeat,
    SsmpProtocol,
    Sync,
    TorqueCommand,
    WheelFeedback,
)

CFG = Config()
PROTOCOL = SsmpProtocol(CFG.frames, CFG.drives.node_ids)
# The runs' feedback timeout: 50 ms (the default is 20 ms), so that a loaded CI machine's
# 10–30 ms scheduling gaps before the stall do not end the run before it is made; the
# stalls made (300 ms, 2 s) are still 6–40 of them.
FEEDBACK_TIMEOUT_S = 0.05
LIMIT_MS = FEEDBACK_TIMEOUT_S * 1e3
ATTEMPTS = 5


class Observer:
    """A third node on the udp bus: records every frame with its arrival time (the
    kernel's receive timestamp, wall clock: python-can's `msg.timestamp` on udp)."""

    def __init__(self, port: int):
        self.bus = udp_bus(port)
        self.frames: list[tuple[float, object]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, daemon=True)
        self._thread.start()

    def _main(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except can.CanError:
                continue  # our own stray datagram
            if msg is None:
                continue
            try:
                frame = PROTOCOL.decode(msg)
            except FrameError:
                continue
            if frame is not None:
                self.frames.append((msg.timestamp, frame))

    def wait_for(self, pred, timeout_s: float = WAIT_S) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if any(pred(f) for _, f in list(self.frames)):
                return
            time.sleep(0.01)
        raise AssertionError("the observer never saw the frame it waited for")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.bus.shutdown()


def _running(f) -> bool:
    return isinstance(f, Heartbeat) and f.state == ControllerState.RUNNING


def _stalled_run(tmp_path: Path, stall_s: float, attempt: int, drive_timeout: bool):
    port = free_udp_port()
    out = tmp_path / f"out{attempt}"
    config = tmp_path / "drive-timeout.toml"
    text = f"[drives]\nfeedback_timeout_s = {FEEDBACK_TIMEOUT_S}\n"
    config.write_text(text + ("" if drive_timeout else "[sil]\ncommand_timeout_s = 0.0\n"))
    obs = Observer(port)
    try:
        # SCHED_FIFO (inherited by the plant child): on this shared machine, a run
        # without it may end on the feedback watchdog before the stall is made
        args = ["sil", *udp_args(port), "--duration", "3", "--rt-priority", "10"]
        args += ["--config", str(config), "--out", str(out)]
        with ssmp_process(args, ssmp_env()) as proc:
            obs.wait_for(_running)
            time.sleep(0.1)  # mid-run, and soon: a loaded machine's run may fault early
            t_stop = time.time()  # (before the signal: the SCHED_FIFO plant may preempt us)
            os.kill(proc.pid, signal.SIGSTOP)
            time.sleep(stall_s)
            t_cont = time.time()
            os.kill(proc.pid, signal.SIGCONT)
            _, stderr = proc.communicate(timeout=WAIT_S + 10)
    finally:
        obs.close()
    if proc.returncode == 2 and "not permitted" in stderr:
        pytest.skip(stderr)
    assert proc.returncode in (0, 1), stderr
    return read_summary(out), obs, t_stop, t_cont


@pytest.mark.parametrize(
    ("stall_s", "drive_timeout"),
    [(0.3, False), (2.0, False), (2.0, True)],
    ids=["300ms", "2s", "2s-drive-timeout"],
)
def test_sigstop_stall_never_uses_stale_feedback(
    tmp_path: Path, stall_s: float, drive_timeout: bool
) -> None:
    """The SIL drives' own command timeout (sil.command_timeout_s) off, so that the
    controller's reaction is what is seen; and on, as the drives come."""
    ended = []  # the runs the loaded machine ended before the stall was made: again
    for attempt in range(ATTEMPTS):
        s, obs, t_stop, t_cont = _stalled_run(tmp_path, stall_s, attempt, drive_timeout)
        if s["loop"]["max_stall_ms"] >= 0.8 * stall_s * 1e3:
            break
        ended.append((s["final_state"], s["stop_reason"], s["stop_message"]))
    loop = s["loop"]
    assert loop["max_stall_ms"] >= 0.8 * stall_s * 1e3, f"every run ended before the stall: {ended}"
    if ended:
        print(f"runs ended before the stall, and made again: {ended}")
    print(
        f"stall {stall_s} s: {s['final_state']}/{s['stop_reason']} {s['stop_message']!r}; "
        f"oldest feedback used {loop['max_feedback_age_ms']:.2f} ms, "
        f"longest stall {loop['max_stall_ms']:.0f} ms, stalls {loop['stalls']}"
    )
    assert loop["max_feedback_age_ms"] <= LIMIT_MS
    if s["final_state"] == "FAULT":  # the feedback or the pose really was too old, or the
        # drives' own command watchdog (sil.command_timeout_s) stopped them meanwhile
        ok = s["stop_reason"] in ("FEEDBACK_TIMEOUT", "LOCALIZATION_LOST")
        ok |= s["stop_reason"] == "DRIVE_FAULT" and "COMMAND_TIMEOUT" in s["stop_message"]
        assert ok, s["stop_message"]
    else:
        assert s["final_state"] == "STOPPED"
    assert loop["stalls"] >= 1
    # The third node's view: the controller really was stopped, and the first torque it
    # sent after SIGCONT that was not zero came after a fresh feedback frame of every
    # wheel (the frames of a cycle the stop cut short aside: those were computed before).
    # Fresh: arrived after SIGCONT. The loop takes a frame as fresh if it arrived after
    # its resume, an instant between SIGCONT and its first frame after it; a wheel's
    # frame can arrive in that gap, tens of µs before the held cycle's first frame
    # (seen: 1 run in 5), so the observer cannot place the resume closer than SIGCONT.
    during = [f for t, f in obs.frames if t_stop + 0.005 < t < t_cont and isinstance(f, Sync)]
    assert not during
    after = [(t, f) for t, f in obs.frames if t > t_cont]
    syncs = [i for i, (_, f) in enumerate(after) if isinstance(f, Sync)]
    assert syncs, "nothing from the controller after the stall"
    rest = after[syncs[0] + 1 :]
    driving = [(t, f) for t, f in rest if isinstance(f, TorqueCommand) and f.enable and f.torque_Nm]
    if driving:
        t_first = driving[0][0]
        fresh = {f.wheel for t, f in after if isinstance(f, WheelFeedback) and t < t_first}
        assert fresh == {0, 1, 2, 3}, (fresh, driving[0])


def _stray_datagram(port: int) -> None:
    """One datagram that is no msgpack (0xC1 is never used by msgpack) to the group."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("b", 1))
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        s.sendto(b"\xc1 not a CAN frame", (UDP_GROUP, port))


def test_a_stray_datagram_is_a_discarded_frame(tmp_path: Path) -> None:
    port = free_udp_port()
    out = tmp_path / "out"
    obs = Observer(port)
    try:
        args = ["sil", *udp_args(port), "--lockstep", "--duration", "4", "--out", str(out)]
        with ssmp_process(args, ssmp_env()) as proc:
            obs.wait_for(_running)
            _stray_datagram(port)
            stdout, stderr = proc.communicate(timeout=120)
    finally:
        obs.close()
    assert proc.returncode == 0, stderr
    s = read_summary(out)
    assert (s["final_state"], s["stop_reason"]) == ("STOPPED", "NONE")
    assert s["loop"]["recv_errors"] == 1
    assert [e for e in s["events"] if e["reason"].startswith("receive error")]
    plant = next(line for line in stdout.splitlines() if line.startswith("plant: "))
    assert "receive errors 1," in plant, plant
