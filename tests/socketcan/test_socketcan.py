"""The real SocketCAN path: ssmp, its SIL plant and can-utils on a vcan interface.

Skipped, with the reason, unless the interface (SSMP_CAN_CHANNEL, default vcan0) exists
and an AF_CAN socket opens; the can-utils tests also need candump, cansend and
canplayer. `bash tools/vcan-vm.sh` runs them natively where the kernel has vcan, else
in a throw-away VM. Under software emulation Python runs 30-80 times slower, so the
runs are short, the real-time run uses a relaxed configuration (20 Hz, feedback
time-out 1 s), and the `ssmp` commands run in this process through `ssmp_ctrl.cli.main`
(an interpreter start costs 30-60 s there); `ssmp sil` still starts its plant as a
child process, as from the shell. The SIL runs skip their figures (`ssmp plot` is
tested on its own).

With real drives on the bus (SSMP_CAN_REAL_DRIVES=1, e.g. on can0 with the wheels off
the ground; see docs/socketcan.md) the tests that start a SIL plant are skipped: the
drives answer instead.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from drivers.generic import GenericDriver
from hil_sim import node
from ssmp_ctrl import cli
from ssmp_ctrl.params import config_from_dict, load_config
from ssmp_ctrl.protocol.frames import ControllerState, Heartbeat, SsmpProtocol, TorqueCommand
from ssmp_ctrl.reports import figures

CHANNEL = os.environ.get("SSMP_CAN_CHANNEL", "vcan0")
REAL_DRIVES = os.environ.get("SSMP_CAN_REAL_DRIVES") == "1"
ROBOT_CONFIG = os.environ.get("SSMP_CAN_CONFIG")  # the robot's TOML, for real drives
I_HAVE_ESTOP = os.environ.get("SSMP_CAN_I_HAVE_ESTOP") == "1"
TORQUE_LIMIT = os.environ.get("SSMP_CAN_TORQUE_LIMIT", "2.0")  # N·m, real-drive run
PLANT_START_S = 300.0  # the SIL plant process's start-up under emulation takes 30-60 s
RCVBUF = 8 << 20  # receive buffer of the listeners, bytes
MARKER = can.Message(arbitration_id=0x7FF, data=b"\xca\xfe", is_extended_id=False)
RELAXED_TOML = """\
# Real time that software emulation keeps up with: 20 Hz, feedback time-out 1 s (20 cycles).
[controller]
rate_hz = 20.0
K_d = 5.0               # the default 50 diverges below 200 Hz
[plant]
max_step_s = 0.02       # RK4 sub-steps of 20 ms (default 1 ms: too slow under emulation)
[drives]
enable_timeout_s = 10.0
feedback_timeout_s = 1.0
[safety]
localization_timeout_s = 2.0  # (0.5 s: a loaded host's emulated VM once took 431 ms for a cycle)
[sil]
feedback_rate_hz = 20.0
localization_rate_hz = 20.0
command_timeout_s = 1.0  # the drives' own time-out: 20 cycles too (default 50 ms = 1 cycle)
"""


def _why_no_socketcan() -> str | None:
    if not Path(f"/sys/class/net/{CHANNEL}").exists():
        return (
            f"no {CHANNEL} (/sys/class/net/{CHANNEL}): sudo modprobe vcan; sudo ip link add "
            f"dev {CHANNEL} type vcan; sudo ip link set up {CHANNEL} (or bash tools/vcan-vm.sh)"
        )
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError) as exc:
        return f"cannot open an AF_CAN socket: {exc}"
    return None


_NO_SOCKETCAN = _why_no_socketcan()
_NO_CAN_UTILS = [t for t in ("candump", "cansend", "canplayer") if shutil.which(t) is None]
pytestmark = [
    pytest.mark.skipif(_NO_SOCKETCAN is not None, reason=_NO_SOCKETCAN or ""),
    pytest.mark.slow,  # SIL runs and can-utils on a real vcan0
]
can_utils = pytest.mark.skipif(
    bool(_NO_CAN_UTILS),
    reason=f"can-utils missing ({', '.join(_NO_CAN_UTILS)}): apt install can-utils",
)
sil_plant = pytest.mark.skipif(
    REAL_DRIVES, reason="SSMP_CAN_REAL_DRIVES=1: real drives answer, no SIL plant"
)


# --- helpers ------------------------------------------------------------------------------
def _wait(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.05)


def _open_bus() -> can.BusABC:
    """A python-can socketcan bus with a large receive buffer (forced when root)."""
    bus = can.Bus(interface="socketcan", channel=CHANNEL)
    sock = bus.socket  # type: ignore[attr-defined]
    try:
        sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), RCVBUF)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
    return bus


def _raw_sockets() -> int:
    """Receivers registered on CHANNEL (/proc/net/can/rcvlist_all), -1 if unknown."""
    try:
        lines = Path("/proc/net/can/rcvlist_all").read_text().splitlines()
    except OSError:
        return -1
    return sum(1 for line in lines if line.split()[:1] == [CHANNEL])


def _key(msg: can.Message) -> tuple[int, bytes]:
    return msg.arbitration_id, bytes(msg.data)


def _is_marker(msg: can.Message) -> bool:
    return _key(msg) == _key(MARKER)


def _send_marker() -> None:
    data = MARKER.data.hex().upper()
    subprocess.run(["cansend", CHANNEL, f"{MARKER.arbitration_id:03X}#{data}"], check=True)


class Candump:
    """`candump -L CHANNEL > path`: can-utils as an independent recorder.

    Entered once its socket is registered (no frame is missed); `stop` sends a marker
    frame and waits for it in the file, so every frame before it was written."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self) -> Candump:
        before = _raw_sockets()
        self._out = self.path.open("w")
        self.proc = subprocess.Popen(
            ["candump", "-L", "-r", str(RCVBUF), CHANNEL], stdout=self._out
        )
        if before < 0:
            time.sleep(1.0)
        else:
            _wait(
                lambda: _raw_sockets() > before or self.proc.poll() is not None,
                30,
                "candump's socket in /proc/net/can/rcvlist_all",
            )
        assert self.proc.poll() is None, "candump exited at once"
        return self

    def stop(self) -> None:
        if self.proc.poll() is None:
            _send_marker()
            line = f"{CHANNEL} {MARKER.arbitration_id:03X}#{MARKER.data.hex().upper()}"
            _wait(lambda: line in self.path.read_text(), 60, "the marker in candump's output")
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(30)
        self._out.close()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def frames(self) -> list[can.Message]:
        return [m for m in can.LogReader(str(self.path)) if not _is_marker(m)]


