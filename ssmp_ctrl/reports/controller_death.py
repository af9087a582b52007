"""The controller dies mid-run: how long until the drives, on their own, stop.

`measure_stop(driver, signal)` runs what a robot has: the drives (the SIL plant, `ssmp
plant`, a process of its own) and the controller (`ssmp run`, another process) on one
`udp_multicast` bus; once the drives have been ENABLED under torque for a while, the
controller gets SIGKILL (no exit path runs) or SIGSTOP (frozen, its socket still open).
A third node on the bus, a plain python-can listener in this process, decodes the
drives' own frames with the DBC files (not with our drivers) and finds when every drive
was last seen enabled or applying torque. The plant keeps running after the controller is
gone, as real drives do: `ssmp plant` never exits on a silent controller, and it is
checked to be alive and still sending at the end, so its exit cannot be what stopped the
drives.

The stop latency of a drive is the time from the signal to the first of its frames after
which it never again reports itself enabled or a torque (|τ| ≥ 0.005 N·m, half the
0.01 N·m resolution); the run's latency is the worst of the four. Times are this
process's monotonic clock when a frame was received, so the listener's own delay is
counted in (the figure is an upper bound).

Used by tests/test_controller_death.py (which asserts the 100 ms bound) and by
`bench/run.py` (which prints the latencies).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools

from dbc import dbc_path
from ssmp_ctrl.core.trajectory import make_trajectory, offset_start
from ssmp_ctrl.errors import SsmpError
from ssmp_ctrl.params import Config, load_config
from ssmp_ctrl.runtime.bus import UDP_GROUP

ZERO_TORQUE_NM = 0.005  # below half the 0.01 N·m resolution of the torque signals
WAIT_S = 30.0  # bound of every wait for a process (start-up imports included)

# What the listener makes of one frame: (wheel 0–3, enabled, torque N·m), or None.
Decoder = Callable[[can.Message], "tuple[int, bool, float] | None"]


class HarnessError(SsmpError):
    """The run to be measured did not get to the moment of the kill."""


@dataclass(frozen=True)
class Seen:
    t_s: float  # monotonic
    wheel: int
    enabled: bool
    torque_Nm: float


@dataclass
class StopMeasurement:
    """What the third node saw around the controller's death."""

    driver: str
    kill: str  # SIGKILL, SIGSTOP
    latency_s: float | None  # worst drive; None: some drive never stopped
    per_wheel_s: list[float | None] = field(default_factory=list)
    frames_after_stop: int = 0  # drive frames received after the last drive stopped
    span_after_stop_s: float = 0.0  # from the last drive's stop to the last frame seen
    plant_alive: bool = False  # the plant process still ran when the listener ended
    torque_before_Nm: float = 0.0  # largest |τ| reported in the 0.2 s before the kill
    frames: int = 0
    attempts: int = 1  # runs started to get one to the kill (see `measure_stop`)
    failed_attempts: list[str] = field(default_factory=list)  # why the others did not
    t_kill: float = 0.0  # monotonic
    seen: list[Seen] = field(default_factory=list, repr=False)  # every decoded frame


def generic_decoder(cfg: Config) -> Decoder:
    """SSMP_Feedback_Wn of dbc/ssmp.dbc at the configured IDs: DriveState, TorqueMeasured."""
    db = cantools.database.load_file(str(dbc_path()))
    by_id = {
        cfg.frames.feedback_base + node: (w, db.get_message_by_name(f"SSMP_Feedback_W{w + 1}"))
        for w, node in enumerate(cfg.drives.node_ids)
    }

    def decode(msg: can.Message) -> tuple[int, bool, float] | None:
        hit = by_id.get(msg.arbitration_id)
        if hit is None or msg.is_extended_id or len(msg.data) != hit[1].length:
            return None
        s = hit[1].decode(msg.data, decode_choices=False)
        return hit[0], int(s["DriveState"]) == 1, float(s["TorqueMeasured"])  # 1 = ENABLED

    return decode


# CiA 402 (CiA 301 frames, from the spec): TPDO1 = 0x180 + node (statusword U16, position
# I32, torque actual I16 per mille, the SIL mapping); SDO upload request 0x600 + node,
# response 0x580 + node. Statusword states with the drive function (torque) on:
_CIA402_POWERED = ((0x6F, 0x27), (0x6F, 0x07), (0x4F, 0x0F))  # OE, QUICK STOP, FAULT REACTION
_SDO_OBJECTS = (0x6041, 0x6077)  # statusword, torque actual value


