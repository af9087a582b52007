"""The ssmp CAN protocol: dbc/ssmp.dbc read with cantools, with the IDs of the config.

Both ends of the bus use this one module: the controller and generic driver, the SIL
plant, the logger's decoder. Each message is compiled from its cantools definition
when the DBC is loaded (`ssmp_ctrl.protocol.codec`); decoding never uses value tables;
encoding clamps every signal to its DBC range (a wrapped int16 torque would reverse
a wheel) and fills in the checksum.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

import can
import cantools

from dbc import dbc_path
from ssmp_ctrl.params import ConfigError, Frames
from ssmp_ctrl.protocol.codec import CodecError, compile_message

WHEELS = 4
REQUIRED_MESSAGES = (
    *(f"SSMP_TorqueCmd_W{i}" for i in range(1, 5)),
    *(f"SSMP_Feedback_W{i}" for i in range(1, 5)),
    "SSMP_LocPose", "SSMP_LocVelocity", "SSMP_Sync", "SSMP_SimStep",
    "SSMP_CtrlHeartbeat", "SSMP_EStop",
)  # fmt: skip


class DriveState(IntEnum):
    """DriveStateTable of dbc/ssmp.dbc."""

    DISABLED = 0
    ENABLED = 1
    FAULT = 2
    BOOTING = 3


class DriveFault(IntEnum):
    """FaultCodeTable of dbc/ssmp.dbc (feedback FaultCode)."""

    NONE = 0
    OVERCURRENT = 1
    OVERTEMP = 2
    INTERNAL = 3
    COMMAND_TIMEOUT = 4  # no valid torque command within the drive's command timeout


class ControllerState(IntEnum):
    """Value table of SSMP_CtrlHeartbeat.State."""

    INIT = 0
    ENABLING = 1
    RUNNING = 2
    STOPPING = 3
    STOPPED = 4
    FAULT = 5
    ESTOP = 6


class StopReason(IntEnum):
    """Value table of SSMP_CtrlHeartbeat.FaultCode: why the controller stopped."""

    NONE = 0
    SIGNAL = 1
    FEEDBACK_TIMEOUT = 2
    DRIVE_FAULT = 3
    ESTOP = 4
    BAD_FRAMES = 5
    SEND_FAILED = 6
    NON_FINITE = 7
    LOCALIZATION_LOST = 8
    EXCEPTION = 9
    FOLLOWING_ERROR = 10
    RECV_FAILED = 11


@dataclass(frozen=True)
class TorqueCommand:
    wheel: int  # 0..3
    torque_Nm: float
    enable: bool
    counter: int


@dataclass(frozen=True)
class WheelFeedback:
    wheel: int  # 0..3
    encoder_count: int
    speed_rad_s: float
    torque_Nm: float
    drive_state: int  # DriveStateTable
    fault_code: int  # FaultCodeTable
    counter: int


@dataclass(frozen=True)
class LocPose:
    x_m: float
    y_m: float
    phi_rad: float
    counter: int


@dataclass(frozen=True)
class LocVelocity:
    v_mps: float
    v_lat_mps: float  # positive towards the platform's right
    omega_rad_s: float
    counter: int


@dataclass(frozen=True)
class Sync:
    cycle: int


@dataclass(frozen=True)
class SimStep:
    cycle: int


@dataclass(frozen=True)
class Heartbeat:
    state: int  # ControllerState
    counter: int
    fault_code: int


@dataclass(frozen=True)
class EStop:
    active: bool
    counter: int


Frame = TorqueCommand | WheelFeedback | LocPose | LocVelocity | Sync | SimStep | Heartbeat | EStop


class FrameError(ValueError):
    """A frame with one of our IDs that fails its DLC or checksum check."""


def checksum(frame_id: int, data: bytes | bytearray, skip: int) -> int:
    """0xFF XOR (sum of the payload bytes but `skip`, plus both ID bytes) mod 256."""
    total = (frame_id & 0xFF) + (frame_id >> 8) + sum(data) - data[skip]
    return 0xFF ^ (total & 0xFF)


class _Codec:
    """One DBC message at a configured ID, compiled (`ssmp_ctrl.protocol.codec`):
    clamped encode, checked decode into `build`.

    `encode_values(*values)` and `build(*values)` take the signals in `order`."""

    def __init__(
        self,
        message: cantools.database.Message,
        frame_id: int,
        order: tuple[str, ...],
        build: Callable[..., Frame],
    ):
        self.message = message
        self.frame_id = frame_id
        self.build = build
        self.length = message.length
        self.order = order
        has_checksum = any(s.name == "Checksum" for s in message.signals)
        self.compiled = compile_message(
            message, frame_id, "Checksum" if has_checksum else None, order
        )
        self.checksum_byte = self.compiled.checksum_byte
        self.encode_values = self.compiled.encode
        self._decode = self.compiled.decode

    def encode(self, values: dict[str, float]) -> can.Message:
        """The frame of the named signal `values` (the checksum is filled in)."""
        data = self.encode_values(*(values[n] for n in self.order))
        return can.Message(arbitration_id=self.frame_id, data=data, is_extended_id=False)

    def decode(self, msg: can.Message) -> Frame:
        try:
            return self.build(*self._decode(msg.data))
        except CodecError as exc:
            raise FrameError(str(exc)) from None


class SsmpProtocol:
    """Encoders and decoders of every ssmp frame, at the IDs of `frames` and `node_ids`."""

    def __init__(
        self,
        frames: Frames | None = None,
        node_ids: tuple[int, int, int, int] = (1, 2, 3, 4),
        dbc_file: str | Path | None = None,
    ):
        frames = frames or Frames()
        path = str(dbc_file or dbc_path())
        try:
            self.database = cantools.database.load_file(path, strict=True)
            for name in REQUIRED_MESSAGES:
                self.database.get_message_by_name(name)
        except (
            OSError,
            KeyError,
            ValueError,
            cantools.database.UnsupportedDatabaseFormatError,
        ) as exc:
            raise ConfigError(
                f"{path}: not a usable ssmp DBC: {type(exc).__name__}: {exc}"
            ) from None
        get = self.database.get_message_by_name

        def torque(w: int) -> Callable[..., Frame]:
            return lambda tq, en, ctr: TorqueCommand(w, tq, bool(en), ctr)

        def feedback(w: int) -> Callable[..., Frame]:
            return lambda enc, spd, tq, st, fc, ctr: WheelFeedback(w, enc, spd, tq, st, fc, ctr)

        torque_order = ("Torque", "Enable", "Counter")
        feedback_order = (
            "EncoderCount", "WheelSpeed", "TorqueMeasured", "DriveState", "FaultCode", "Counter",
        )  # fmt: skip
        try:
            self.torque = [
                _Codec(
                    get(f"SSMP_TorqueCmd_W{i + 1}"),
                    frames.torque_cmd_base + n,
                    torque_order,
                    torque(i),
                )
                for i, n in enumerate(node_ids)
            ]
            self.feedback = [
                _Codec(
                    get(f"SSMP_Feedback_W{i + 1}"),
                    frames.feedback_base + n,
                    feedback_order,
                    feedback(i),
                )
                for i, n in enumerate(node_ids)
            ]
            self.loc_pose = _Codec(
                get("SSMP_LocPose"), frames.loc_pose, ("X", "Y", "Phi", "Counter"), LocPose
            )
            self.loc_velocity = _Codec(
                get("SSMP_LocVelocity"),
                frames.loc_velocity,
                ("V", "VLat", "Omega", "Counter"),
                LocVelocity,
            )
            self.sync = _Codec(get("SSMP_Sync"), frames.sync, ("Cycle",), Sync)
            self.sim_step = _Codec(get("SSMP_SimStep"), frames.sim_step, ("Cycle",), SimStep)
            self.heartbeat = _Codec(
                get("SSMP_CtrlHeartbeat"),
                frames.heartbeat,
                ("State", "Counter", "FaultCode"),
                Heartbeat,
            )
            self.estop = _Codec(
                get("SSMP_EStop"),
                frames.estop,
                ("EStopActive", "Counter"),
                lambda active, ctr: EStop(bool(active), ctr),
            )
        except (KeyError, ValueError) as exc:
            raise ConfigError(f"{path}: not a usable ssmp DBC: {exc}") from None
        codecs = [
            *self.torque, *self.feedback, self.loc_pose, self.loc_velocity,
            self.sync, self.sim_step, self.heartbeat, self.estop,
        ]  # fmt: skip
        self._by_id = {c.frame_id: c for c in codecs}
        encoder = self.feedback[0].message.get_signal_by_name("EncoderCount")
        self.encoder_modulo = 1 << encoder.length  # EncoderCount wraps modulo this
        if len(self._by_id) != len(codecs):
            raise ConfigError("frame IDs collide: check [frames] and drives.node_ids")
        beyond = [f"{c.message.name} 0x{c.frame_id:X}" for c in codecs if c.frame_id > 0x7FF]
        if beyond:
            raise ConfigError(f"frame IDs beyond 11 bits: {', '.join(beyond)}: check [frames]")

    @property
    def codecs(self) -> list[_Codec]:
        return list(self._by_id.values())

    def codec(self, frame_id: int) -> _Codec | None:
        return self._by_id.get(frame_id)

    # --- encoders -------------------------------------------------------------------------
    @staticmethod
    def _message(codec: _Codec, data: bytearray) -> can.Message:
        return can.Message(arbitration_id=codec.frame_id, data=data, is_extended_id=False)

    def torque_payload(self, wheel: int, torque_Nm: float, enable: bool, counter: int):
        """The payload of `encode_torque` (for a driver that reuses its messages)."""
        return self.torque[wheel].encode_values(torque_Nm, int(enable), counter & 0xF)

    def encode_torque(self, wheel: int, torque_Nm: float, enable: bool, counter: int):
        return self._message(
            self.torque[wheel], self.torque_payload(wheel, torque_Nm, enable, counter)
        )

    def encode_feedback(self, fb: WheelFeedback) -> can.Message:
        codec = self.feedback[fb.wheel]
        return self._message(
            codec,
            codec.encode_values(
                fb.encoder_count % self.encoder_modulo,
                fb.speed_rad_s,
                fb.torque_Nm,
                fb.drive_state,
                fb.fault_code,
                fb.counter & 0xF,
            ),
        )

    def encode_loc(self, pose: LocPose, vel: LocVelocity) -> tuple[can.Message, can.Message]:
        p, v = self.loc_pose, self.loc_velocity
        return (
            self._message(p, p.encode_values(pose.x_m, pose.y_m, pose.phi_rad, pose.counter & 0xF)),
            self._message(
                v,
                v.encode_values(vel.v_mps, vel.v_lat_mps, vel.omega_rad_s, vel.counter & 0xF),
            ),
        )

    def encode_sync(self, cycle: int) -> can.Message:
        return self._message(self.sync, self.sync.encode_values(cycle & 0xFFFF))

    def encode_sim_step(self, cycle: int) -> can.Message:
        return self._message(self.sim_step, self.sim_step.encode_values(cycle & 0xFFFF))

    def encode_heartbeat(self, state: int, counter: int, fault_code: int = 0) -> can.Message:
        h = self.heartbeat
        return self._message(h, h.encode_values(state, counter & 0xF, fault_code))

    def encode_estop(self, active: bool, counter: int) -> can.Message:
        e = self.estop
        return self._message(e, e.encode_values(int(active), counter & 0xF))

    # --- decoder --------------------------------------------------------------------------
    def decode(self, msg: can.Message) -> Frame | None:
        """The frame's meaning, or None for an ID that is not ours (or a remote/error frame).

        Raises `FrameError` for one of our IDs with a wrong DLC or checksum."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        codec = self._by_id.get(msg.arbitration_id)
        return None if codec is None else codec.decode(msg)