class Listener:
    """python-can on CHANNEL, collecting in a thread until the marker frame arrives."""

    def __init__(self) -> None:
        self.frames: list[can.Message] = []
        self.done = threading.Event()
        self.bus = _open_bus()
        self.notifier = can.Notifier(self.bus, [self._on_message], timeout=0.2)

    def _on_message(self, msg: can.Message) -> None:
        if _is_marker(msg):
            self.done.set()
        elif not self.done.is_set():
            self.frames.append(msg)

    def until_marker(self, timeout_s: float = 120.0) -> list[can.Message]:
        _send_marker()
        assert self.done.wait(timeout_s), "the marker frame never arrived"
        self.notifier.stop()
        self.bus.shutdown()
        return self.frames


def _ssmp(*argv: str) -> tuple[int, str]:
    """`ssmp ARGV` in this process: exit code and what it printed."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = cli.main(list(argv))
    sys.stdout.write(out.getvalue())  # shown by pytest on failure
    return rc, out.getvalue()


@contextlib.contextmanager
def _sil_for_emulation() -> Iterator[None]:
    """`ssmp sil` as from the shell, but: its plant process may take PLANT_START_S to
    open the bus (cli.cmd_sil allows 30 s; under emulation importing hil_sim.node alone
    takes about that long), and no figures (a minute of matplotlib under emulation)."""
    wait_ready = node.PlantProcess.wait_ready

    def patient(self: node.PlantProcess, timeout_s: float = 10.0) -> bool:
        return wait_ready(self, max(timeout_s, PLANT_START_S))

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(node.PlantProcess, "wait_ready", patient)
        mp.setattr(figures, "write_figures", lambda *args, **kwargs: [])
        yield


def _protocol() -> SsmpProtocol:
    cfg = load_config(ROBOT_CONFIG)
    return SsmpProtocol(cfg.frames, cfg.drives.node_ids)


def _decoded(frames: list[can.Message], protocol: SsmpProtocol) -> list:
    out = []
    for m in frames:
        with contextlib.suppress(ValueError):
            out.append(protocol.decode(m))
    return out


def _assert_shutdown_last(frames: list[can.Message], protocol: SsmpProtocol) -> None:
    """The last four torque frames, one per wheel, have Enable=0, Torque=0; then STOPPED."""
    decoded = _decoded(frames, protocol)
    torques = [f for f in decoded if isinstance(f, TorqueCommand)]
    assert len(torques) >= 4, "no torque frames"
    last4 = torques[-4:]
    assert sorted(f.wheel for f in last4) == [0, 1, 2, 3]
    assert all(not f.enable and f.torque_Nm == 0.0 for f in last4), last4
    beats = [f.state for f in decoded if isinstance(f, Heartbeat)]
    assert beats[-1] == ControllerState.STOPPED, beats[-3:]


def _heartbeat_states(frames: list[can.Message], protocol: SsmpProtocol) -> list[str]:
    states: list[str] = []
    for f in _decoded(frames, protocol):
        if isinstance(f, Heartbeat):
            name = ControllerState(f.state).name
            if not states or states[-1] != name:
                states.append(name)
    return states


# --- fixtures -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def relaxed_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("config") / "relaxed.toml"
    path.write_text(RELAXED_TOML)
    return path


class LockstepRun:
    """`ssmp sil --bus CHANNEL --lockstep --duration 1`, recorded by candump beside it."""

    def __init__(self, out: Path):
        self.out = out
        self.recording = out.parent / "candump" / "recording.log"
        self.recording.parent.mkdir()
        with Candump(self.recording) as dump, _sil_for_emulation():
            self.rc, self.printed = _ssmp(
                "sil", "--bus", CHANNEL, "--lockstep", "--duration", "1", "--out", str(out)
            )
        self.candump = dump.frames()
        self.log = out / "frames.log"
        self.summary = json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory: pytest.TempPathFactory) -> LockstepRun:
    if REAL_DRIVES or _NO_CAN_UTILS:
        pytest.skip("needs the SIL plant and can-utils")
    return LockstepRun(tmp_path_factory.mktemp("lockstep") / "run")


# --- ssmp over socketcan ------------------------------------------------------------------
def test_generic_driver_start_up(relaxed_config: Path) -> None:
    """GenericDriver over socketcan: feedback DISABLED → enable → all four ENABLED → disable."""
    cfg = load_config(ROBOT_CONFIG or relaxed_config)
    protocol = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
    bus = _open_bus()
    plant_bus = None if REAL_DRIVES else _open_bus()
    plant = None
    if plant_bus is not None:
        plant = node.start_plant_thread(cfg, plant_bus, lockstep=False, idle_timeout_s=None)
    driver = GenericDriver(bus, protocol, cfg.drives.encoder_counts_per_rev)
    period = 1.0 / cfg.controller.rate_hz

    def serve(until: Callable[[], bool], timeout_s: float, what: str, command=None) -> None:
        deadline = time.monotonic() + timeout_s
        while not until():
            assert time.monotonic() < deadline, f"timed out after {timeout_s:g} s: {what}"
            if command is not None:
                command()
            end = time.monotonic() + period
            while (msg := bus.recv(max(0.0, end - time.monotonic()))) is not None:
                driver.handle(msg, time.monotonic())

    try:
        serve(lambda: all(w.frames for w in driver.wheels), 30, "feedback of all four drives")
        assert not any(w.enabled for w in driver.wheels), "drives enabled before being asked"
        assert not driver.ready()
        serve(driver.ready, 30, "all four drives ENABLED", driver.enable)  # ENABLING → ready
        assert driver.faults() == [] and driver.rejected == 0
        serve(lambda: not any(w.enabled for w in driver.wheels), 30, "disabled", driver.disable)
    finally:
        if plant is not None:
            stats = plant.stop(30)
            assert plant_bus is not None
            plant_bus.shutdown()
        bus.shutdown()
    if plant is not None:
        assert stats is not None and stats.torque_cmds > 0 and stats.rejected == 0


def test_kernel_id_filters_drop_foreign_frames_and_echoes() -> None:
    """On SocketCAN the loop's ID filters are kernel filters (python-can `set_filters`):
    a foreign frame, and a frame this host sent (SocketCAN loops it back to every other
    socket of the host), never reach the filtered socket; the wanted ID does."""
    from ssmp_ctrl.runtime.bus import filters_in_interface, id_filters

    rx, tx = _open_bus(), _open_bus()
    try:
        assert filters_in_interface(rx)
        rx.set_filters(id_filters({0x181}))
        for fid in (0x555, 0x101, 0x181):
            tx.send(can.Message(arbitration_id=fid, data=b"\x01", is_extended_id=False))
        got = []
        while (msg := rx.recv(1.0 if not got else 0.2)) is not None:
            got.append(msg.arbitration_id)
    finally:
        rx.shutdown()
        tx.shutdown()
    assert got == [0x181]


@sil_plant
@can_utils
def test_lockstep_sil(lockstep: LockstepRun) -> None:
    """Controller (here) and plant (a child process) in lockstep over CHANNEL."""
    s = lockstep.summary
    assert lockstep.rc == 0, lockstep.printed
    assert (s["final_state"], s["stop_reason"]) == ("STOPPED", "NONE")
    assert s["loop"]["lockstep"] and s["loop"]["cycles"] >= 500
    assert s["loop"]["frames_rejected"] == 0 and s["loop"]["frames_unknown"] == 0
    assert s["loop"]["id_filters"] == 8  # kernel filters: 4 feedback, loc ×2, E-stop, SimStep
    plant_line = next(line for line in lockstep.printed.splitlines() if line.startswith("plant:"))
    assert "rejected 0" in plant_line and "steps" in plant_line
    # What an independent node saw: the controller's states in order.
    states = _heartbeat_states(lockstep.candump, _protocol())
    assert states == ["ENABLING", "RUNNING", "STOPPING", "STOPPED"]


@sil_plant
@can_utils
@pytest.mark.parametrize("source", ["ssmp log", "candump"])
def test_shutdown_frames(lockstep: LockstepRun, source: str) -> None:
    frames = list(can.LogReader(str(lockstep.log))) if source == "ssmp log" else lockstep.candump
    _assert_shutdown_last(frames, _protocol())


@sil_plant
@can_utils
def test_replay_check_exact(lockstep: LockstepRun) -> None:
    rc, printed = _ssmp("replay", str(lockstep.log), "--check")
    assert rc == 0 and "largest torque difference 0 N·m" in printed


@sil_plant
@can_utils
def test_replay_onto_bus(lockstep: LockstepRun, tmp_path: Path) -> None:
    """`ssmp replay LOG --bus CHANNEL` sends every frame of the log, in order (candump sees)."""
    logged = [_key(m) for m in can.LogReader(str(lockstep.log))]
    with Candump(tmp_path / "seen.log") as dump:
        rc, printed = _ssmp("replay", str(lockstep.log), "--bus", CHANNEL, "--speed", "20")
    assert rc == 0 and f"replayed {len(logged)} frames" in printed
    seen = list(dump.frames())
    assert [_key(m) for m in seen[: len(logged)]] == logged
    # then the stop frames (the log enables the drives): zero torque, Enable = 0
    stops = [_protocol().decode(m) for m in seen[len(logged) :]]
    assert len(stops) == 12 and all(not f.enable and f.torque_Nm == 0.0 for f in stops)


# --- can-utils as the other node ----------------------------------------------------------
@sil_plant
@can_utils
def test_candump_recording_matches_ssmp_log(lockstep: LockstepRun) -> None:
    """The bus as candump saw it holds the frames ssmp logged, in the same order."""
    seen = [_key(m) for m in lockstep.candump]
    logged = [_key(m) for m in can.LogReader(str(lockstep.log))]
    p = _protocol()
    own = {c.frame_id for c in p.torque} | {p.sync.frame_id, p.heartbeat.frame_id}  # controller
    assert [k for k in seen if k[0] in own] == [k for k in logged if k[0] in own]
    it = iter(seen)  # what the controller read is a subsequence of the bus
    assert all(k in it for k in logged if k[0] not in own)


@sil_plant
@can_utils
def test_plot_reads_candump_recording(lockstep: LockstepRun, tmp_path: Path) -> None:
    rc, printed = _ssmp("plot", str(lockstep.recording), "--out", str(tmp_path))
    assert rc == 0, printed
    assert (tmp_path / "path.png").stat().st_size > 0
    assert (tmp_path / "signals.png").stat().st_size > 0


@sil_plant
@can_utils
def test_replay_check_reads_candump_recording(lockstep: LockstepRun) -> None:
    rc, printed = _ssmp(
        "replay", str(lockstep.recording), "--check", "--run-info", str(lockstep.out / "run.json")
    )
    assert rc == 0 and "largest torque difference 0 N·m" in printed


@sil_plant
@can_utils
def test_canplayer_replays_ssmp_log(lockstep: LockstepRun) -> None:
    """canplayer sends ssmp's log onto CHANNEL; python-can receives the same frames in order."""
    logged = [_key(m) for m in can.LogReader(str(lockstep.log))]
    listener = Listener()
    log_channel = next(iter(can.LogReader(str(lockstep.log)))).channel
    subprocess.run(
        ["canplayer", "-t", "-I", str(lockstep.log), f"{CHANNEL}={log_channel}"],
        check=True,
        timeout=300,
    )
    assert [_key(m) for m in listener.until_marker()] == logged


