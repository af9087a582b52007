"""The packed and fd frame sets in use: the protocol's encoders, the generic driver's
`MultiWheelDriver`, the SIL plant's emulated dual-axis drives (command timeout
included), and lockstep SIL runs over `virtual` and udp_multicast against the
classic set and `ssmp simulate`.

The codec's bit-for-bit comparison with cantools covers these DBCs too
(tests/test_codec.py); the DBC design and bus loads are tests/test_framesets.py.
"""

from __future__ import annotations

import dataclasses
import math
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from can_helpers import (
    lockstep_master,
    read_frames,
    read_summary,
    run_in_process,
    spec_for,
    ssmp_env,
    ssmp_process,
    tx_frames,
    udp_args,
)

from drivers.generic import GenericDriver, MultiWheelDriver
from hil_sim.node import PlantNode
from ssmp_ctrl.cli import main
from ssmp_ctrl.core.record import COLUMNS
from ssmp_ctrl.errors import BusError, ConfigError
from ssmp_ctrl.params import Bus, Config, Drives, Sil, config_from_dict
from ssmp_ctrl.protocol.frames import (
    DriveFault,
    DriveFeedback,
    DriveState,
    DriveStatus,
    SsmpProtocol,
    TorqueCommands,
    WheelFeedback,
    protocol_for,
)
from ssmp_ctrl.protocol.framesets import STATUS_EVERY
from ssmp_ctrl.runtime.bus import check_fd
from ssmp_ctrl.runtime.session import make_driver

NEW_SETS = ("packed", "fd")


def _cfg(frame_set: str, **kw) -> Config:
    c = Config(**kw)
    return dataclasses.replace(c, drives=dataclasses.replace(c.drives, frame_set=frame_set))


class _Sink:
    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(can.Message(
            arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=False,
            is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
        ))  # fmt: skip


def _fbs(state: int = 1, codes=(0, 0, 0, 0), counter: int = 3) -> list[WheelFeedback]:
    return [
        WheelFeedback(w, 100 * w + 7, 1.5 - w, 2.0 * w - 3, state, codes[w], counter)
        for w in range(4)
    ]


# --- protocol -------------------------------------------------------------------------------
@pytest.mark.parametrize("frame_set", NEW_SETS)
def test_one_command_frame_carries_the_four_wheels(frame_set: str) -> None:
    p = SsmpProtocol(frame_set=frame_set)
    (msg,) = p.encode_torques([1.0, -2.5, 300.0, -400.0], [True, False, True, True], 21)
    assert msg.arbitration_id == 0x100 and msg.is_fd is (frame_set == "fd")
    assert msg.bitrate_switch is (frame_set == "fd")
    cmds = p.decode(msg)
    assert isinstance(cmds, TorqueCommands)
    step = 0.16 if frame_set == "packed" else 0.01
    got = [(c.wheel, c.enable, c.counter) for c in cmds.commands]
    assert got == [(0, True, 5), (1, False, 5), (2, True, 5), (3, True, 5)]
    torques = [c.torque_Nm for c in cmds.commands]
    assert torques[:3] == pytest.approx([1.0, -2.5, 300.0], abs=step / 2 + 1e-9)
    assert torques[3] == pytest.approx(-327.68)  # clamped to the DBC range, never wrapped
    with pytest.raises(ValueError, match="classic-set frame"):
        p.encode_torque(0, 1.0, True, 0)


def test_packed_feedback_and_status() -> None:
    p = SsmpProtocol(frame_set="packed")
    assert p.encoder_modulo == 1024
    fast = p.encode_feedbacks(_fbs(), status=False)
    assert [m.arbitration_id for m in fast] == [0x181, 0x182]
    with_status = p.encode_feedbacks(_fbs(codes=(0, 4, 0, 0)), status=True, status_counter=9)
    assert [m.arbitration_id for m in with_status] == [0x1C1, 0x1C2, 0x181, 0x182]
    status = p.decode(with_status[0])
    assert status == DriveStatus((0, 1), (-3.0, -1.0), (0, 4), 9)
    fb = p.decode(with_status[3])
    assert isinstance(fb, DriveFeedback)
    (a, b) = fb.feedback
    assert (a.wheel, a.encoder_count, a.drive_state, a.counter) == (2, 207, 1, 3)
    assert a.speed_rad_s == pytest.approx(-0.5, abs=0.002) and math.isnan(a.torque_Nm)
    assert (b.wheel, b.encoder_count, b.fault_code) == (3, 307, -1)


