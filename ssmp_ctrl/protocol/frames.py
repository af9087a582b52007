"""The ssmp CAN protocol: dbc/ssmp.dbc read with cantools, with the IDs of the config.

The frame set (`drives.frame_set`, `ssmp_ctrl.protocol.framesets`) picks the DBC:
``classic`` (dbc/ssmp.dbc, a torque and a feedback frame per wheel), ``packed``
(dbc/ssmp-packed.dbc) or ``fd`` (dbc/ssmp-fd.dbc), whose wheel frames carry several
wheels: they decode to `TorqueCommands`, `DriveFeedback` and `DriveStatus`.

Both ends of the bus use this one module: the controller and generic driver, the SIL
plant, the logger's decoder. Each message is compiled from its cantools definition
when the DBC is loaded (`ssmp_ctrl.protocol.codec`); decoding never uses value tables;
encoding clamps every signal to its DBC range (a wrapped int16 torque would reverse
a wheel) and fills in the checksum.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

import can
import cantools

from dbc import dbc_path
from ssmp_ctrl.params import Config, ConfigError, Frames
from ssmp_ctrl.protocol.codec import CodecError, compile_message
from ssmp_ctrl.protocol.framesets import LAYOUTS, SHARED, frame_ids, messages_of

WHEELS = 4
FEEDBACK_FIELDS = ("EncoderCount", "WheelSpeed", "TorqueMeasured", "DriveState", "FaultCode")
STATUS_FIELDS = ("TorqueMeasured", "FaultCode")  # packed: SSMP_PackedStatus, per wheel
FEEDBACK_ROW = (*FEEDBACK_FIELDS, "Counter")  # a `FeedbackRow`; SSMP_Feedback's signal order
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


FeedbackRow = tuple[int, float, float, int, int, int]
"""One wheel's feedback as plain values, `FEEDBACK_ROW` order: a `WheelFeedback` without
its wheel (encoder count, rad/s, N·m, DriveStateTable, FaultCodeTable, counter)."""


def _feedback_row(fb: WheelFeedback) -> FeedbackRow:
    return (fb.encoder_count, fb.speed_rad_s, fb.torque_Nm, fb.drive_state, fb.fault_code,
            fb.counter)  # fmt: skip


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


@dataclass(frozen=True)
class TorqueCommands:
    """packed, fd: the one command frame of a cycle, the four wheels' commands."""

    commands: tuple[TorqueCommand, ...]


@dataclass(frozen=True)
class DriveFeedback:
    """packed, fd: one dual-axis drive's feedback frame, its wheels' feedback. In the
    packed fast frame, torque_Nm is nan and fault_code -1: they are in `DriveStatus`."""

    feedback: tuple[WheelFeedback, ...]


@dataclass(frozen=True)
class DriveStatus:
    """packed: a drive's status frame, measured torque and fault code of its wheels."""

    wheels: tuple[int, ...]
    torque_Nm: tuple[float, ...]
    fault_code: tuple[int, ...]
    counter: int


Frame = (
    TorqueCommand | WheelFeedback | LocPose | LocVelocity | Sync | SimStep | Heartbeat | EStop
    | TorqueCommands | DriveFeedback | DriveStatus
)  # fmt: skip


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
        self.is_fd = bool(message.is_fd)  # sent as CAN FD with bit-rate switch
        self.wheels: tuple[int, ...] = ()  # the wheels a wheel frame carries (0..3)
        has_checksum = any(s.name == "Checksum" for s in message.signals)
        self.compiled = compile_message(
            message, frame_id, "Checksum" if has_checksum else None, order
        )
        self.checksum_byte = self.compiled.checksum_byte
        self.encode_values = self.compiled.encode
        self._decode = self.compiled.decode

    def encode(self, values: dict[str, float]) -> can.Message:
        """The frame of the named signal `values` (the checksum is filled in)."""
        return self.message_of(self.encode_values(*(values[n] for n in self.order)))

    def message_of(self, data: bytes | bytearray) -> can.Message:
        """A frame of this codec's ID carrying `data` (CAN FD with BRS for an FD message).

        The payload stays the object given, `bytes` from the codec: `can.Message` would
        make a `bytearray` of it, which python-can's `virtual` deep-copies at every send
        for ~4 µs more than a `bytes` payload (the drivers' reused messages carry `bytes`
        too). Whoever changes a payload in place makes a `bytearray` of it first."""
        fd = self.is_fd
        msg = can.Message(
            arbitration_id=self.frame_id, dlc=len(data), is_extended_id=False,
            is_fd=fd, bitrate_switch=fd,
        )  # fmt: skip
        msg.data = data
        return msg

    def decode(self, msg: can.Message) -> Frame:
        try:
            return self.build(*self._decode(msg.data))
        except CodecError as exc:
            raise FrameError(str(exc)) from None