@sil_plant
@can_utils
def test_cansend_malformed_torque_rejected(tmp_path: Path) -> None:
    """`ssmp plant` counts torque frames with a bad checksum or DLC as rejected."""
    protocol = _protocol()
    tid = protocol.torque[0].frame_id
    good = protocol.encode_torque(0, 0.0, False, 0).data
    bad_checksum = bytes(good[:3]) + bytes([good[3] ^ 0xFF])
    stopped = protocol.encode_heartbeat(ControllerState.STOPPED, 0).data
    printed = io.StringIO()
    result: list[int] = []
    plant = threading.Thread(  # `ssmp plant`, in a thread of this process
        target=lambda: result.append(cli.main(["plant", "--bus", CHANNEL, "--lockstep"])),
        daemon=True,
    )
    with contextlib.redirect_stdout(printed):
        plant.start()
        _wait(lambda: "plant: serving" in printed.getvalue(), 60, "`ssmp plant` to open its bus")
        for can_id, data in [
            (tid, bad_checksum),  # checksum mismatch
            (tid, bytes(good[:3])),  # DLC 3 instead of 4
            (tid, bytes(good) + b"\x00"),  # DLC 5
            (tid, bytes(good)),  # a valid one: counted as a torque command
            (protocol.heartbeat.frame_id, stopped),  # the plant ends on STOPPED
        ]:
            subprocess.run(["cansend", CHANNEL, f"{can_id:03X}#{data.hex()}"], check=True)
        plant.join(120)
    print(printed.getvalue())
    assert result == [0], "`ssmp plant` did not end on the STOPPED heartbeat"
    summary = printed.getvalue().strip().splitlines()[-1]
    assert "controller_stopped" in summary, summary
    assert ", torque 1," in summary and ", rejected 3," in summary, summary


