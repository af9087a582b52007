"""ODrive axes over CAN Simple (firmware 0.6.x), frames from dbc/odrive-cansimple.dbc.

The DBC is ODrive's own odrive-cansimple-0.6.10.dbc (nodes 0-7), cut to the messages used
here and in hil_sim.odrive_axis (tools/odrive_dbc.py writes it). ID = node_id << 5 |
cmd_id, little-endian, floats IEEE 754 single, units at the motor (N.m, rev, rev/s);
`drives.gear_ratio` maps them to the wheel. Nothing blocks. Requests are sent once per
transition and repeated only while the axis has not followed them after
drives.odrive.request_retry_s (by its heartbeat):

* `enable()`: Clear_Errors while an axis reports an error; Set_Controller_Mode
  (TORQUE_CONTROL, PASSTHROUGH) and Set_Axis_State(CLOSED_LOOP_CONTROL) while it is IDLE;
  Set_Input_Torque(0) to every axis each cycle;
* `write()`: Set_Input_Torque of each axis, every cycle (it also feeds the axis watchdog);
* `disable()`: Set_Input_Torque(0) each call, Set_Axis_State(IDLE) once per stop.

Received: Heartbeat (axis error, state, procedure result), Get_Encoder_Estimates (the
wheel's feedback: position and velocity; `counter` counts them), and
Get_Torques if the axes send it (torques_msg_rate_ms > 0; otherwise `torque_Nm` is the
set-point). A fault is an axis error, leaving CLOSED_LOOP_CONTROL while running, a
heartbeat older than drives.odrive.heartbeat_timeout_s, or, while enabling, an axis not
in CLOSED_LOOP_CONTROL within drives.odrive.transition_timeout_s.

The axis watchdog (axis.config.enable_watchdog, axis.config.watchdog_timeout) is what
stops an axis when this controller dies. CAN Simple has no message that sets it (0.5.x
none at all; 0.6.x only RxSdo writes by endpoint IDs that change with each firmware
build, from its flat_endpoints.json), so it is set with odrivetool and saved on the
axes, and `ssmp run` refuses to start unless drives.odrive.watchdog_timeout_s states it
(`require_axis_watchdog`).

`address_space(cfg)` lists the IDs the configured nodes own; the ID plan
(ssmp_ctrl.runtime.idplan) refuses ssmp frames among them at start-up. A driver built
directly with an ssmp frame on a node's ID (of another DLC) leaves the frame of the
wrong DLC on such a shared ID to the ssmp protocol.
"""

from __future__ import annotations

import functools
import math
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass

import can
import cantools

from dbc import dbc_path
from ssmp_ctrl.core.controller import WheelTorques
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.codec import CompiledMessage, compile_message

from .base import (
    DriveStartupError,
    MotorDriver,
    NodeReport,
    PeriodMeter,
    Probe,
    Sender,
)

TWO_PI = 2 * math.pi
IDLE, CLOSED_LOOP_CONTROL = 1, 8
TORQUE_CONTROL, PASSTHROUGH = 1, 1
CLEAR_ERRORS = -1  # `_Axis.request` for Clear_Errors


def require_axis_watchdog(cfg: Config) -> None:
    """`ssmp run --driver odrive`: the config must state the axes' watchdog timeout, and
    it must outlast two control periods (the axes would disarm between set-points)."""
    timeout_s, period_s = cfg.drives.odrive.watchdog_timeout_s, 1.0 / cfg.controller.rate_hz
    if timeout_s <= 0:
        raise DriveStartupError(
            "drives.driver = odrive: refusing to run without the axis watchdog: set "
            "axis.config.enable_watchdog = True and axis.config.watchdog_timeout (e.g. "
            "0.05 s) on every axis with odrivetool, save_configuration(), and state that "
            "timeout as drives.odrive.watchdog_timeout_s (CAN Simple cannot set it)"
        )
    if timeout_s < 2 * period_s:
        raise DriveStartupError(
            f"drives.odrive.watchdog_timeout_s = {timeout_s:g} s is shorter than two control "
            f"periods ({2 * period_s:g} s): the axes would disarm between set-points"
        )


