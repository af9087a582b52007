"""The frame sets of dbc/: the packed classic-CAN set and the CAN FD set beside the
classic one — every message in a role, the shared frames as in ssmp.dbc, the safety
fields, the bit budgets, and the bus loads they were designed for."""

from __future__ import annotations

import cantools
import pytest

from dbc import dbc_path
from ssmp_ctrl.protocol import busload
from ssmp_ctrl.protocol.framesets import LAYOUTS, SHARED, SIDES, load_messages

SETS = tuple(LAYOUTS)
NEW_SETS = ("packed", "fd")
CLASSIC = cantools.database.load_file(str(dbc_path()), strict=True)


def _layout(m: cantools.database.Message) -> tuple:
    return (
        m.frame_id,
        m.length,
        [(s.name, s.start, s.length, s.is_signed, s.scale, s.offset, s.minimum, s.maximum)
         for s in m.signals],
    )  # fmt: skip


@pytest.mark.parametrize("name", SETS)
def test_every_message_has_one_role(name: str) -> None:
    m = load_messages(name)
    roles = [*m.torque, *m.feedback, *m.status, m.sync, m.sim_step, m.loc_pose,
             m.loc_velocity, m.heartbeat, m.estop]  # fmt: skip
    assert sorted(x.name for x in roles) == sorted(x.name for x in m.database.messages)
    wheels = [w for _, ws in LAYOUTS[name].torque for w in ws]
    assert sorted(wheels) == [0, 1, 2, 3]
    assert sorted(w for _, ws in LAYOUTS[name].feedback for w in ws) == [0, 1, 2, 3]


@pytest.mark.parametrize("name", NEW_SETS)
def test_shared_frames_are_those_of_ssmp_dbc(name: str) -> None:
    db = load_messages(name).database
    for n in SHARED:
        assert _layout(db.get_message_by_name(n)) == _layout(CLASSIC.get_message_by_name(n)), n


@pytest.mark.parametrize("name", NEW_SETS)
def test_wheel_signals_carry_their_wheel(name: str) -> None:
    """Signals of a multi-wheel frame are named _W1.._W4 after the wheels the layout
    gives the frame; the per-frame safety fields are not."""
    layout = LAYOUTS[name]
    db = load_messages(name).database
    for msg_name, wheels in (*layout.torque, *layout.feedback, *layout.status):
        m = db.get_message_by_name(msg_name)
        named = {s.name.rsplit("_W", 1)[1] for s in m.signals if "_W" in s.name}
        assert named == {str(w + 1) for w in wheels}, msg_name
        assert {"Counter", "Checksum"} <= {s.name for s in m.signals}, msg_name
        receivers = {r for s in m.signals for r in s.receivers}
        if m.senders == ["CTRL"]:
            assert receivers == {"DRVL", "DRVR"}
        else:
            assert receivers == {"CTRL"} and m.senders == [("DRVL", "DRVR")[wheels[0] >= 2]]


@pytest.mark.parametrize("name", SETS)
def test_safety_fields(name: str) -> None:
    """Every wheel frame: an 8-bit checksum in its last byte and a 4-bit counter; every
    command an enable per wheel; every wheel a state and a fault code somewhere."""
    m = load_messages(name)
    for msg in (*m.torque, *m.feedback, *m.status):
        cs = msg.get_signal_by_name("Checksum")
        assert (cs.start, cs.length) == (8 * msg.length - 8, 8), msg.name
        assert msg.get_signal_by_name("Counter").length == 4
    sigs = {s.name for msg in (*m.feedback, *m.status) for s in msg.signals}
    cmd = {s.name for msg in m.torque for s in msg.signals}
    for w in range(1, 5):
        suffix = "" if name == "classic" else f"_W{w}"
        assert f"Enable{suffix}" in cmd and f"Torque{suffix}" in cmd
        for field in ("EncoderCount", "WheelSpeed", "TorqueMeasured", "DriveState", "FaultCode"):
            assert f"{field}{suffix}" in sigs, (field, w)


@pytest.mark.parametrize("name", NEW_SETS)
def test_comments_value_tables_and_nodes(name: str) -> None:
    m = load_messages(name)
    db = m.database
    assert {n.name for n in db.nodes} == {"CTRL", "DRVL", "DRVR", "LOC", "ESTOP", "SIM"}
    assert all(n.comment for n in db.nodes)
    for msg in db.messages:
        assert msg.comment, msg.name
        for s in msg.signals:
            assert s.comment, (msg.name, s.name)
            assert s.minimum is not None and s.maximum is not None
            assert s.byte_order == "little_endian" and not msg.is_extended_frame
            if s.name.startswith(("DriveState", "FaultCode", "Enable")):
                assert s.choices, (msg.name, s.name)
    top = dbc_path(LAYOUTS[name].dbc).read_text(encoding="ascii")
    assert "Checksum (8 bit) = 0xFF XOR ((sum of the other payload bytes" in top


def test_packed_is_classic_can_and_fd_is_fd() -> None:
    packed, fd = load_messages("packed"), load_messages("fd")
    assert all(not x.is_fd and x.length <= 8 for x in packed.database.messages)
    assert all(x.is_fd and x.length in busload.FD_LENGTHS for x in fd.database.messages)
    assert [x.length for x in packed.torque] == [8]
    assert [x.length for x in fd.torque] == [12] and [x.length for x in fd.feedback] == [16, 16]