def test_fd_feedback_has_every_classic_field() -> None:
    p, classic = SsmpProtocol(frame_set="fd"), SsmpProtocol()
    fbs = _fbs(codes=(1, 2, 3, 4))
    msgs = p.encode_feedbacks(fbs)
    assert [(m.arbitration_id, len(m.data), m.is_fd) for m in msgs] == [
        (0x181, 16, True), (0x182, 16, True),
    ]  # fmt: skip
    got = [fb for m in msgs for fb in p.decode(m).feedback]  # type: ignore[union-attr]
    assert got == [classic.decode(m) for m in classic.encode_feedbacks(fbs)]


# --- driver ---------------------------------------------------------------------------------
@pytest.mark.parametrize("frame_set", ["classic", *NEW_SETS])
def test_make_driver_picks_the_frame_set(frame_set: str) -> None:
    cfg = _cfg(frame_set)
    drv = make_driver(cfg, _Sink(), protocol_for(cfg))
    assert type(drv) is (GenericDriver if frame_set == "classic" else MultiWheelDriver)


def _driver(frame_set: str) -> tuple[MultiWheelDriver, SsmpProtocol, _Sink]:
    cfg = _cfg(frame_set)
    p, sink = protocol_for(cfg), _Sink()
    drv = make_driver(cfg, sink, p)
    assert isinstance(drv, MultiWheelDriver)
    return drv, p, sink


@pytest.mark.parametrize("frame_set", NEW_SETS)
def test_driver_reads_both_wheels_of_a_drive_frame(frame_set: str) -> None:
    drv, p, _ = _driver(frame_set)
    for msg in p.encode_feedbacks(_fbs(), status=True, status_counter=0):
        assert drv.handle(msg, 1.0)
    assert drv.ready() and drv.rejected == 0
    for w, wheel in enumerate(drv.wheels):
        assert wheel.speed_rad_s == pytest.approx(1.5 - w, abs=0.002)
        assert wheel.torque_Nm == pytest.approx(2.0 * w - 3)
        assert (wheel.counter, wheel.frames, wheel.received_s) == (3, 1, 1.0)
        assert wheel.angle_rad == pytest.approx((100 * w + 7) * 2 * math.pi / 4096)


def test_packed_fault_comes_with_its_reason_and_is_reset_per_wheel() -> None:
    """The drive sends its status at once on a fault-code change, before the fast frame
    that says FAULT: the driver names the reason, and `enable` resets only that wheel."""
    drv, p, sink = _driver("packed")
    fbs = _fbs()
    fbs[1] = dataclasses.replace(fbs[1], drive_state=int(DriveState.FAULT), fault_code=4)
    for msg in p.encode_feedbacks(fbs, status=True):
        drv.handle(msg, 1.0)
    assert [w.fault for w in drv.wheels] == [
        None,
        "drive reports FAULT (COMMAND_TIMEOUT)",
        None,
        None,
    ]
    drv.enable()
    cmds = p.decode(sink.sent[-1])
    assert [c.enable for c in cmds.commands] == [True, False, True, True]  # type: ignore[union-attr]


@pytest.mark.parametrize("frame_set", NEW_SETS)
def test_a_bad_drive_frame_counts_for_both_its_wheels(frame_set: str) -> None:
    drv, p, _ = _driver(frame_set)
    msg = p.encode_feedbacks(_fbs())[-1]  # the right drive's feedback
    bad = bytearray(msg.data)
    bad[0] ^= 0x01
    bad_msg = can.Message(arbitration_id=0x182, data=bad, is_fd=msg.is_fd, is_extended_id=False)
    assert drv.handle(bad_msg, 1.0)
    assert [w.bad_in_row for w in drv.wheels] == [0, 0, 1, 1] and drv.rejected == 1
    fast = [dataclasses.replace(f, speed_rad_s=31.0) if f.wheel == 0 else f for f in _fbs()]
    drv.handle(p.encode_feedbacks(fast)[0], 2.0)  # 31 rad/s > safety.max_wheel_speed_rad_s
    assert [w.bad_in_row for w in drv.wheels] == [1, 1, 1, 1] and drv.rejected == 2
    assert all(w.frames == 0 for w in drv.wheels)