# --- real time ----------------------------------------------------------------------------
@sil_plant
def test_realtime_sil(relaxed_config: Path, tmp_path: Path) -> None:
    """`ssmp sil` in real time (relaxed: 20 Hz, 1 s): completes, statistics written."""
    out = tmp_path / "run"
    with _sil_for_emulation():
        rc, printed = _ssmp(
            "sil", "--bus", CHANNEL, "--config", str(relaxed_config), "--duration", "1",
            "--out", str(out),
        )  # fmt: skip
    s = json.loads((out / "summary.json").read_text())
    loop = s["loop"]
    assert rc == 0, printed
    assert (s["final_state"], s["stop_reason"]) == ("STOPPED", "NONE"), s["stop_message"]
    assert not loop["lockstep"] and s["duration_s"] >= 0.8  # the second, in real time
    assert loop["cycles"] >= 10 and loop["frames_in"] > 0
    assert loop["lateness_us"]["p50"] is not None and loop["compute_us"]["max"] is not None
    assert loop["frames_rejected"] == 0
    _assert_shutdown_last(list(can.LogReader(str(out / "frames.log"))), _protocol())


@pytest.mark.skipif(
    not (REAL_DRIVES and I_HAVE_ESTOP),
    reason="real drives only: SSMP_CAN_REAL_DRIVES=1 SSMP_CAN_I_HAVE_ESTOP=1, wheels up",
)
def test_real_drives_short_run(tmp_path: Path) -> None:
    """`ssmp run` for 1 s against the drives (torque limited), then disabled and STOPPED."""
    out = tmp_path / "run"
    argv = ["run", "--bus", CHANNEL, "--i-have-estop", "--duration", "1", "--out", str(out)]
    argv += ["--torque-limit", TORQUE_LIMIT] + (["--config", ROBOT_CONFIG] if ROBOT_CONFIG else [])
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(figures, "write_figures", lambda *args, **kwargs: [])
        rc, _ = _ssmp(*argv)
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0 and s["final_state"] == "STOPPED", s["stop_message"]
    _assert_shutdown_last(list(can.LogReader(str(out / "frames.log"))), _protocol())