@dataclass(frozen=True)
class FastCodec:
    """One DBC message compiled (`ssmp_ctrl.protocol.codec`) at node 0's command ID."""

    name: str
    cmd: int
    length: int
    codec: CompiledMessage  # encode(*values) -> payload, decode(payload) -> values
    signals: tuple[str, ...]

    @classmethod
    def of(cls, msg: cantools.database.Message) -> FastCodec:
        c = compile_message(msg)
        return cls(msg.name, msg.frame_id, msg.length, c, c.names)

    def message(self, node_id: int, *values: float) -> can.Message:
        return can.Message(
            arbitration_id=node_id << 5 | self.cmd,
            data=self.codec.encode(*values),
            is_extended_id=False,
        )


@functools.cache
def _load(path: str) -> cantools.database.Database:
    """One parse per process (144 messages: ~0.3 s); the codecs only read it."""
    return cantools.database.load_file(path, strict=True)


class OdriveProtocol:
    """The CAN Simple messages of dbc/odrive-cansimple.dbc (node 0) as fast codecs."""

    def __init__(self, dbc_file: str | None = None):
        self.database = _load(dbc_file or str(dbc_path("odrive-cansimple.dbc")))
        self.codecs: dict[str, FastCodec] = {}
        for msg in self.database.messages:
            if msg.frame_id >> 5:
                continue  # node 0's layout serves every node
            try:
                self.codecs[msg.name.removeprefix("Axis0_")] = FastCodec.of(msg)
            except (ValueError, KeyError):
                continue  # Set_Input_Pos (scaled 16-bit feed-forwards): see `decode`
        c = self.codecs
        self.heartbeat, self.encoder = c["Heartbeat"], c["Get_Encoder_Estimates"]
        self.set_axis_state, self.set_controller_mode = (
            c["Set_Axis_State"],
            c["Set_Controller_Mode"],
        )
        self.set_input_torque, self.clear_errors = c["Set_Input_Torque"], c["Clear_Errors"]
        self.torques, self.estop, self.get_error = c["Get_Torques"], c["Estop"], c["Get_Error"]
        self.get_version, self.get_iq = c["Get_Version"], c["Get_Iq"]
        self.get_temperature, self.get_powers = c["Get_Temperature"], c["Get_Powers"]
        self.get_bus_voltage_current = c["Get_Bus_Voltage_Current"]
        self.set_input_vel, self.set_limits, self.reboot = (
            c["Set_Input_Vel"], c["Set_Limits"], c["Reboot"],
        )  # fmt: skip
        self.set_input_pos = self.database.get_message_by_name("Axis0_Set_Input_Pos")
        hb = self.database.get_message_by_name("Axis0_Heartbeat")
        self._choices = {s.name: s.choices or {} for s in hb.signals}

    def decode(self, name: str, data: bytes) -> dict:
        """Node 0's message `name` decoded by cantools (for the rare scaled layouts)."""
        msg = self.database.get_message_by_name(f"Axis0_{name}")
        return msg.decode(bytes(data).ljust(msg.length, b"\0"), decode_choices=False)

    def state_name(self, state: int) -> str:
        return str(self._choices["Axis_State"].get(state, f"state {state}"))

    def result_name(self, result: int) -> str:
        return str(self._choices["Procedure_Result"].get(result, f"result {result}"))

    def error_names(self, error: int) -> str:
        """The ODriveError bits of `error`, by name."""
        table = self._choices["Axis_Error"]
        names = [str(table.get(1 << b, f"0x{1 << b:X}")) for b in range(32) if error >> b & 1]
        return "|".join(names) or "NONE"

    def used_cmds(self) -> list[FastCodec]:
        """What drivers.odrive sends or reads."""
        return [
            self.heartbeat, self.encoder, self.set_axis_state, self.set_controller_mode,
            self.set_input_torque, self.clear_errors, self.torques, self.estop, self.get_error,
        ]  # fmt: skip


