"""The generic driver: the project's own protocol of dbc/ssmp.dbc, in one of its frame
sets (`drives.frame_set`): `GenericDriver` for ``classic``, `MultiWheelDriver` for
``packed`` and ``fd`` (one command frame for the four wheels, a frame per dual-axis
drive back)."""

from __future__ import annotations

import dataclasses
import math

import can

from ssmp_ctrl.core.controller import WheelTorques
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.codec import CodecError
from ssmp_ctrl.protocol.frames import (
    DriveFault,
    DriveFeedback,
    DriveState,
    DriveStatus,
    FeedbackRow,
    FrameError,
    SsmpProtocol,
    TorqueCommand,
    TorqueCommands,
    WheelFeedback,
)

from .base import MotorDriver, NodeReport, PeriodMeter, Probe, Sender


def address_space(cfg: Config) -> dict[int, str]:
    """CAN ID → what the generic drives use it for. Classic: their SSMP_TorqueCmd and
    SSMP_Feedback frames (a base in [frames] + the node ID); packed and fd: the command
    frame and each dual-axis drive's frames (a base + the DBC's offset)."""
    from ssmp_ctrl.protocol.framesets import LAYOUTS, frame_ids, load_messages

    f, ids, d = cfg.frames, {}, cfg.drives
    if d.frame_set == "classic":
        for i, n in enumerate(d.node_ids):
            ids[f.torque_cmd_base + n] = f"node {n} SSMP_TorqueCmd_W{i + 1}"
            ids[f.feedback_base + n] = f"node {n} SSMP_Feedback_W{i + 1}"
        return ids
    layout = LAYOUTS[d.frame_set]
    where = frame_ids(load_messages(d.frame_set), f, d.node_ids)
    for name, wheels in (*layout.torque, *layout.feedback, *layout.status):
        who = "both drives" if len(wheels) == 4 else ("left", "right")[wheels[0] >= 2] + " drive"
        ids[where[name]] = f"{who} {name}"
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
        self._half_wrap = self._wrap // 2
        # the drive state and fault code `wheels[i]`'s enabled/state/fault were set from
        self._shown_state: list[int | None] = [None] * 4
        self._shown_code: list[int | None] = [None] * 4

    def handle(self, msg: can.Message, now_s: float) -> bool:
        entry = self._feedback.get(msg.arbitration_id)
        if entry is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return False
        wheel, decode = entry
        try:
            row = decode(msg.data)
        except CodecError as exc:
            self._reject(wheel, str(exc))
            return True
        if not abs(row[1]) <= self.max_speed_rad_s:
            self._reject(wheel, f"wheel speed {row[1]} rad/s is implausible")
            return True
        self._update(wheel, row, now_s)
        return True

    def _reject(self, wheel: int, why: str) -> None:
        self.rejected += 1
        self.rejections.append((wheel, why))
        self.wheels[wheel].bad_in_row += 1

    def _update(self, wheel: int, row: FeedbackRow, now_s: float) -> None:
        """`wheels[wheel]` from one valid feedback (`FeedbackRow`: SSMP_Feedback's signals)."""
        count, speed_rad_s, torque_Nm, drive_state, fault_code, counter = row
        w = self.wheels[wheel]
        last = self._last_count[wheel]
        if last is not None:
            half = self._half_wrap
            delta = (count - last + half) % self._wrap - half
            w.angle_rad += delta * self.rad_per_count
        else:
            w.angle_rad = count * self.rad_per_count
        self._last_count[wheel] = count
        w.speed_rad_s = speed_rad_s
        w.torque_Nm = torque_Nm
        if drive_state != self._shown_state[wheel] or fault_code != self._shown_code[wheel]:
            # the state's words only when state or fault code change (only here are they set)
            self._shown_state[wheel], self._shown_code[wheel] = drive_state, fault_code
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
        self._status = [0] * 4  # packed: the last SSMP_PackedStatus fault codes

    def handle(self, msg: can.Message) -> bool:
        codec = self.protocol.codec(msg.arbitration_id)
        p = self.protocol
        if msg.is_remote_frame or codec is None or codec not in (*p.feedback, *p.status):
            return False
        try:
            frame = codec.decode(msg)
        except FrameError:
            for wheel in codec.wheels:
                self._bad[wheel] += 1
            return True
        if isinstance(frame, DriveStatus):  # packed: the fault codes of its wheels
            for wheel, code in zip(frame.wheels, frame.fault_code, strict=True):
                self._status[wheel] = code
            return True
        fbs = frame.feedback if isinstance(frame, DriveFeedback) else (frame,)
        for fb in fbs:
            assert isinstance(fb, WheelFeedback)
            if fb.fault_code < 0:  # packed fast frame: the code from the status frame
                fb = dataclasses.replace(fb, fault_code=self._status[fb.wheel])
            self._last[fb.wheel] = fb
            self._period[fb.wheel].seen(msg.timestamp)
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