@pytest.mark.parametrize("frame_set", NEW_SETS)
def test_write_sends_one_frame_and_setpoints_reads_four(frame_set: str) -> None:
    drv, _, sink = _driver(frame_set)
    drv.write((1.0, 2.0, -3.0, 4.0), True)
    drv.disable()
    assert len(sink.sent) == 2 and {m.arbitration_id for m in sink.sent} == {0x100}
    points = drv.setpoints(sink.sent[0])
    assert [w for w, _ in points] == [0, 1, 2, 3]
    assert [t for _, t in points] == pytest.approx([1.0, 2.0, -3.0, 4.0], abs=0.081)
    assert drv.setpoints(sink.sent[1]) == []  # disabled: no set-point
    assert drv.quantised(2, -3.0) == points[2][1]


# --- config and bus ---------------------------------------------------------------------------
def test_frame_sets_belong_to_the_generic_driver() -> None:
    with pytest.raises(ConfigError, match="frame_set"):
        config_from_dict({"drives": {"driver": "cia402", "frame_set": "packed"}})
    assert Drives(frame_set="fd").frame_set == "fd"


def test_fd_needs_an_fd_bus() -> None:
    with pytest.raises(BusError, match="--fd"):
        check_fd("fd", Bus(bus="virtual"))
    check_fd("fd", Bus(bus="virtual", fd=True))
    check_fd("packed", Bus(bus="virtual"))
    assert main(["sil", "--bus", "virtual", "--frame-set", "fd", "--duration", "0.1"]) == 2


# --- the SIL plant ---------------------------------------------------------------------------
class _Collect:
    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None) -> None:
        self.sent.append(msg)


def test_plant_sends_packed_status_every_tenth_feedback_and_on_a_fault() -> None:
    bus = _Collect()
    node = PlantNode(bus, _cfg("packed"))  # type: ignore[arg-type]
    for _ in range(2 * STATUS_EVERY):
        node.send_feedback()
    ids = [m.arbitration_id for m in bus.sent]
    per = [ids[i : i + 2] for i in range(0, len(ids), 2)]
    assert per.count([0x1C1, 0x1C2]) == 2 and len(ids) == 2 * (2 * STATUS_EVERY + 2)
    bus.sent.clear()
    node.inject_fault(3, DriveFault.OVERTEMP)
    node.send_feedback()
    status = [node.protocol.decode(m) for m in bus.sent[:2]]
    assert status[1] == DriveStatus((2, 3), (0.0, 0.0), (0, 2), 2)


@pytest.mark.parametrize("frame_set", NEW_SETS)
def test_lockstep_drives_time_out_without_commands(frame_set: str) -> None:
    """SYNCs go on, the one command frame stops: the 11th period without one (22 ms >
    20 ms) answers FAULT COMMAND_TIMEOUT with zero torque on every wheel."""
    cfg = _cfg(frame_set, sil=Sil(torque_lag_s=0.0, command_timeout_s=0.02))
    cfg = dataclasses.replace(cfg, bus=Bus(fd=True))
    p = protocol_for(cfg)
    status: dict[int, tuple[float, int]] = {}  # packed: torque and fault code, when sent

    def answers_of(cycle: int) -> dict[int, tuple[int, int, float]]:
        def is_answer(f) -> bool:
            return isinstance(f, DriveFeedback) and f.feedback[0].counter == (cycle + 1) & 0xF

        def done(frames) -> bool:
            return len({fb.wheel for f in frames if is_answer(f) for fb in f.feedback}) == 4

        got: dict[int, tuple[int, int, float]] = {}
        for frame in sync(p.encode_sync(cycle), done):
            if isinstance(frame, DriveStatus):
                for w, t, c in zip(frame.wheels, frame.torque_Nm, frame.fault_code):
                    status[w] = (t, c)
            if is_answer(frame):
                for fb in frame.feedback:
                    t, c = (
                        status[fb.wheel] if frame_set == "packed" else (fb.torque_Nm, fb.fault_code)
                    )
                    got[fb.wheel] = (fb.drive_state, c, t)
        return got

    with lockstep_master(cfg, p.decode) as (master, sync):
        master.send(p.encode_torques([10.0] * 4, [True] * 4, 0)[0])
        answers = [answers_of(c) for c in range(12)]
    # packed: the fast frame says the state every cycle; the measured torque comes with
    # the status frames (every 10th feedback, and at once with the fault code); 10 N·m
    # is 62.5 steps of 0.16 N·m: 9.92 N·m after rounding half to even
    torque = 9.92 if frame_set == "packed" else 10.0
    enabled = (int(DriveState.ENABLED), int(DriveFault.NONE))
    timed_out = (int(DriveState.FAULT), int(DriveFault.COMMAND_TIMEOUT), 0.0)
    assert all({w: a[w][:2] for w in a} == {w: enabled for w in range(4)} for a in answers[:10])
    assert all(a == {w: timed_out for w in range(4)} for a in answers[10:])
    seen = [a[0][2] for a in answers[:10]]
    assert seen[-1] == pytest.approx(torque)
    if frame_set == "fd":
        assert seen == pytest.approx([torque] * 10)