def address_space(cfg: Config) -> dict[int, str]:
    """CAN ID → its use: each configured node owns the 32 IDs node << 5 | cmd (CAN Simple),
    named from dbc/odrive-cansimple.dbc where the DBC lists the command."""
    db = OdriveProtocol().database
    names = {m.frame_id: m.name.removeprefix("Axis0_") for m in db.messages}
    return {
        n << 5 | cmd: f"ODrive node {n} {names.get(cmd, f'cmd 0x{cmd:02X}')}"
        for n in cfg.drives.node_ids
        for cmd in range(32)
    }


@dataclass
class _Axis:
    heartbeat_mono: float | None = None  # time.monotonic() of the last Heartbeat
    error: int = 0
    state: int | None = None
    result: int = 0
    state_since: float | None = None
    setpoint_Nm: float = 0.0  # at the motor
    torque_seen: bool = False
    estimates: int = 0  # Get_Encoder_Estimates received
    heartbeat_fault: str | None = None
    axis_fault: str | None = None
    stuck_fault: str | None = None
    request: int | None = None  # the last request sent: an AxisState, or CLEAR_ERRORS
    request_s: float = -math.inf  # loop time it was sent
    refusal: tuple[int, int] | None = None  # (error, procedure result) of the last error seen


class OdriveDriver(MotorDriver):
    """Four ODrive axes (CAN node IDs `drives.node_ids`) in torque control."""

    def __init__(self, cfg: Config, bus: Sender, reserved: Mapping[int, int] | None = None):
        super().__init__(bus)
        d, o = cfg.drives, cfg.drives.odrive
        self.o = o
        self.gear = d.gear_ratio
        self.max_speed_rad_s = cfg.safety.max_wheel_speed_rad_s
        self.node_ids = d.node_ids
        if any(n > 0x3F for n in d.node_ids):
            raise DriveStartupError(f"ODrive CAN node IDs are 0–63, got {d.node_ids}")
        self.p = OdriveProtocol()
        reserved = dict(reserved or {})
        self._shared: set[int] = set()
        for n in d.node_ids:
            for c in self.p.used_cmds():
                cid = n << 5 | c.cmd
                if cid not in reserved:
                    continue
                if reserved[cid] == c.length:
                    raise DriveStartupError(
                        f"drives.driver = odrive: node {n}'s {c.name} (0x{cid:03X}, DLC "
                        f"{c.length}) is also an ssmp frame of that DLC: move [frames] or "
                        "drives.node_ids"
                    )
                self._shared.add(cid)
        self._wheel = {n: i for i, n in enumerate(d.node_ids)}
        self.axes = [_Axis() for _ in range(4)]
        self._writes = 0  # cycles sent
        self._running = False
        self._stopping = False
        self._enabling_started = False
        self._clock: float | None = None
        self._hb_cmd, self._enc_cmd, self._tq_cmd = (
            self.p.heartbeat.cmd, self.p.encoder.cmd, self.p.torques.cmd,
        )  # fmt: skip
        self._echo_cmds = {c.cmd for c in self.p.used_cmds()}

    # --- received --------------------------------------------------------------------------
    def handle(self, msg: can.Message, now_s: float) -> bool:
        cid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame:
            return False
        i = self._wheel.get(cid >> 5)
        if i is None:
            return False
        cmd, data = cid & 0x1F, msg.data
        if cid in self._shared and len(data) != 8:
            return False  # the ssmp frame on a shared ID (see the module docstring)
        self._clock = now_s
        if msg.is_remote_frame:
            return True
        if cmd == self._enc_cmd:
            if len(data) != 8:
                self._reject(i, f"Get_Encoder_Estimates: DLC {len(data)}")
                return True
            pos, vel = self.p.encoder.codec.decode(data)
            self._feedback(i, pos, vel, now_s)
        elif cmd == self._hb_cmd:
            if len(data) != 8:
                self._reject(i, f"Heartbeat: DLC {len(data)}")
                return True
            error, state, result, _ = self.p.heartbeat.codec.decode(data)
            self._heartbeat(i, error, state, result)
        elif cmd == self._tq_cmd and len(data) == 8:
            _, estimate = self.p.torques.codec.decode(data)
            self.axes[i].torque_seen = True
            self.wheels[i].torque_Nm = estimate * self.gear
        elif cmd not in self._echo_cmds:
            return False
        return True

    def read_ids(self) -> frozenset[int]:
        """Each axis's Heartbeat, Get_Encoder_Estimates, Get_Torques and Get_Error."""
        cmds = (self._hb_cmd, self._enc_cmd, self._tq_cmd, self.p.get_error.cmd)
        return frozenset(n << 5 | c for n in self._wheel for c in cmds)

    def _reject(self, i: int, why: str) -> None:
        self.rejected += 1
        self.rejections.append((i, why))
        self.wheels[i].bad_in_row += 1

    def _feedback(self, i: int, pos_rev: float, vel_rev_s: float, now_s: float) -> None:
        w = self.wheels[i]
        speed = vel_rev_s * TWO_PI / self.gear
        if not (math.isfinite(pos_rev) and abs(speed) <= self.max_speed_rad_s):
            self._reject(i, f"encoder estimate {pos_rev} rev, {vel_rev_s} rev/s is implausible")
            return
        w.angle_rad = pos_rev * TWO_PI / self.gear
        w.speed_rad_s = speed
        if not self.axes[i].torque_seen:
            w.torque_Nm = self.axes[i].setpoint_Nm * self.gear
        a = self.axes[i]
        a.estimates += 1
        counter = a.estimates & 0xF  # lockstep: one per SSMP_Sync, so the cycle it answers
        w.stale_in_row = w.stale_in_row + 1 if counter == w.counter else 0
        w.bad_in_row = 0
        w.counter = counter
        w.received_s = now_s
        w.frames += 1

    def _heartbeat(self, i: int, error: int, state: int, result: int) -> None:
        a, w, p = self.axes[i], self.wheels[i], self.p
        a.heartbeat_mono = time.monotonic()
        a.heartbeat_fault = None
        if state != a.state:
            a.state_since, a.stuck_fault = self._clock, None
        a.error, a.state, a.result = error, state, result
        if error:
            a.refusal = (error, result)
        w.enabled = state == CLOSED_LOOP_CONTROL and error == 0
        w.state = p.state_name(state)  # the axis's own word, for the loop's messages
        if error:
            a.axis_fault = (
                f"axis error 0x{error:08X} ({p.error_names(error)}) in {p.state_name(state)}"
            )
        elif self._running and state != CLOSED_LOOP_CONTROL:
            a.axis_fault = (
                f"left CLOSED_LOOP_CONTROL: now {p.state_name(state)} "
                f"(procedure result {p.result_name(result)})"
            )
        else:
            a.axis_fault = None
        self._refresh(i)

    def _refresh(self, i: int) -> None:
        a = self.axes[i]
        why = (a.heartbeat_fault, a.axis_fault, a.stuck_fault)
        self.wheels[i].fault = "; ".join(w for w in why if w) or None

    def _check_heartbeats(self) -> None:
        now, limit = time.monotonic(), self.o.heartbeat_timeout_s
        for i, a in enumerate(self.axes):
            seen = a.heartbeat_mono
            if seen is None:
                if self._running:
                    a.heartbeat_fault = "no heartbeat"
                    self._refresh(i)
            elif now - seen > limit:
                a.heartbeat_fault = (
                    f"heartbeat lost: last {now - seen:.2f} s ago (limit {limit:g} s)"
                )
                self._refresh(i)

    # --- sent ------------------------------------------------------------------------------
    def _torques(self, motor_Nm: list[float]) -> None:
        send, enc = self.bus.send, self.p.set_input_torque
        for i, n in enumerate(self.node_ids):
            self.axes[i].setpoint_Nm = motor_Nm[i]
            send(enc.message(n, motor_Nm[i]))
        self._writes += 1

    def _due(self, a: _Axis, request: int, now: float) -> bool:
        """Send `request` now: it is new, or the axis has not followed it for retry_s."""
        return a.request != request or now - a.request_s >= self.o.request_retry_s

    def _sent(self, a: _Axis, request: int, now: float) -> None:
        a.request, a.request_s = request, now

    def enable(self) -> None:
        """Clear errors, request CLOSED_LOOP_CONTROL in torque passthrough, zero torque."""
        self._running = self._stopping = False
        p, send, now, limit = self.p, self.bus.send, self._clock, self.o.transition_timeout_s
        if not self._enabling_started:
            self._enabling_started = True
            for a in self.axes:
                a.state_since = now
        t = -math.inf if now is None else now
        for i, (n, a) in enumerate(zip(self.node_ids, self.axes)):
            # no heartbeat yet: nothing to ask; an error: clear it; IDLE: arm
            want = None if a.state is None else CLEAR_ERRORS if a.error else a.state
            if want == CLEAR_ERRORS and self._due(a, want, t):
                send(p.clear_errors.message(n, 0))
                self._sent(a, want, t)
            elif want == IDLE and self._due(a, CLOSED_LOOP_CONTROL, t):
                send(p.set_controller_mode.message(n, TORQUE_CONTROL, PASSTHROUGH))
                send(p.set_axis_state.message(n, CLOSED_LOOP_CONTROL))
                self._sent(a, CLOSED_LOOP_CONTROL, t)
            stuck = a.state != CLOSED_LOOP_CONTROL or a.error
            since = a.state_since
            if stuck and now is not None and since is not None and now - since > limit:
                held = "no heartbeat" if a.state is None else p.state_name(a.state)
                error, result = a.refusal if a.refusal and not a.error else (a.error, a.result)
                a.stuck_fault = (
                    f"did not reach CLOSED_LOOP_CONTROL: stuck in {held} for "
                    f"{now - a.state_since:.2f} s (axis error 0x{error:08X} "
                    f"{p.error_names(error)}, procedure result {p.result_name(result)})"
                )
                self._refresh(i)
        self._check_heartbeats()
        self._torques([0.0, 0.0, 0.0, 0.0])

    def write(self, tau_Nm: WheelTorques, enable: bool) -> None:
        if not enable:
            self.disable()
            return
        self._running, self._stopping = True, False
        self._check_heartbeats()
        g = self.gear
        self._torques(
            [
                tau_Nm[i] / g
                if math.isfinite(tau_Nm[i]) and a.state == CLOSED_LOOP_CONTROL
                else 0.0
                for i, a in enumerate(self.axes)
            ]
        )

    def disable(self) -> None:
        """Zero torque, then IDLE (power stage off): once per stop, again after retry_s
        while an axis's heartbeat says otherwise. A request whose send failed is not sent."""
        self._running = False
        if not self._stopping:
            self._stopping = True
            for a in self.axes:
                a.request = None  # a new stop: IDLE is due on every axis
        self._torques([0.0, 0.0, 0.0, 0.0])
        t = -math.inf if self._clock is None else self._clock
        for n, a in zip(self.node_ids, self.axes):
            if a.request == IDLE and (a.state == IDLE or not self._due(a, IDLE, t)):
                continue
            self.bus.send(self.p.set_axis_state.message(n, IDLE))
            self._sent(a, IDLE, t)

    def quantised(self, wheel: int, tau_Nm: float) -> float:
        """The wheel torque the axis gets for `tau_Nm` (float32 at the motor), in N·m."""
        (motor,) = struct.unpack("<f", struct.pack("<f", tau_Nm / self.gear))
        return motor * self.gear

    def setpoint(self, msg: can.Message) -> tuple[int, float] | None:
        """(wheel, N·m) of a logged Set_Input_Torque to one of the axes, else None."""
        cid = msg.arbitration_id
        i = self._wheel.get(cid >> 5)
        if i is None or cid & 0x1F != self.p.set_input_torque.cmd or len(msg.data) != 8:
            return None
        return i, self.p.set_input_torque.codec.decode(msg.data)[0] * self.gear

    def states(self) -> list[str | None]:
        """Each axis's state from its last heartbeat."""
        return [None if a.state is None else self.p.state_name(a.state) for a in self.axes]