class MultiWheelDriver(GenericDriver):
    """The packed and fd frame sets: one command frame for the four wheels per cycle;
    back, one feedback frame per dual-axis drive (two wheels), and with packed a status
    frame per drive (measured torque, fault codes) every 10th cycle and on a change.

    Each wheel keeps its own state as with `GenericDriver`: a feedback frame updates
    both its wheels (its Counter is both wheels' counter), a frame failing its check or
    with an implausible speed counts as bad for both. Packed: the fault code and
    measured torque are the last status frame's (the drives send it before the fast
    frame whose state changed, so a FAULT arrives with its reason)."""

    def __init__(
        self,
        bus: Sender,
        protocol: SsmpProtocol,
        counts_per_rev: int,
        max_speed_rad_s: float = math.inf,
    ):
        super().__init__(bus, protocol, counts_per_rev, max_speed_rad_s)
        if protocol.frame_set == "classic":
            raise ValueError("MultiWheelDriver serves the packed and fd frame sets")
        fields = protocol.feedback_fields
        k = len(fields)
        at = {f: i for i, f in enumerate(fields)}
        # feedback ID → (decode, wheels, values per wheel, field positions, is status)
        self._rx = {
            c.frame_id: (c.compiled.decode, c.wheels, k, at, False) for c in protocol.feedback
        }
        self._rx |= {
            c.frame_id: (c.compiled.decode, c.wheels, 2, {}, True) for c in protocol.status
        }
        self._torque = [0.0] * 4  # packed: the last status frame's measured torques
        self._code = [0] * 4  # packed: the last status frame's fault codes
        cmd = protocol.torque[0]
        self._cmd = can.Message(
            arbitration_id=cmd.frame_id, data=bytes(cmd.length), is_extended_id=False,
            is_fd=cmd.is_fd, bitrate_switch=cmd.is_fd,
        )  # fmt: skip
        self._encode_cmd = cmd.encode_values

    def read_ids(self) -> frozenset[int]:
        """The feedback frame of each dual-axis drive, and with packed its status frame."""
        return frozenset(self._rx)

    def handle(self, msg: can.Message, now_s: float) -> bool:
        entry = self._rx.get(msg.arbitration_id)
        if entry is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return False
        decode, wheels, k, at, status = entry
        try:
            values = decode(msg.data)
            if not status:
                i = at["WheelSpeed"]
                for j in range(len(wheels)):
                    speed = values[k * j + i]
                    if not abs(speed) <= self.max_speed_rad_s:
                        raise FrameError(f"wheel speed {speed} rad/s is implausible")
        except (CodecError, FrameError) as exc:
            self.rejected += 1
            for wheel in wheels:
                self.rejections.append((wheel, str(exc)))
                self.wheels[wheel].bad_in_row += 1
            return True
        if status:
            for j, wheel in enumerate(wheels):
                self._torque[wheel] = values[2 * j]
                self._code[wheel] = values[2 * j + 1]
                self.wheels[wheel].torque_Nm = values[2 * j]
            return True
        counter = values[-1]
        full = "FaultCode" in at
        for j, wheel in enumerate(wheels):
            v = values[k * j : k * (j + 1)]
            row = (
                v[at["EncoderCount"]],
                v[at["WheelSpeed"]],
                v[at["TorqueMeasured"]] if full else self._torque[wheel],
                v[at["DriveState"]],
                v[at["FaultCode"]] if full else self._code[wheel],
                counter,
            )
            self._update(wheel, row, now_s)
        return True

    def setpoint(self, msg: can.Message) -> tuple[int, float] | None:
        """The first wheel's: use `setpoints` for all four."""
        points = self.setpoints(msg)
        return points[0] if points else None

    def setpoints(self, msg: can.Message) -> list[tuple[int, float]]:
        codec = self.protocol.codec(msg.arbitration_id)
        if codec is None or codec not in self.protocol.torque:
            return []
        try:
            cmds = codec.decode(msg)
        except FrameError:
            return []
        assert isinstance(cmds, TorqueCommands)
        return [(c.wheel, c.torque_Nm) for c in cmds.commands if c.enable]

    def quantised(self, wheel: int, tau_Nm: float) -> float:
        torques = [0.0] * 4
        torques[wheel] = tau_Nm
        (msg,) = self.protocol.encode_torques(torques, [True] * 4, 0)
        cmds = self.protocol.decode(msg)
        assert isinstance(cmds, TorqueCommands)
        return cmds.commands[wheel].torque_Nm

    def write(self, tau_Nm: WheelTorques, enable: bool) -> None:
        counter = self._tx_counter
        self._tx_counter = (counter + 1) & 0xF
        msg, on = self._cmd, int(enable)
        if enable:
            msg.data = self._encode_cmd(*tau_Nm, on, on, on, on, counter)
        else:
            msg.data = self._encode_cmd(0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0, counter)
        self.bus.send(msg)

    def enable(self) -> None:
        """Enable with zero torque; a wheel in FAULT COMMAND_TIMEOUT gets Enable = 0, its reset."""
        counter = self._tx_counter
        self._tx_counter = (counter + 1) & 0xF
        on = [int(c != DriveFault.COMMAND_TIMEOUT) for c in self._fault_code]
        self._cmd.data = self._encode_cmd(0.0, 0.0, 0.0, 0.0, *on, counter)
        self.bus.send(self._cmd)