def cia402_decoder(cfg: Config) -> Decoder:
    """TPDO1 while the controller's SYNC runs; after it is gone (no SYNC, no synchronous
    TPDO) the listener asks each drive by SDO (`cia402_poll`) for 0x6041 and 0x6077, as a
    CANopen diagnostic tool would. Torque in N·m: per mille · rated torque (the SIL
    drive's 0x6076, 10 N·m, unless `drives.cia402.rated_torque_Nm`) · gear."""
    rated = (cfg.drives.cia402.rated_torque_Nm or 10.0) * cfg.drives.gear_ratio
    nodes = {n: w for w, n in enumerate(cfg.drives.node_ids)}
    status: dict[int, int] = {}
    torque: dict[int, int] = {}

    def powered(sw: int) -> bool:
        return any(sw & mask == value for mask, value in _CIA402_POWERED)

    def decode(msg: can.Message) -> tuple[int, bool, float] | None:
        cob, d = msg.arbitration_id, msg.data
        if msg.is_extended_id or msg.is_remote_frame:
            return None
        if cob - 0x180 in nodes and len(d) == 8:
            w = nodes[cob - 0x180]
            status[w] = int.from_bytes(d[0:2], "little")
            torque[w] = int.from_bytes(d[6:8], "little", signed=True)
        elif cob - 0x580 in nodes and len(d) == 8 and d[0] in (0x4B, 0x4F, 0x43):
            w, index = nodes[cob - 0x580], int.from_bytes(d[1:3], "little")
            if index == 0x6041:
                status[w] = int.from_bytes(d[4:6], "little")
            elif index == 0x6077:
                torque[w] = int.from_bytes(d[4:6], "little", signed=True)
            else:
                return None
        else:
            return None
        if w not in status or w not in torque:
            return None
        return w, powered(status[w]), torque[w] / 1000.0 * rated

    return decode


def cia402_poll(cfg: Config) -> Callable[[can.BusABC], None]:
    """SDO upload requests of 0x6041 and 0x6077 to every drive (expedited, CiA 301)."""
    requests = [
        can.Message(
            arbitration_id=0x600 + n,
            data=[0x40, index & 0xFF, index >> 8, 0, 0, 0, 0, 0],
            is_extended_id=False,
        )
        for n in cfg.drives.node_ids
        for index in _SDO_OBJECTS
    ]

    def poll(bus: can.BusABC) -> None:
        for msg in requests:
            bus.send(msg)

    return poll


def odrive_decoder(cfg: Config) -> Decoder:
    """Heartbeat (Axis_State 8 = CLOSED_LOOP_CONTROL: enabled) and Get_Torques
    (Torque_Target, at the wheel) of dbc/odrive-cansimple.dbc, ODrive's own file; each
    frame reports what it carries and the wheel's last value of the other. The axes must
    send Get_Torques (drives.odrive.torques_msg_rate_ms > 0) for the torque to be seen;
    the listener never polls (an RTR would feed the axis watchdog)."""
    db = cantools.database.load_file(str(dbc_path("odrive-cansimple.dbc")))
    gear = cfg.drives.gear_ratio
    last = [(False, 0.0) for _ in range(4)]
    by_id = {}
    for w, node in enumerate(cfg.drives.node_ids):
        for name in ("Heartbeat", "Get_Torques"):
            m = db.get_message_by_name(f"Axis{node}_{name}")
            by_id[m.frame_id] = (w, m)

    def decode(msg: can.Message) -> tuple[int, bool, float] | None:
        hit = by_id.get(msg.arbitration_id)
        if hit is None or msg.is_extended_id or msg.is_remote_frame:
            return None
        w, m = hit
        if len(msg.data) != m.length:
            return None  # SSMP_Sync / SSMP_SimStep on node 1's IDs (DLC 2)
        s = m.decode(msg.data, decode_choices=False)
        enabled, torque = last[w]
        if "Axis_State" in s:
            enabled = int(s["Axis_State"]) == 8
        else:
            torque = float(s["Torque_Target"]) * gear
        last[w] = (enabled, torque)
        return w, enabled, torque

    return decode