class OdriveProbe(Probe):
    """Listens to each axis's Heartbeat (error, state, period) and asks by RTR for
    Get_Version (firmware, hardware) and Get_Error (active errors, disarm reason).
    Sends nothing else: no state request, no set-point."""

    def __init__(self, cfg: Config):
        self.node_ids = cfg.drives.node_ids
        self.p = OdriveProtocol()
        self.version = self.p.codecs["Get_Version"]
        self._wheel = {n: i for i, n in enumerate(self.node_ids)}
        self._hb: list[tuple[int, int, int] | None] = [None] * 4  # error, state, result
        self._period = [PeriodMeter() for _ in range(4)]
        self._versions: list[tuple[int, ...] | None] = [None] * 4
        self._errors: list[tuple[int, int] | None] = [None] * 4

    def handle(self, msg: can.Message) -> bool:
        cid = msg.arbitration_id
        i = self._wheel.get(cid >> 5)
        if i is None or msg.is_extended_id or msg.is_remote_frame or len(msg.data) != 8:
            return False
        cmd = cid & 0x1F
        if cmd == self.p.heartbeat.cmd:
            error, state, result, _ = self.p.heartbeat.codec.decode(msg.data)
            self._hb[i] = (error, state, result)
            self._period[i].seen(msg.timestamp)
        elif cmd == self.version.cmd:
            self._versions[i] = self.version.codec.decode(msg.data)
        elif cmd == self.p.get_error.cmd:
            self._errors[i] = self.p.get_error.codec.decode(msg.data)
        else:
            return cmd in {c.cmd for c in self.p.used_cmds()}
        return True

    def ask(self, bus: Sender, timeout_s: float) -> None:
        for n in self.node_ids:
            for cmd in (self.version.cmd, self.p.get_error.cmd):
                rtr = can.Message(
                    arbitration_id=n << 5 | cmd, is_remote_frame=True, dlc=8, is_extended_id=False
                )
                bus.send(rtr)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not all(self._versions):
            time.sleep(0.005)

    def reports(self) -> list[NodeReport]:
        out, p = [], self.p
        for i, n in enumerate(self.node_ids):
            r, hb = NodeReport(i, n), self._hb[i]
            v = self._versions[i]
            if v is not None:
                _, hw_ma, hw_mi, hw_var, fw_ma, fw_mi, fw_rev, dev = v
                r.identity = (
                    f"firmware {fw_ma}.{fw_mi}.{fw_rev}{'-dev' if dev else ''}, "
                    f"hardware {hw_ma}.{hw_mi}.{hw_var}"
                )
            if hb is None:
                r.answered = v is not None
                r.problem = "no Heartbeat" + ("" if v is None else " (but Get_Version answered)")
                out.append(r)
                continue
            error, state, _ = hb
            r.answered = True
            r.state = p.state_name(state)
            r.heartbeat_period_s = self._period[i].period_s
            active = error | (self._errors[i][0] if self._errors[i] else 0)
            if active:
                r.errors = p.error_names(active)
                r.problem = f"axis error 0x{active:08X} ({r.errors})"
            elif state != IDLE:
                r.problem = f"in {r.state}, not IDLE (another master, or not calibrated?)"
            if v is None:
                r.identity = "no answer to the Get_Version RTR"
            out.append(r)
        return out