class SsmpProtocol:
    """Encoders and decoders of every ssmp frame, at the IDs of `frames` and `node_ids`
    (node IDs: the classic set only), of the frame set `frame_set`.

    `torque`, `feedback` and `status` are the wheel frames' codecs (each with the
    `wheels` it carries): classic four, four and none; packed one, two and two; fd one,
    two and none."""

    def __init__(
        self,
        frames: Frames | None = None,
        node_ids: tuple[int, int, int, int] = (1, 2, 3, 4),
        dbc_file: str | Path | None = None,
        frame_set: str = "classic",
    ):
        frames = frames or Frames()
        if frame_set not in LAYOUTS:
            raise ConfigError(f"unknown frame set {frame_set!r}; choose from {', '.join(LAYOUTS)}")
        self.frame_set = frame_set
        self.layout = layout = LAYOUTS[frame_set]
        self.is_fd = layout.fd
        path = str(dbc_file or dbc_path(layout.dbc))
        required = (
            REQUIRED_MESSAGES
            if frame_set == "classic"
            else (*SHARED, *(n for n, _ in (*layout.torque, *layout.feedback, *layout.status)))
        )
        try:
            self.database = cantools.database.load_file(path, strict=True)
            for name in required:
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
        feedback_order = FEEDBACK_ROW
        self.status: list[_Codec] = []
        try:
            if frame_set != "classic":
                self._wheel_codecs(frames, node_ids)
            else:
                self._classic_codecs(
                    frames, node_ids, torque, feedback, torque_order, feedback_order
                )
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
            *self.torque, *self.feedback, *self.status, self.loc_pose, self.loc_velocity,
            self.sync, self.sim_step, self.heartbeat, self.estop,
        ]  # fmt: skip
        self._by_id = {c.frame_id: c for c in codecs}
        encoder = next(
            s for s in self.feedback[0].message.signals if s.name.startswith("EncoderCount")
        )
        self.encoder_modulo = 1 << encoder.length  # EncoderCount wraps modulo this
        if len(self._by_id) != len(codecs):
            raise ConfigError("frame IDs collide: check [frames] and drives.node_ids")
        beyond = [f"{c.message.name} 0x{c.frame_id:X}" for c in codecs if c.frame_id > 0x7FF]
        if beyond:
            raise ConfigError(f"frame IDs beyond 11 bits: {', '.join(beyond)}: check [frames]")

    def _classic_codecs(self, frames, node_ids, torque, feedback, torque_order, feedback_order):
        get = self.database.get_message_by_name
        self.torque = [
            _Codec(
                get(f"SSMP_TorqueCmd_W{i + 1}"), frames.torque_cmd_base + n, torque_order, torque(i)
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
        for i, c in enumerate((*self.torque, *self.feedback)):
            c.wheels = (i % 4,)

    def _wheel_codecs(self, frames: Frames, node_ids: tuple[int, int, int, int]) -> None:
        """The packed or fd set's multi-wheel frames (signals named ``_W1`` .. ``_W4``)."""
        layout = self.layout
        ids = frame_ids(messages_of(layout.name, self.database), frames, node_ids)
        get = self.database.get_message_by_name

        def cmd(*v) -> Frame:
            return TorqueCommands(
                tuple(TorqueCommand(w, v[w], bool(v[4 + w]), v[8]) for w in range(4))
            )

        order = (*(f"Torque_W{w}" for w in range(1, 5)), *(f"Enable_W{w}" for w in range(1, 5)))
        self.torque = [_Codec(get(n), ids[n], (*order, "Counter"), cmd) for n, _ in layout.torque]
        self.torque[0].wheels = (0, 1, 2, 3)
        fast = layout.status != ()  # packed: torque and fault code in the status frame
        fields = ("EncoderCount", "WheelSpeed", "DriveState") if fast else FEEDBACK_FIELDS
        self.feedback_fields = fields
        self._row_at = tuple(FEEDBACK_ROW.index(f) for f in fields)

        def drive_feedback(wheels: tuple[int, ...]) -> Callable[..., Frame]:
            k = len(fields)

            def build(*v) -> Frame:
                out = []
                for j, w in enumerate(wheels):
                    x = dict(zip(fields, v[k * j : k * (j + 1)], strict=True))
                    out.append(
                        WheelFeedback(
                            w,
                            x["EncoderCount"],
                            x["WheelSpeed"],
                            x.get("TorqueMeasured", math.nan),
                            x["DriveState"],
                            x.get("FaultCode", -1),
                            v[-1],
                        )
                    )
                return DriveFeedback(tuple(out))

            return build

        def drive_status(wheels: tuple[int, ...]) -> Callable[..., Frame]:
            return lambda *v: DriveStatus(wheels, v[0:-1:2], v[1:-1:2], v[-1])

        def wheel_order(names: tuple[str, ...], wheels: tuple[int, ...]) -> tuple[str, ...]:
            return (*(f"{f}_W{w + 1}" for w in wheels for f in names), "Counter")

        self.feedback = []
        for n, wheels in layout.feedback:
            c = _Codec(get(n), ids[n], wheel_order(fields, wheels), drive_feedback(wheels))
            c.wheels = wheels
            self.feedback.append(c)
        for n, wheels in layout.status:
            c = _Codec(get(n), ids[n], wheel_order(STATUS_FIELDS, wheels), drive_status(wheels))
            c.wheels = wheels
            self.status.append(c)

    @property
    def codecs(self) -> list[_Codec]:
        return list(self._by_id.values())

    def codec(self, frame_id: int) -> _Codec | None:
        return self._by_id.get(frame_id)

    # --- encoders -------------------------------------------------------------------------
    @staticmethod
    def _message(codec: _Codec, data: bytes) -> can.Message:
        return codec.message_of(data)

    def _classic_only(self, what: str) -> None:
        if self.frame_set != "classic":
            raise ValueError(
                f"{what}: a classic-set frame; the {self.frame_set} set has "
                "encode_torques and encode_feedbacks"
            )

    def torque_payload(self, wheel: int, torque_Nm: float, enable: bool, counter: int):
        """The payload of `encode_torque` (for a driver that reuses its messages)."""
        self._classic_only("encode_torque")
        return self.torque[wheel].encode_values(torque_Nm, int(enable), counter & 0xF)

    def encode_torque(self, wheel: int, torque_Nm: float, enable: bool, counter: int):
        return self._message(
            self.torque[wheel], self.torque_payload(wheel, torque_Nm, enable, counter)
        )

    def encode_feedback(self, fb: WheelFeedback) -> can.Message:
        self._classic_only("encode_feedback")
        codec = self.feedback[fb.wheel]
        return self._message(codec, codec.encode_values(*self._row(_feedback_row(fb))))

    def _row(self, row: FeedbackRow) -> FeedbackRow:
        """`row` as the codecs take it: the count wrapped, the counter in 4 bits."""
        enc, speed, torque, state, code, counter = row
        return (enc % self.encoder_modulo, speed, torque, state, code, counter & 0xF)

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

    def encode_torques(
        self, torques_Nm: Sequence[float], enables: Sequence[bool], counter: int
    ) -> list[can.Message]:
        """The torque command frames of one cycle: four (classic) or one (packed, fd)."""
        if self.frame_set == "classic":
            return [self.encode_torque(w, torques_Nm[w], enables[w], counter) for w in range(4)]
        c = self.torque[0]
        return [c.message_of(c.encode_values(*torques_Nm, *map(int, enables), counter & 0xF))]

    def encode_feedbacks(
        self, fbs: Sequence[WheelFeedback], status: bool = False, status_counter: int = 0
    ) -> list[can.Message]:
        """The feedback frames of the four wheels' `fbs` (in wheel order): classic four;
        fd one per drive; packed one per drive, after the drives' status frames when
        `status` (with `status_counter`). A multi-wheel frame's Counter is its first
        wheel's."""
        return self.encode_feedback_rows([_feedback_row(fb) for fb in fbs], status, status_counter)

    def encode_feedback_rows(
        self, rows: Sequence[FeedbackRow], status: bool = False, status_counter: int = 0
    ) -> list[can.Message]:
        """`encode_feedbacks` of the four wheels' `FeedbackRow`s: the same frames, with
        no `WheelFeedback` built (the SIL plant's hot path)."""
        if self.frame_set == "classic":
            return [
                c.message_of(c.encode_values(*self._row(row)))
                for c, row in zip(self.feedback, rows, strict=True)
            ]
        out = []
        if status:
            for c in self.status:
                values = [v for w in c.wheels for v in (rows[w][2], rows[w][4])]
                out.append(c.message_of(c.encode_values(*values, status_counter & 0xF)))
        at = self._row_at
        for c in self.feedback:
            values = []
            for w in c.wheels:
                row = self._row(rows[w])
                values += [row[i] for i in at]
            out.append(c.message_of(c.encode_values(*values, rows[c.wheels[0]][5] & 0xF)))
        return out

    # --- decoder --------------------------------------------------------------------------
    def decode(self, msg: can.Message) -> Frame | None:
        """The frame's meaning, or None for an ID that is not ours (or a remote/error frame).

        Raises `FrameError` for one of our IDs with a wrong DLC or checksum."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        codec = self._by_id.get(msg.arbitration_id)
        return None if codec is None else codec.decode(msg)


def protocol_for(cfg: Config) -> SsmpProtocol:
    """The protocol of a configuration: its [frames] IDs, node IDs and frame set."""
    return SsmpProtocol(cfg.frames, cfg.drives.node_ids, frame_set=cfg.drives.frame_set)