DECODERS: dict[str, Callable[[Config], Decoder]] = {
    "generic": generic_decoder,
    "cia402": cia402_decoder,
    "odrive": odrive_decoder,
}
POLLERS: dict[str, Callable[[Config], Callable[[can.BusABC], None]]] = {"cia402": cia402_poll}
MEASURED = ("generic", "cia402", "odrive")  # the drivers whose drive-side reaction is measured
# Per driver, the config of the measured runs (TOML). ODrive: the watchdog, which the
# axes' own firmware sets (odrivetool), at 50 ms so that the 100 ms bound means something,
# and the Heartbeat and Get_Torques every 10 ms so that a listener sees the stop.
CONFIGS = {
    "odrive": "[drives.odrive]\nwatchdog_timeout_s = 0.05\nheartbeat_msg_rate_ms = 10\n"
    "torques_msg_rate_ms = 10\nencoder_msg_rate_ms = 2\n",
}
POLL_S = 0.005  # SDO polling period of the listener after the kill (CiA 402)
# Where permitted (root, CAP_SYS_NICE), the runs are scheduled as on a robot: the
# controller at `ssmp run --rt-priority RT_PRIORITY`, the plant (standing in for drives,
# which are hardware of their own that no load on the robot's computer can starve) one
# above, the listener two above; otherwise all at normal priority.
RT_PRIORITY = 20


