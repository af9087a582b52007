"""CAN bus load of the ssmp frame sets: classic CAN and CAN FD, 11-bit IDs, worst-case bit stuffing.

Frame length in bits, including the 3-bit interframe space, for a data frame with an
11-bit identifier and DLC s bytes (Davis, Burns, Bril, Lukkien, "Controller Area
Network (CAN) schedulability analysis: refuted, revisited and revised", Real-Time
Systems 35(3), 2007, section 3, with g = 34 for 11-bit identifiers)::

    g + 8 s + 13 + floor((g + 8 s - 1) / 4)  =  47 + 8 s + floor((33 + 8 s) / 4)

The g + 8 s = 34 + 8 s bits from the start of frame to the end of the CRC are subject
to stuffing (at worst one stuff bit per 4 bits after the first); the 13 bits of CRC
delimiter, ACK slot and delimiter, end of frame and interframe space are not. Without
stuffing a frame is 47 + 8 s bits (44 + 8 s without the interframe space).

Per control cycle the controller sends the four SSMP_TorqueCmd and one SSMP_Sync and
receives the four SSMP_Feedback and SSMP_LocPose + SSMP_LocVelocity (when the drives
and the pose source answer once per cycle); SSMP_CtrlHeartbeat goes at 10 Hz.
SSMP_EStop is an event frame and SSMP_SimStep (lockstep SIL only, never on a robot)
answers a SYNC only in lockstep; neither is counted. Pure functions: `protocol` is anything
with the attributes of `ssmp_ctrl.protocol.frames.SsmpProtocol` whose codecs have a `length`.

CAN FD (ISO 11898-1:2015, base format, `fd_frame_bits`): the arbitration phase at the
nominal bit rate is SOF, 11-bit ID, RRS, IDE, FDF, res and BRS (17 bits, dynamically
stuffed) and, after the data phase, CRC delimiter, ACK slot and delimiter, EOF and
interframe space (13 bits, counted at the nominal rate though the switch back happens
within the CRC delimiter: the worst case); the data phase at the data bit rate (with
BRS) is ESI, DLC and the payload (dynamically stuffed), the stuff count (4 bits) and the
CRC (17 bits up to 16 bytes, 21 beyond) with their fixed stuff bits (one before the
stuff count and one after every 4 bits: 6 or 7). Worst-case dynamic stuffing is one
stuff bit per 4 bits after the first over the 22 + 8 s bits from SOF to the end of the
data, as for classic frames; 4 of them fall in the arbitration phase.

`bus_load` is the fraction of time the bus is busy for any frame set (classic, packed,
FD): each frame's time on the wire times its rate, with the status frames of the packed
set (`protocol.status`, if any) at one per `STATUS_EVERY` feedback frames.
"""

from __future__ import annotations

from typing import Any

from ssmp_ctrl.protocol.framesets import STATUS_EVERY

IFS_BITS = 3  # interframe space
STUFFED_BITS_11 = 34  # SOF .. CRC of an 11-bit-ID frame without data: g of Davis et al.
UNSTUFFED_BITS = 13  # CRC delimiter, ACK slot, ACK delimiter, EOF (7), IFS (3)
HEARTBEAT_HZ = 10.0  # ssmp_ctrl.runtime.loop.HEARTBEAT_HZ
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)  # payloads a DLC codes
FD_ARBITRATION_BITS = 17  # SOF, 11-bit ID, RRS, IDE, FDF, res, BRS
FD_CONTROL_BITS = 5  # ESI, DLC: the data phase's first bits
FD_STUFF_COUNT_BITS = 4  # 3-bit Gray-coded stuff count + parity


def frame_bits(dlc: int, stuffing: bool = True) -> int:
    """Bits on the wire of one classic CAN data frame, 11-bit ID, incl. interframe space.

    stuffing=True: the worst case (Davis et al. 2007); False: no stuff bits at all."""
    if not 0 <= dlc <= 8 or dlc != int(dlc):
        raise ValueError(f"classic CAN DLC must be an integer 0..8, got {dlc!r}")
    g = STUFFED_BITS_11 + 8 * dlc
    stuff = (g - 1) // 4 if stuffing else 0
    return g + UNSTUFFED_BITS + stuff


def fd_frame_bits(length: int, stuffing: bool = True) -> tuple[int, int]:
    """(arbitration-phase bits, data-phase bits) of one CAN FD data frame, 11-bit ID,
    incl. interframe space: the first go at the nominal bit rate, the second at the data
    bit rate with BRS (at the nominal rate without).

    stuffing=True: worst-case dynamic stuffing; False: none (the fixed stuff bits of the
    CRC field are always there)."""
    if length not in FD_LENGTHS or length != int(length):
        raise ValueError(f"CAN FD payload must be one of {FD_LENGTHS} bytes, got {length!r}")
    crc = 17 if length <= 16 else 21
    fixed = 1 + (FD_STUFF_COUNT_BITS + crc - 1) // 4
    stuffed = FD_ARBITRATION_BITS + FD_CONTROL_BITS + 8 * length
    dynamic = (stuffed - 1) // 4 if stuffing else 0
    in_arbitration = (FD_ARBITRATION_BITS - 1) // 4 if stuffing else 0
    nominal = FD_ARBITRATION_BITS + in_arbitration + UNSTUFFED_BITS
    data = (
        FD_CONTROL_BITS + 8 * length + dynamic - in_arbitration + FD_STUFF_COUNT_BITS + crc + fixed
    )
    return nominal, data