def test_ids_do_not_collide_and_sides_are_left_then_right() -> None:
    for name in SETS:
        ids = [x.frame_id for x in load_messages(name).database.messages]
        assert len(ids) == len(set(ids)) and max(ids) <= 0x7FF
    assert SIDES == ((0, 1), (2, 3))
    for name in NEW_SETS:
        m = load_messages(name)
        assert [x.frame_id for x in m.torque] == [0x100]
        assert [x.frame_id for x in m.feedback] == [0x181, 0x182]
        assert [x.frame_id for x in m.status] == ([0x1C1, 0x1C2] if name == "packed" else [])


# --- bus load: what each set was designed for ------------------------------------------------
def test_fd_frame_bits_by_hand() -> None:
    # arbitration: 17 bits + 4 stuff (worst) + 13 (CRC delimiter .. IFS) = 34 at the nominal rate
    # data, 8 bytes: ESI + DLC 5, 64, stuff floor(85 / 4) - 4 = 17, stuff count 4, CRC 17, 6 fixed
    assert busload.fd_frame_bits(8) == (34, 5 + 64 + 17 + 4 + 17 + 6)
    assert busload.fd_frame_bits(8, stuffing=False) == (30, 5 + 64 + 4 + 17 + 6)
    # 16 bytes still CRC-17; 20 bytes CRC-21 with 7 fixed stuff bits
    assert busload.fd_frame_bits(16) == (34, 5 + 128 + (149 // 4 - 4) + 4 + 17 + 6)
    assert busload.fd_frame_bits(20) == (34, 5 + 160 + (181 // 4 - 4) + 4 + 21 + 7)
    assert busload.fd_frame_bits(0) == (34, 5 + 0 + (21 // 4 - 4) + 4 + 17 + 6)
    # 8 bytes at 1 / 5 Mbit/s: 34 us + 22.6 us, vs 135 us classic
    assert busload.frame_time_s(8, 1e6, True, 5e6) == pytest.approx(56.6e-6)
    assert busload.frame_time_s(8, 1e6, True) == pytest.approx(147e-6)  # no BRS
    assert busload.frame_time_s(8, 1e6) == pytest.approx(135e-6)


@pytest.mark.parametrize("length", [9, 10, 11, 13, 63, 65, -1])
def test_fd_frame_bits_rejects_a_length_no_dlc_codes(length: int) -> None:
    with pytest.raises(ValueError, match="CAN FD payload"):
        busload.fd_frame_bits(length)


def test_bus_load_of_the_classic_set_is_the_bit_count() -> None:
    m = load_messages("classic")
    for hz, fb in ((500.0, None), (1000.0, None), (1000.0, 500.0)):
        bps = busload.bits_per_second(m, hz, fb, fb)
        assert busload.bus_load(m, hz, 1e6, None, fb, fb) == pytest.approx(bps / 1e6)
    assert busload.bus_load(m, 1000.0, 1e6) == pytest.approx(1.26575)  # issue 14's 126.6 %


def test_packed_set_fits_1khz_on_1mbit() -> None:
    """Issue 14's target: ≤ 80 % at 1 kHz on 1 Mbit/s, worst-case stuffing, with drives
    and pose source answering every cycle. Per cycle: command 135 bits, SYNC 75, two
    feedback 270, localization 270; status 2 x 125 bits every 10th cycle; heartbeat."""
    m = load_messages("packed")
    per_cycle = 135 + 75 + 2 * 135 + 2 * 135 + 2 * 125 / 10
    expected = (per_cycle * 1000 + 75 * 10) / 1e6
    assert busload.bus_load(m, 1000.0, 1e6) == pytest.approx(expected) == pytest.approx(0.77575)
    assert busload.bus_load(m, 1000.0, 1e6) <= 0.80


def test_fd_set_fits_1khz_on_1_5_mbit() -> None:
    """Issue 14's target: ≤ 40 % at 1 kHz, 1 Mbit/s arbitration and 5 Mbit/s data."""
    m = load_messages("fd")
    t = {n: busload.frame_time_s(n, 1e6, True, 5e6) for n in (2, 8, 12, 16)}
    expected = 1000 * (t[12] + t[2] + 2 * t[16] + 2 * t[8]) + 10 * t[2]
    load = busload.bus_load(m, 1000.0, 1e6, 5e6)
    assert load == pytest.approx(expected) and load <= 0.40
    # without BRS the set would not fit at all; four per-wheel frames would miss the target
    assert busload.bus_load(m, 1000.0, 1e6) > 1.0
    per_wheel = load + 1000 * (4 * t[8] - 2 * t[16])
    assert per_wheel > 0.40


def test_configured_bases_move_the_wheel_frames() -> None:
    from ssmp_ctrl.params import Frames
    from ssmp_ctrl.protocol.framesets import frame_ids

    f = Frames(torque_cmd_base=0x140, feedback_base=0x1A0, sync=0x020)
    for name in NEW_SETS:
        m = load_messages(name)
        ids = frame_ids(m, f, (9, 8, 7, 6))  # node IDs do not apply to these sets
        assert ids[m.torque[0].name] == 0x140
        assert [ids[x.name] for x in m.feedback] == [0x1A1, 0x1A2]
        assert [ids[x.name] for x in m.status] == ([0x1E1, 0x1E2] if name == "packed" else [])
        assert ids["SSMP_Sync"] == 0x020 and ids["SSMP_LocPose"] == 0x200
    classic = frame_ids(load_messages("classic"), f, (9, 8, 7, 6))
    assert classic["SSMP_TorqueCmd_W1"] == 0x149 and classic["SSMP_Feedback_W4"] == 0x1A6