# --- the packed and fd frame sets (issue 14) -------------------------------------------------
def _mtu() -> int:
    try:
        return int(Path(f"/sys/class/net/{CHANNEL}/mtu").read_text())
    except (OSError, ValueError):
        return 0


@sil_plant
@can_utils
@pytest.mark.parametrize("frame_set", ["packed", "fd"])
def test_lockstep_sil_frame_set(frame_set: str, tmp_path: Path) -> None:
    """`ssmp sil --frame-set packed` (classic frames) and `--frame-set fd --fd` (CAN FD
    with BRS: vcan0 needs MTU 72, as tools/vm/guest.sh sets it) in lockstep over CHANNEL,
    the plant a child process; candump records the same command frames ssmp logged."""
    if frame_set == "fd" and _mtu() < 72:
        pytest.skip(f"{CHANNEL} has MTU {_mtu()}: CAN FD needs 72 (ip link set {CHANNEL} mtu 72)")
    from ssmp_ctrl.protocol.frames import TorqueCommands, protocol_for

    out = tmp_path / "run"
    fd = ["--fd"] if frame_set == "fd" else []
    with Candump(tmp_path / "candump.log") as dump, _sil_for_emulation():
        rc, printed = _ssmp(
            "sil", "--bus", CHANNEL, *fd, "--frame-set", frame_set, "--lockstep",
            "--duration", "1", "--out", str(out),
        )  # fmt: skip
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0, printed
    assert (s["final_state"], s["stop_reason"]) == ("STOPPED", "NONE"), s["stop_message"]
    assert s["loop"]["cycles"] >= 500 and s["loop"]["frames_rejected"] == 0
    p = protocol_for(config_from_dict({"drives": {"frame_set": frame_set}}))
    seen = dump.frames()
    cmds = [m for m in seen if m.arbitration_id == p.torque[0].frame_id]
    assert len(cmds) >= 500 and all(m.is_fd is (frame_set == "fd") for m in cmds)
    assert all(len(m.data) == p.torque[0].length for m in cmds)
    logged = [_key(m) for m in can.LogReader(str(out / "frames.log"))]
    assert [_key(m) for m in cmds] == [k for k in logged if k[0] == p.torque[0].frame_id]
    last = p.decode(cmds[-1])
    assert isinstance(last, TorqueCommands)
    assert all(not c.enable and c.torque_Nm == 0.0 for c in last.commands)  # the stop
    assert _heartbeat_states(seen, p) == ["ENABLING", "RUNNING", "STOPPING", "STOPPED"]