def frame_time_s(
    length: int,
    bitrate: float,
    fd: bool = False,
    data_bitrate: float | None = None,
    stuffing: bool = True,
) -> float:
    """Seconds on the wire of one data frame (11-bit ID, incl. interframe space): classic
    at `bitrate`, or CAN FD with its data phase at `data_bitrate` (BRS; None = no BRS)."""
    if bitrate <= 0 or (data_bitrate is not None and data_bitrate <= 0):
        raise ValueError(f"bit rate must be positive, got {bitrate!r} / {data_bitrate!r}")
    if not fd:
        return frame_bits(length, stuffing) / bitrate
    nominal, data = fd_frame_bits(length, stuffing)
    return nominal / bitrate + data / (data_bitrate or bitrate)


def is_fd(frame: Any) -> bool:
    """A codec's or cantools message's FD flag (a codec carries its message)."""
    flag = getattr(frame, "is_fd", None)
    if flag is None:
        flag = getattr(getattr(frame, "message", None), "is_fd", False)
    return bool(flag)


def schedule(
    protocol: Any,
    control_hz: float,
    feedback_hz: float | None = None,
    localization_hz: float | None = None,
    heartbeat_hz: float = HEARTBEAT_HZ,
) -> list[tuple[Any, float]]:
    """(frame, frames per second) of every periodic frame of the set: torque commands and
    SYNC at the control rate, feedback (status every `STATUS_EVERY`-th), localization,
    heartbeat. SSMP_EStop (an event) and SSMP_SimStep (lockstep SIL only) are left out."""
    fb_hz = control_hz if feedback_hz is None else feedback_hz
    loc_hz = control_hz if localization_hz is None else localization_hz
    return [
        *((c, control_hz) for c in (*protocol.torque, protocol.sync)),
        *((c, fb_hz) for c in protocol.feedback),
        *((c, fb_hz / STATUS_EVERY) for c in getattr(protocol, "status", ())),
        (protocol.loc_pose, loc_hz),
        (protocol.loc_velocity, loc_hz),
        (protocol.heartbeat, heartbeat_hz),
    ]


def bus_load(
    protocol: Any,
    control_hz: float,
    bitrate: float,
    data_bitrate: float | None = None,
    feedback_hz: float | None = None,
    localization_hz: float | None = None,
    heartbeat_hz: float = HEARTBEAT_HZ,
    stuffing: bool = True,
) -> float:
    """Fraction of time the bus is busy with the frame set (1.0 = full): every frame of
    `schedule` for its time on the wire; FD frames with their data phase at
    `data_bitrate` (BRS; None = no BRS)."""
    return sum(
        hz * frame_time_s(c.length, bitrate, is_fd(c), data_bitrate, stuffing)
        for c, hz in schedule(protocol, control_hz, feedback_hz, localization_hz, heartbeat_hz)
    )


def _bits(codecs: list[Any], stuffing: bool) -> int:
    return sum(frame_bits(c.length, stuffing) for c in codecs)


def controller_cycle_bits(protocol: Any, stuffing: bool = True) -> int:
    """What the controller sends per cycle: four torque commands and one SYNC."""
    return _bits([*protocol.torque, protocol.sync], stuffing)


def answer_bits(protocol: Any, stuffing: bool = True) -> tuple[int, int]:
    """(four SSMP_Feedback, SSMP_LocPose + SSMP_LocVelocity): one answer of the drives
    and one localization sample."""
    return (
        _bits(list(protocol.feedback), stuffing),
        _bits([protocol.loc_pose, protocol.loc_velocity], stuffing),
    )


def cycle_bits(protocol: Any, stuffing: bool = True) -> int:
    """Bits of one control cycle when drives and pose source answer every cycle:
    4 torque + SYNC sent, 4 feedback + LocPose + LocVelocity received (no heartbeat)."""
    fb, loc = answer_bits(protocol, stuffing)
    return controller_cycle_bits(protocol, stuffing) + fb + loc


def bits_per_second(
    protocol: Any,
    control_hz: float,
    feedback_hz: float | None = None,
    localization_hz: float | None = None,
    heartbeat_hz: float = HEARTBEAT_HZ,
    stuffing: bool = True,
) -> float:
    """Bus bits per second of the frame set; feedback and localization default to the
    control rate (one answer per cycle)."""
    fb_hz = control_hz if feedback_hz is None else feedback_hz
    loc_hz = control_hz if localization_hz is None else localization_hz
    fb, loc = answer_bits(protocol, stuffing)
    return (
        controller_cycle_bits(protocol, stuffing) * control_hz
        + fb * fb_hz
        + loc * loc_hz
        + frame_bits(protocol.heartbeat.length, stuffing) * heartbeat_hz
    )


def load(bits_per_s: float, bitrate: float) -> float:
    """Bus utilisation as a fraction (1.0 = the bus is full; above 1 the set cannot fit)."""
    if bitrate <= 0:
        raise ValueError(f"bit rate must be positive, got {bitrate!r}")
    return bits_per_s / bitrate
