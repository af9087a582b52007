"""The frame sets of the generic protocol: which DBC, and which message plays which role.

* ``classic`` (dbc/ssmp.dbc): one torque frame and one feedback frame per wheel, at the
  wheels' node IDs; classic CAN, up to 8 bytes.
* ``packed`` (dbc/ssmp-packed.dbc): classic CAN for 1 kHz on 1 Mbit/s. One 8-byte
  command frame carries the four torques; two dual-axis drives (left: wheels 1, 2;
  right: wheels 3, 4) each send one 8-byte fast feedback frame per cycle and a status
  frame (measured torque, fault codes) every `STATUS_EVERY`-th cycle and at once when a
  fault code changes.
* ``fd`` (dbc/ssmp-fd.dbc): CAN FD with bit-rate switch. One 12-byte command frame,
  one 16-byte feedback frame per dual-axis drive with every field of the classic
  feedback; the shared frames are sent as FD frames too.

The shared frames (SSMP_EStop, SSMP_Sync, SSMP_SimStep, SSMP_LocPose, SSMP_LocVelocity,
SSMP_CtrlHeartbeat) have the same IDs and layouts in every set. Wheel numbers are 0..3
here (1..4 in the DBC names).
"""

from __future__ import annotations

from dataclasses import dataclass

import cantools

from dbc import dbc_path
from ssmp_ctrl.params import Frames

SHARED = (
    "SSMP_EStop", "SSMP_Sync", "SSMP_SimStep",
    "SSMP_LocPose", "SSMP_LocVelocity", "SSMP_CtrlHeartbeat",
)  # fmt: skip
# Frames field of each shared frame's ID
SHARED_FIELDS = {
    "SSMP_EStop": "estop", "SSMP_Sync": "sync", "SSMP_SimStep": "sim_step",
    "SSMP_LocPose": "loc_pose", "SSMP_LocVelocity": "loc_velocity",
    "SSMP_CtrlHeartbeat": "heartbeat",
}  # fmt: skip
DBC_TORQUE_BASE, DBC_FEEDBACK_BASE = 0x100, 0x180  # the [frames] defaults the DBCs use
STATUS_EVERY = 10  # packed: a drive's status frame goes with every 10th feedback frame
SIDES = ((0, 1), (2, 3))  # the wheels of the left and of the right dual-axis drive


@dataclass(frozen=True)
class Layout:
    """One frame set: its DBC and its wheel messages by role, each with its wheels."""

    name: str
    dbc: str
    torque: tuple[tuple[str, tuple[int, ...]], ...]
    feedback: tuple[tuple[str, tuple[int, ...]], ...]
    status: tuple[tuple[str, tuple[int, ...]], ...] = ()
    fd: bool = False  # every frame a CAN FD frame with bit-rate switch


LAYOUTS = {
    "classic": Layout(
        "classic",
        "ssmp.dbc",
        tuple((f"SSMP_TorqueCmd_W{w + 1}", (w,)) for w in range(4)),
        tuple((f"SSMP_Feedback_W{w + 1}", (w,)) for w in range(4)),
    ),
    "packed": Layout(
        "packed",
        "ssmp-packed.dbc",
        (("SSMP_PackedTorqueCmd", (0, 1, 2, 3)),),
        (("SSMP_PackedFeedback_L", SIDES[0]), ("SSMP_PackedFeedback_R", SIDES[1])),
        (("SSMP_PackedStatus_L", SIDES[0]), ("SSMP_PackedStatus_R", SIDES[1])),
    ),
    "fd": Layout(
        "fd",
        "ssmp-fd.dbc",
        (("SSMP_FdTorqueCmd", (0, 1, 2, 3)),),
        (("SSMP_FdFeedback_L", SIDES[0]), ("SSMP_FdFeedback_R", SIDES[1])),
        fd=True,
    ),
}


@dataclass(frozen=True)
class FrameSetMessages:
    """The cantools messages of one frame set by role (the shape `busload` reads)."""

    layout: Layout
    database: cantools.database.Database
    torque: list[cantools.database.Message]
    feedback: list[cantools.database.Message]
    status: list[cantools.database.Message]
    sync: cantools.database.Message
    sim_step: cantools.database.Message
    loc_pose: cantools.database.Message
    loc_velocity: cantools.database.Message
    heartbeat: cantools.database.Message
    estop: cantools.database.Message


def load_messages(name: str) -> FrameSetMessages:
    """The frame set `name` read from its DBC (strict), at the DBC's own IDs."""
    db = cantools.database.load_file(str(dbc_path(LAYOUTS[name].dbc)), strict=True)
    return messages_of(name, db)


def messages_of(name: str, db: cantools.database.Database) -> FrameSetMessages:
    """The messages of frame set `name` in the loaded `db`, by role."""
    layout = LAYOUTS[name]
    get = db.get_message_by_name
    return FrameSetMessages(
        layout,
        db,
        [get(n) for n, _ in layout.torque],
        [get(n) for n, _ in layout.feedback],
        [get(n) for n, _ in layout.status],
        get("SSMP_Sync"),
        get("SSMP_SimStep"),
        get("SSMP_LocPose"),
        get("SSMP_LocVelocity"),
        get("SSMP_CtrlHeartbeat"),
        get("SSMP_EStop"),
    )


def frame_ids(
    messages: FrameSetMessages,
    frames: Frames | None = None,
    node_ids: tuple[int, int, int, int] = (1, 2, 3, 4),
) -> dict[str, int]:
    """Message name → its CAN ID under the configured [frames] (and, for the classic
    set, node IDs): classic wheel frames at a base + the wheel's node ID; the packed and
    fd wheel frames at a base + their DBC offset from it; shared frames at their field."""
    frames = frames or Frames()
    layout, out = messages.layout, {}
    for name, field in SHARED_FIELDS.items():
        out[name] = getattr(frames, field)
    groups = (
        (layout.torque, messages.torque, frames.torque_cmd_base, DBC_TORQUE_BASE),
        (
            (*layout.feedback, *layout.status),
            (*messages.feedback, *messages.status),
            frames.feedback_base,
            DBC_FEEDBACK_BASE,
        ),
    )
    for roles, msgs, base, dbc_base in groups:
        for (name, wheels), msg in zip(roles, msgs, strict=True):
            if layout.name == "classic":
                out[name] = base + node_ids[wheels[0]]
            else:
                out[name] = base + msg.frame_id - dbc_base
    return out
