"""The generic driver: the project's own protocol of dbc/ssmp.dbc."""

from __future__ import annotations

import math

import can

from ssmp_ctrl.core.controller import WheelTorques
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.codec import CodecError
from ssmp_ctrl.protocol.frames import (
    DriveFault,
    DriveState,
    FrameError,
    SsmpProtocol,
    TorqueCommand,
    WheelFeedback,
)

from .base import MotorDriver, NodeReport, PeriodMeter, Probe, Sender


def address_space(cfg: Config) -> dict[int, str]:
    """CAN ID → what the four generic drives use it for: their SSMP_TorqueCmd and
    SSMP_Feedback frames (a base in [frames] + the node ID)."""
    f, ids = cfg.frames, {}
    for i, n in enumerate(cfg.drives.node_ids):
        ids[f.torque_cmd_base + n] = f"node {n} SSMP_TorqueCmd_W{i + 1}"
        ids[f.feedback_base + n] = f"node {n} SSMP_Feedback_W{i + 1}"
    return ids


class GenericDriver(MotorDriver):
    """One SSMP_TorqueCmd frame per wheel and cycle; SSMP_Feedback frames back.

    The encoder count wraps (modulo `protocol.encoder_modulo`, 16384 for the 14-bit
    signal); the angle is unwrapped from count differences, so feedback must arrive
    faster than half a wrap (8192 counts) of wheel travel.

    A drive that reports FAULT COMMAND_TIMEOUT (its own watchdog saw the controller
    silent) is reset by `enable()` with Enable = 0, the reset the DBC specifies; the next
    cycles enable it again.
    """

    def __init__(
        self,
        bus: Sender,
        protocol: SsmpProtocol,
        counts_per_rev: int,
        max_speed_rad_s: float = math.inf,
    ):
        super().__init__(bus)
        self.protocol = protocol
        self.max_speed_rad_s = max_speed_rad_s
        self.rad_per_count = 2 * math.pi / counts_per_rev
        self._last_count: list[int | None] = [None] * 4
        self._fault_code = [DriveFault.NONE] * 4  # the last feedback's FaultCode in FAULT
        self._tx_counter = 0
        # feedback ID → (wheel, compiled decode): one dict look-up per received frame
        self._feedback = {
            c.frame_id: (i, c.compiled.decode) for i, c in enumerate(protocol.feedback)
        }
        # one message per wheel, its payload replaced each cycle (python-can's send
        # copies or serialises what it sends; the frame log copies what it keeps)
        self._tx = [
            can.Message(arbitration_id=c.frame_id, data=bytes(c.length), is_extended_id=False)
            for c in protocol.torque
        ]
        self._encode = [c.encode_values for c in protocol.torque]
        self._state_names = {int(s): s.name for s in DriveState}
        self._wrap = protocol.encoder_modulo

    def handle(self, msg: can.Message, now_s: float) -> bool:
        entry = self._feedback.get(msg.arbitration_id)
        if entry is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return False
        wheel, decode = entry
        try:
            values = decode(msg.data)
            if not abs(values[1]) <= self.max_speed_rad_s:
                raise FrameError(f"wheel speed {values[1]} rad/s is implausible")
        except (CodecError, FrameError) as exc:
            self.rejected += 1
            self.rejections.append((wheel, str(exc)))
            self.wheels[wheel].bad_in_row += 1
            return True
        self._update(wheel, *values, now_s)
        return True

    def _update(
        self,
        wheel: int,
        count: int,
        speed_rad_s: float,
        torque_Nm: float,
        drive_state: int,
        fault_code: int,
        counter: int,
        now_s: float,
    ) -> None:
        w = self.wheels[wheel]
        last = self._last_count[wheel]
        if last is not None:
            wrap = self._wrap
            delta = (count - last + wrap // 2) % wrap - wrap // 2
            w.angle_rad += delta * self.rad_per_count
        else:
            w.angle_rad = count * self.rad_per_count
        self._last_count[wheel] = count
        w.speed_rad_s = speed_rad_s
        w.torque_Nm = torque_Nm
        w.enabled = drive_state == DriveState.ENABLED
        w.state = self._state_names.get(drive_state) or f"state {drive_state}"
        in_fault = drive_state == DriveState.FAULT
        w.fault = f"drive reports FAULT ({_fault_name(fault_code)})" if in_fault else None
        self._fault_code[wheel] = fault_code if in_fault else DriveFault.NONE
        w.received_s = now_s
        w.stale_in_row = w.stale_in_row + 1 if counter == w.counter else 0
        w.bad_in_row = 0
        w.counter = counter
        w.frames += 1

    def read_ids(self) -> frozenset[int]:
        """The four SSMP_Feedback IDs."""
        return frozenset(self._feedback)

    def setpoint(self, msg: can.Message) -> tuple[int, float] | None:
        codec = self.protocol.codec(msg.arbitration_id)
        if codec is None or codec not in self.protocol.torque:
            return None
        try:
            cmd = codec.decode(msg)
        except FrameError:
            return None
        assert isinstance(cmd, TorqueCommand)
        return (cmd.wheel, cmd.torque_Nm) if cmd.enable else None

    def quantised(self, wheel: int, tau_Nm: float) -> float:
        cmd = self.protocol.decode(self.protocol.encode_torque(wheel, tau_Nm, True, 0))
        assert isinstance(cmd, TorqueCommand)
        return cmd.torque_Nm

    def write(self, tau_Nm: WheelTorques, enable: bool) -> None:
        counter = self._tx_counter
        self._tx_counter = (counter + 1) & 0xF
        send, tx, encode, on = self.bus.send, self._tx, self._encode, int(enable)
        for wheel in range(4):
            msg = tx[wheel]
            msg.data = encode[wheel](tau_Nm[wheel] if enable else 0.0, on, counter)
            send(msg)

    def enable(self) -> None:
        """Enable with zero torque; a drive in FAULT COMMAND_TIMEOUT gets Enable = 0, its reset."""
        counter = self._tx_counter
        self._tx_counter = (counter + 1) & 0xF
        send, tx, encode = self.bus.send, self._tx, self._encode
        for wheel in range(4):
            reset = self._fault_code[wheel] == DriveFault.COMMAND_TIMEOUT
            msg = tx[wheel]
            msg.data = encode[wheel](0.0, int(not reset), counter)
            send(msg)


def _fault_name(code: int) -> str:
    try:
        return DriveFault(code).name
    except ValueError:
        return f"code {code}"  # a drive's own code the DBC does not name


class GenericProbe(Probe):
    """The generic drives announce themselves: SSMP_Feedback carries state and fault
    code (the protocol has no identity frame, and nothing to ask)."""

    def __init__(self, cfg: Config, protocol: SsmpProtocol):
        self.cfg = cfg
        self.protocol = protocol
        self._last: list[WheelFeedback | None] = [None] * 4
        self._bad = [0] * 4
        self._period = [PeriodMeter() for _ in range(4)]

    def handle(self, msg: can.Message) -> bool:
        codec = self.protocol.codec(msg.arbitration_id)
        if msg.is_remote_frame or codec is None or codec not in self.protocol.feedback:
            return False
        wheel = self.protocol.feedback.index(codec)
        try:
            fb = codec.decode(msg)
        except FrameError:
            self._bad[wheel] += 1
            return True
        assert isinstance(fb, WheelFeedback)
        self._last[wheel] = fb
        self._period[wheel].seen(msg.timestamp)
        return True

    def ask(self, bus: Sender, timeout_s: float) -> None:
        pass  # the feedback is periodic: listening is asking

    def reports(self) -> list[NodeReport]:
        out = []
        for i, n in enumerate(self.cfg.drives.node_ids):
            fb, r = self._last[i], NodeReport(i, n)
            if fb is None:
                r.problem = "no SSMP_Feedback" + (
                    f" (only {self._bad[i]} frames failing their check)" if self._bad[i] else ""
                )
            else:
                r.answered = True
                r.state = DriveState(fb.drive_state).name
                r.identity = "not reported (generic protocol)"
                r.heartbeat_period_s = self._period[i].period_s
                if fb.fault_code:
                    r.errors = _fault_name(fb.fault_code)
                if fb.drive_state in (DriveState.FAULT, DriveState.BOOTING):
                    r.problem = f"drive {r.state}" + (f" ({r.errors})" if r.errors else "")
                elif self._bad[i]:
                    r.problem = f"{self._bad[i]} feedback frames failed their DLC/checksum check"
            out.append(r)
        return out
