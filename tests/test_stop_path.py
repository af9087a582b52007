"""The stop path on a failing bus (issue 13, point 1): the stop frames are retried, one
attempt per period, for `drives.stop_retry_s`, and summary.json says what got out.

Lockstep, in-process on a `virtual` channel; the last frames are observed by a third
node on that channel (a bus of its own that only listens), not taken from our log."""

from __future__ import annotations

import uuid
from pathlib import Path

import can
import pytest

from hil_sim.faults import parse_faults, wrap_controller_bus
from hil_sim.node import start_plant_thread
from ssmp_ctrl.core.trajectory import make_trajectory, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import (
    ControllerState,
    FrameError,
    Heartbeat,
    SsmpProtocol,
    TorqueCommand,
)
from ssmp_ctrl.runtime.session import RunSpec, run_controller

CFG = Config()
PROTOCOL = SsmpProtocol(CFG.frames, CFG.drives.node_ids)
DT = 1.0 / CFG.controller.rate_hz


def _run(tmp_path: Path, fault: str | None, duration_s: float = 1.0):
    """A lockstep SIL run with `fault`; (summary, frames the observer saw on the bus)."""
    specs = parse_faults([fault] if fault else [])
    traj = make_trajectory("circle")
    spec = RunSpec("circle", None, duration_s, offset_start(traj), True)
    channel = f"test-stop-{uuid.uuid4().hex[:12]}"
    raw = can.Bus(interface="virtual", channel=channel)
    observer = can.Bus(interface="virtual", channel=channel)
    plant_bus = can.Bus(interface="virtual", channel=channel)
    plant = start_plant_thread(CFG, plant_bus, spec.initial_pose, True, idle_timeout_s=None)
    try:
        bus = wrap_controller_bus(raw, specs, CFG, True)
        _, summary = run_controller(CFG, bus, traj, spec, tmp_path)  # type: ignore[arg-type]
    finally:
        plant.stop(5.0)
        raw.shutdown()
        plant_bus.shutdown()
    seen = []
    while (msg := observer.recv(0.0)) is not None:
        seen.append(msg)
    observer.shutdown()
    return summary, seen


def _controller_frames(seen: list[can.Message]) -> list:
    out = []
    for msg in seen:
        try:
            frame = PROTOCOL.decode(msg)
        except FrameError:
            continue
        if isinstance(frame, TorqueCommand | Heartbeat):
            out.append(frame)
    return out


def _last_torques(frames: list) -> list[TorqueCommand]:
    return [f for f in frames if isinstance(f, TorqueCommand)][-4:]


@pytest.mark.parametrize(
    ("window_s", "fault_cycles"),
    [(0.002, 1), (0.05, 25), (0.5, 250)],
    ids=["2ms", "50ms", "500ms"],
)
def test_stop_frames_outlast_a_send_outage(tmp_path: Path, window_s: float, fault_cycles: int):
    """`ctrl-send-error@0.5+W`: the run fails at 0.5 s, the stop path keeps trying and
    the drives are disabled once the outage ends; the observer sees Enable = 0 last."""
    summary, seen = _run(tmp_path, f"ctrl-send-error@0.5+{window_s}")
    assert (summary["final_state"], summary["stop_reason"]) == ("FAULT", "SEND_FAILED")
    last = _last_torques(_controller_frames(seen))
    assert sorted(f.wheel for f in last) == [0, 1, 2, 3]
    assert all(not f.enable and f.torque_Nm == 0.0 for f in last), last
    hb = [f for f in _controller_frames(seen) if isinstance(f, Heartbeat)]
    assert ControllerState(hb[-1].state) == ControllerState.FAULT
    sd = summary["shutdown"]
    assert sd["complete"] is True
    assert sd["frames_failed"] > 0
    # disabled in the first attempt after the outage (the run failed in its first cycle)
    assert sd["drives_disabled_after_s"] == pytest.approx((fault_cycles - 1) * DT, abs=1.5 * DT)
    assert sd["attempts"] * DT <= CFG.drives.stop_retry_s + DT


def test_an_outage_longer_than_the_bound_is_reported(tmp_path: Path) -> None:
    """A 2 s outage outlasts stop_retry_s (1 s): the stop path gives up after 1 s of
    attempts and says so; nothing of the stop got out, so the observer's last torque
    frames are the running ones (the drives' own watchdog must act)."""
    summary, seen = _run(tmp_path, "ctrl-send-error@0.5+2", duration_s=3.0)
    sd = summary["shutdown"]
    assert sd["complete"] is False
    assert sd["frames_sent"] == 0
    assert sd["drives_disabled_after_s"] is None
    assert sd["attempts"] == round(CFG.drives.stop_retry_s / DT)
    assert summary["shutdown_errors"]
    last = _last_torques(_controller_frames(seen))
    assert all(f.enable for f in last)


def test_a_working_bus_stops_in_the_first_attempt(tmp_path: Path) -> None:
    summary, seen = _run(tmp_path, "", duration_s=0.2)
    sd = summary["shutdown"]
    assert summary["final_state"] == "STOPPED"
    assert sd == {**sd, "complete": True, "frames_failed": 0, "drives_disabled_after_s": 0.0}
    assert sd["attempts"] == 4  # 3 stop cycles + the final heartbeat and disable
    assert all(not f.enable for f in _last_torques(_controller_frames(seen)))