class _TimedOutDrives(PlantNode):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        for m in self.motors:
            m.set_fault(DriveFault.COMMAND_TIMEOUT)


@pytest.mark.slow
@pytest.mark.parametrize("frame_set", NEW_SETS)
def test_a_new_controller_resets_timed_out_drives_and_runs(tmp_path: Path, frame_set) -> None:
    cfg = _cfg(frame_set)
    run = run_in_process(cfg, spec_for(0.5), tmp_path, node_cls=_TimedOutDrives)
    assert run.result.state.name == "STOPPED", run.result.message
    cmds = tx_frames(read_frames(run.log, protocol_for(cfg)), TorqueCommands)
    assert [c.enable for c in cmds[0].commands] == [False] * 4  # the reset first
    assert all(c.enable for c in cmds[1].commands)  # then enable


# --- lockstep SIL, 1 kHz: what the sets were made for --------------------------------------------
SETTINGS = (
    "--trajectory", "circle", "--duration", "10", "--initial", "0.5,-0.5,0.2",
    "--rate", "1000", "--plant-friction", "coulomb", "--controller-friction", "coulomb",
)  # fmt: skip
# Against `ssmp simulate` as tests/test_sil.py does (its tolerances, but the peak torque:
# at 1 kHz the 1 ms torque lag of the SIL drives is a whole period, and the first
# cycles' peak is 241.9 N·m in SIL with every set, 219.1 N·m offline). Measured: the fd
# run is the classic run bit for bit (same resolutions); packed differs from classic by
# at most one LSB of SSMP_LocPose along the path (1 mm, 1e-4 rad... 3e-4 rad) and
# 0.2 mm in the final position error.
TOLERANCE = {
    "rms_position_error_m": 1e-3,
    "final_position_error_m": 1e-3,
    "max_position_error_m": 1e-3,
    "final_abs_heading_error_rad": 1e-3,
    "max_abs_lateral_slip_mps": 1e-3,
}
PATH_TOLERANCE = {"x_m": 3e-3, "y_m": 3e-3, "phi_rad": 2e-3}


def _series(out: Path) -> np.ndarray:
    return np.loadtxt(out / "timeseries.csv", delimiter=",", skiprows=1, ndmin=2)