@contextlib.contextmanager
def _process(out: Path, *args: str) -> Iterator[subprocess.Popen]:
    """`ssmp ARGS` in a session of its own, its output into OUT/<command>.txt; killed
    with its session on exit."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        env.pop(key, None)  # python-can's own config must not interfere
    with (out / f"{args[0]}.txt").open("w") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "ssmp_ctrl.cli", *args],
            env=env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        proc.output = out / f"{args[0]}.txt"  # type: ignore[attr-defined]
        try:
            yield proc
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(WAIT_S)


class _Listener(threading.Thread):
    def __init__(self, bus: can.BusABC, decode: Decoder, poll=None):
        super().__init__(name="third-node", daemon=True)
        self.bus, self.decode, self.poll = bus, decode, poll
        self.seen: list[Seen] = []
        self.stop = threading.Event()
        self.polling = threading.Event()  # set after the kill: ask (`poll`) every POLL_S
        self.frames = 0  # every frame received

    def run(self) -> None:
        _fifo(0, RT_PRIORITY + 2)  # this thread (Linux: per thread), where permitted
        next_poll = 0.0
        while not self.stop.is_set():
            timeout = 0.05
            if self.poll is not None and self.polling.is_set():
                now = time.monotonic()
                if now >= next_poll:
                    self.poll(self.bus)
                    next_poll = now + POLL_S
                timeout = max(0.0, next_poll - now)
            msg = self.bus.recv(timeout)
            if msg is None:
                continue
            self.frames += 1
            got = self.decode(msg)
            if got is not None:
                self.seen.append(Seen(time.monotonic(), *got))

    def last(self, since: float) -> dict[int, Seen]:
        out: dict[int, Seen] = {}
        for s in reversed(self.seen):
            if s.t_s < since:
                break
            out.setdefault(s.wheel, s)
        return out


def measure_stop(
    driver: str,
    kill: signal.Signals,
    port: int,
    *,
    config: Path | None = None,
    running_s: float = 0.5,
    observe_s: float = 0.5,
    attempts: int = 3,
) -> StopMeasurement:
    """Run plant and controller (`driver`, on udp port `port`), send `kill` to the
    controller once all four drives have been ENABLED for `running_s`, watch `observe_s`
    more; see the module's docstring. `config`: a TOML file for both; None = the
    driver's `CONFIGS` entry, if any.

    A run whose controller stopped by itself before the kill (on a loaded machine: a
    stall longer than a drive's timeout, and the controller then sees the drive's fault)
    measures nothing; it is run again, up to `attempts` runs in all, and the failed runs
    are reported in the result. `HarnessError` when none got to the kill."""
    failed: list[str] = []
    for _ in range(attempts):
        try:
            m = _measure_once(driver, kill, port, config, running_s, observe_s)
        except HarnessError as exc:
            failed.append(str(exc))
            continue
        m.attempts, m.failed_attempts = len(failed) + 1, failed
        return m
    raise HarnessError(f"{attempts} runs, none got to the kill: " + " / ".join(failed))


def _measure_once(
    driver: str,
    kill: signal.Signals,
    port: int,
    config: Path | None,
    running_s: float,
    observe_s: float,
) -> StopMeasurement:
    tmp = tempfile.TemporaryDirectory(prefix="ssmp-death-")
    out = Path(tmp.name)
    if config is None and driver in CONFIGS:  # the driver's settings for these runs
        config = out / f"{driver}.toml"
        config.write_text(CONFIGS[driver])
    cfg = load_config(config)
    cfg_args = ["--config", str(config)] if config is not None else []
    x, y, phi = offset_start(make_trajectory("circle"))
    initial = f"{x},{y},{phi}"
    bus_args = ["--bus", "udp", "--port", str(port), "--driver", driver]
    decode = DECODERS[driver](cfg)
    poll = POLLERS[driver](cfg) if driver in POLLERS else None
    bus = can.Bus(interface="udp_multicast", channel=UDP_GROUP, port=port)
    listener = _Listener(bus, decode, poll)
    listener.start()
    try:
        with contextlib.ExitStack() as stack:
            plant = stack.enter_context(
                _process(out, "plant", *bus_args, *cfg_args, "--initial", initial)
            )
            _wait(lambda: listener.frames > 0, plant, "the plant's first frame")
            rt = _fifo(plant.pid, RT_PRIORITY + 1)  # the drives: hardware of their own
            run_args = ["run", "--i-have-estop", *bus_args, *cfg_args, "--initial", initial]
            if rt:  # the controller as on the robot
                run_args += ["--rt-priority", str(RT_PRIORITY)]
            run_args += ["--trajectory", "circle", "--duration", "600", "--out", str(out / "run")]
            ctrl = stack.enter_context(_process(out, *run_args))
            enabled_since: float | None = None

            def running() -> bool:
                nonlocal enabled_since
                now = time.monotonic()
                last = listener.last(now - 0.1)
                if len(last) == 4 and all(s.enabled for s in last.values()):
                    enabled_since = enabled_since or now
                    return now - enabled_since >= running_s
                enabled_since = None
                return False

            _wait(running, ctrl, "all four drives ENABLED")
            if ctrl.poll() is not None:
                raise HarnessError(f"controller ended before the kill: {_tail(ctrl)}")
            t_kill = time.monotonic()
            os.kill(ctrl.pid, kill)
            listener.polling.set()
            time.sleep(observe_s)
            plant_alive = plant.poll() is None
            listener.stop.set()
            listener.join(WAIT_S)
            if kill == signal.SIGSTOP:
                os.kill(ctrl.pid, signal.SIGKILL)
    finally:
        listener.stop.set()
        listener.join(WAIT_S)
        bus.shutdown()
        tmp.cleanup()
    return _evaluate(driver, kill, listener.seen, t_kill, plant_alive)


def _evaluate(
    driver: str, kill: signal.Signals, seen: list[Seen], t_kill: float, plant_alive: bool
) -> StopMeasurement:
    per_wheel: list[float | None] = []
    for w in range(4):
        frames = [s for s in seen if s.wheel == w and s.t_s >= t_kill]
        stop: float | None = None
        for s in frames:
            active = s.enabled or abs(s.torque_Nm) >= ZERO_TORQUE_NM
            if active:
                stop = None
            elif stop is None:
                stop = s.t_s
        per_wheel.append(None if stop is None else stop - t_kill)
    done = None if any(p is None for p in per_wheel) else max(per_wheel)  # type: ignore[type-var]
    after = [s for s in seen if done is not None and s.t_s > t_kill + done]
    before = [abs(s.torque_Nm) for s in seen if t_kill - 0.2 <= s.t_s < t_kill]
    return StopMeasurement(
        driver,
        kill.name,
        done,
        per_wheel,
        len(after),
        (after[-1].t_s - t_kill - done) if after and done is not None else 0.0,
        plant_alive,
        max(before, default=0.0),
        len(seen),
        t_kill=t_kill,
        seen=seen,
    )


def _fifo(pid: int, priority: int) -> bool:
    """SCHED_FIFO for `pid` (0: the calling thread); False where not permitted."""
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError):
        return False
    return True


def _wait(cond: Callable[[], bool], proc: subprocess.Popen, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():
        if proc.poll() is not None:
            raise HarnessError(f"waiting for {what}: process ended: {_tail(proc)}")
        if time.monotonic() > deadline:
            raise HarnessError(f"no {what} within {WAIT_S:g} s")
        time.sleep(0.01)


def _tail(proc: subprocess.Popen) -> str:
    text = proc.output.read_text(errors="replace")  # type: ignore[attr-defined]
    return f"exit code {proc.poll()}: " + " | ".join(text.strip().splitlines()[-12:])


def measure_all(drivers: tuple[str, ...] | None = None) -> list[StopMeasurement]:
    """SIGKILL and SIGSTOP for every driver of `MEASURED`, each with its `CONFIGS`."""
    import socket

    out = []
    for driver in drivers or MEASURED:
        for kill in (signal.SIGKILL, signal.SIGSTOP):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind(("", 0))
                port = int(s.getsockname()[1])
            out.append(measure_stop(driver, kill, port))
    return out


def render_rows(measurements: list[StopMeasurement], missing: tuple[str, ...] = ()) -> list[str]:
    """The fault matrix's section on a dead controller (docs/faults.md), from measurements."""
    how = {
        "SIGKILL": "controller process killed (SIGKILL): no exit path runs",
        "SIGSTOP": "controller process frozen (SIGSTOP): its socket stays open, nothing is sent",
    }
    lines = [
        "## Controller killed or frozen: the drives stop on their own",
        "",
        "Real time over `udp_multicast`: `ssmp plant` (the drives) and `ssmp run` (the "
        "controller) in processes of their own; the controller gets the signal once all four "
        "drives have been ENABLED under torque for 0.5 s. A third node on the bus (a plain "
        "python-can listener decoding the drives' own frames with the DBC, not our driver) "
        "times each drive from the signal to its first frame after which it never again "
        "reports itself enabled or a torque of 0.005 N·m or more "
        "(`ssmp_ctrl/reports/controller_death.py`). The plant keeps running: it is alive "
        "and still sending at the end of each row. Bound (tests/test_controller_death.py): "
        "100 ms.",
        "",
        "| driver | what happens | drive-side reaction (documented) | torque before | "
        "stop latency: worst drive (per wheel) | plant still sending after | within 100 ms |",
        "|---|---|---|---|---|---|---|",
    ]
    reaction = {
        "generic": "command timeout (`sil.command_timeout_s` 50 ms) → zero torque, "
        "FAULT COMMAND_TIMEOUT",
        "cia402": "heartbeat consumer 0x1016 (50 ms) / RPDO event timer 0x1401:5 (50 ms) → "
        "EMCY 0x8130 / 0x8250, 0x6007 = 1: FAULT REACTION ACTIVE → FAULT (seen by SDO "
        "uploads of 0x6041, 0x6077)",
        "odrive": "axis watchdog (50 ms here) → IDLE, WATCHDOG_TIMER_EXPIRED",
    }
    for m in measurements:
        wheels = ", ".join("—" if p is None else f"{p * 1e3:.0f}" for p in m.per_wheel_s)
        worst = "never" if m.latency_s is None else f"{m.latency_s * 1e3:.1f} ms"
        ok = "yes" if m.latency_s is not None and m.latency_s <= 0.1 else "**no**"
        retry = f"; {m.attempts} runs (see notes)" if m.attempts > 1 else ""
        lines.append(
            f"| {m.driver} | {how[m.kill]} | {reaction.get(m.driver, '')} | "
            f"{m.torque_before_Nm:.1f} N·m | {worst} ({wheels} ms){retry} | "
            f"{m.span_after_stop_s * 1e3:.0f} ms, {m.frames_after_stop} frames"
            f"{'' if m.plant_alive else ' (plant exited!)'} | {ok} |"
        )
    for driver in missing:
        lines.append(f"| {driver} | — | not measured here (see notes) | | | | |")
    notes = [
        f"- {m.driver} {m.kill}: {m.attempts - 1} earlier run(s) never got to the kill "
        f"(the controller stopped by itself first): {'; '.join(m.failed_attempts)}"
        for m in measurements
        if m.attempts > 1
    ]
    return [*lines, *([""] if notes else []), *notes, ""]