@pytest.fixture(scope="module")
def one_khz(tmp_path_factory):
    """The 10 s circle at 1 kHz: offline, lockstep over virtual with each frame set, and
    packed and fd lockstep over udp_multicast (controller and plant in two processes,
    each on a port of its own) running meanwhile."""
    from can_helpers import free_udp_port

    base = tmp_path_factory.mktemp("one-khz")
    out = {name: base / name for name in ("simulate", "classic", *NEW_SETS)}
    udp = {name: base / f"udp-{name}" for name in NEW_SETS}
    with (
        ssmp_process(
            ["sil", *udp_args(free_udp_port()), "--lockstep", *SETTINGS,
             "--frame-set", "packed", "--out", str(udp["packed"])],
            ssmp_env(),
        ) as p1,
        ssmp_process(
            ["sil", *udp_args(free_udp_port()), "--fd", "--lockstep", *SETTINGS,
             "--frame-set", "fd", "--out", str(udp["fd"])],
            ssmp_env(),
        ) as p2,
    ):  # fmt: skip
        assert main(["simulate", *SETTINGS, "--out", str(out["simulate"])]) == 0
        for name in ("classic", *NEW_SETS):
            fd = ["--fd"] if name == "fd" else []
            args = ["sil", "--bus", "virtual", "--channel", f"1khz-{uuid.uuid4().hex[:8]}"]
            assert main([*args, *fd, "--lockstep", *SETTINGS, "--frame-set", name,
                         "--out", str(out[name])]) == 0  # fmt: skip
        stdout = {}
        for name, proc in (("packed", p1), ("fd", p2)):
            so, err = proc.communicate(timeout=300)
            assert proc.returncode == 0, f"{name} over udp: {err}{so[-2000:]}"  # FAULT: why
            stdout[name] = so
    return {**out, **{f"udp-{k}": v for k, v in udp.items()}, "stdout": stdout}


@pytest.mark.slow
@pytest.mark.parametrize("frame_set", NEW_SETS)
def test_lockstep_1khz_tracks_as_offline(one_khz, frame_set: str) -> None:
    sil, sim = read_summary(one_khz[frame_set]), read_summary(one_khz["simulate"])
    assert (sil["final_state"], sil["stop_reason"]) == ("STOPPED", "NONE")
    assert sil["loop"]["lockstep"] is True and sil["loop"]["frames_rejected"] == 0
    assert sil["cycles"] == sim["cycles"] == 10000 and sil["diverged"] is False
    for key, tol in TOLERANCE.items():
        assert sil[key] == pytest.approx(sim[key], abs=tol), key
    a, b = _series(one_khz[frame_set]), _series(one_khz["simulate"])
    for name, tol in PATH_TOLERANCE.items():
        i = COLUMNS.index(name)
        assert np.max(np.abs(a[:, i] - b[:, i])) <= tol, name
    frames = read_frames(one_khz[frame_set] / "frames.log", protocol_for(_cfg(frame_set)))
    cmds = tx_frames(frames, TorqueCommands)
    assert len(cmds) >= 10000  # one command frame a cycle (and the stop's)
    assert all(r.msg.is_fd == (frame_set == "fd") for r in frames if r.frame is not None)


@pytest.mark.slow
def test_fd_is_the_classic_run_bit_for_bit_and_packed_within_an_lsb(one_khz) -> None:
    classic = _series(one_khz["classic"])
    assert np.array_equal(_series(one_khz["fd"]), classic)
    packed = _series(one_khz["packed"])
    for name, lsb in (("x_m", 1e-3), ("y_m", 1e-3), ("phi_rad", 1e-4)):
        i = COLUMNS.index(name)
        assert np.max(np.abs(packed[:, i] - classic[:, i])) <= 3 * lsb + 1e-9, name


@pytest.mark.slow
@pytest.mark.parametrize("frame_set", NEW_SETS)
def test_lockstep_over_udp_is_the_virtual_run(one_khz, frame_set: str) -> None:
    udp, virtual = one_khz[f"udp-{frame_set}"], one_khz[frame_set]
    assert np.array_equal(_series(udp), _series(virtual))
    assert read_summary(udp)["loop"]["frames_rejected"] == 0
    assert "plant: " in one_khz["stdout"][frame_set]


def test_a_run_without_drives_names_their_sides(tmp_path: Path) -> None:
    """packed and fd have no node per wheel: the stop message names each wheel's drive."""
    cfg = tmp_path / "robot.toml"
    cfg.write_text('i_have_estop = true\n[drives]\nenable_timeout_s = 0.1\nframe_set = "packed"\n')
    out = tmp_path / "out"
    argv = ["run", "--config", str(cfg), "--bus", "virtual", "--channel", f"x-{uuid.uuid4().hex}"]
    assert main([*argv, "--duration", "1", "--out", str(out)]) == 1
    s = read_summary(out)
    assert (s["final_state"], s["stop_reason"]) == ("FAULT", "DRIVE_FAULT")
    for w, side in ((1, "left"), (2, "left"), (3, "right"), (4, "right")):
        assert f"wheel {w} ({side} drive) no feedback" in s["stop_message"]
