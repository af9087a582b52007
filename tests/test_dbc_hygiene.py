"""Every dbc/*.dbc file as other CAN tools read it (issue 12 point 4): ASCII only, cycle
times as GenMsgCycleTime attributes, and nothing lost through canmatrix's json export
(--jsonExportAll) and back to DBC."""

from __future__ import annotations

import io
from pathlib import Path

import canmatrix.formats
import cantools
import pytest

from dbc import dbc_path
from ssmp_ctrl.runtime.loop import HEARTBEAT_HZ

DBC_FILES = sorted(Path(dbc_path()).parent.glob("*.dbc"))


def test_there_are_dbc_files() -> None:
    assert {p.name for p in DBC_FILES} >= {
        "ssmp.dbc", "ssmp-packed.dbc", "ssmp-fd.dbc", "odrive-cansimple.dbc",
    }  # fmt: skip


@pytest.mark.parametrize("path", DBC_FILES, ids=lambda p: p.name)
def test_dbc_is_ascii(path: Path) -> None:
    """cantools and most DBC tools read cp1252/latin-1 by default: no UTF-8 (no "N·m")."""
    data = path.read_bytes()
    bad = [i for i, b in enumerate(data) if b > 0x7E or (b < 0x20 and b not in b"\t\n\r")]
    assert not bad, f"{path.name}: non-ASCII byte at offsets {bad[:5]}"


def test_cycle_times_are_attributes() -> None:
    db = cantools.database.load_file(str(dbc_path()), strict=True)
    cycle = {m.name: m.cycle_time for m in db.messages}
    assert cycle["SSMP_CtrlHeartbeat"] == round(1000 / HEARTBEAT_HZ)  # the loop's rate
    for name in ("SSMP_Sync", "SSMP_TorqueCmd_W1", "SSMP_Feedback_W4", "SSMP_LocPose"):
        assert cycle[name] == 2, name  # once per control cycle at the default 500 Hz
    assert cycle["SSMP_EStop"] is None  # event-driven
    for name in ("ssmp-packed.dbc", "ssmp-fd.dbc"):  # designed for 1 kHz
        db = cantools.database.load_file(str(dbc_path(name)), strict=True)
        cycle = {m.name: m.cycle_time for m in db.messages}
        assert cycle["SSMP_CtrlHeartbeat"] == round(1000 / HEARTBEAT_HZ)
        assert cycle["SSMP_EStop"] is None
        fast = [n for n in cycle if "Feedback" in n or "TorqueCmd" in n or n.startswith("SSMP_Loc")]
        assert len(fast) == 5 and all(cycle[n] == 1 for n in fast), name
        status = [n for n in cycle if "Status" in n]
        assert (
            all(cycle[n] == 10 for n in status) and len(status) == (name == "ssmp-packed.dbc") * 2
        )
    od = cantools.database.load_file(str(dbc_path("odrive-cansimple.dbc")), strict=True)
    assert od.get_message_by_name("Axis2_Heartbeat").cycle_time == 100  # ODrive's defaults
    assert od.get_message_by_name("Axis2_Get_Encoder_Estimates").cycle_time == 10


def _summary(db: cantools.database.Database) -> dict:
    def signal(s) -> tuple:
        choices = None if not s.choices else {int(k): str(v) for k, v in s.choices.items()}
        return (
            s.start, s.length, s.byte_order, s.is_signed, s.is_float, float(s.scale),
            float(s.offset), s.minimum, s.maximum, s.unit or "", sorted(s.receivers),
            choices, s.comment or None, s.is_multiplexer,
        )  # fmt: skip

    return {
        m.frame_id: (
            m.name,
            m.length,
            m.is_fd,
            sorted(m.senders),
            m.cycle_time,
            m.comment or None,
            {s.name: signal(s) for s in m.signals},
        )
        for m in db.messages
    }


@pytest.mark.parametrize("path", DBC_FILES, ids=lambda p: p.name)
def test_canmatrix_json_all_round_trip_keeps_everything(path: Path) -> None:
    """DBC -> canmatrix -> json (export all) -> canmatrix -> DBC: the same database."""
    matrix = canmatrix.formats.loadp(str(path))[""]
    js = io.BytesIO()
    canmatrix.formats.dump(matrix, js, "json", jsonExportAll=True)
    back = canmatrix.formats.load(io.BytesIO(js.getvalue()), "json")[""]
    out = io.BytesIO()
    canmatrix.formats.dump(back, out, "dbc")
    again = cantools.database.load_string(out.getvalue().decode("cp1252"), strict=True)
    original = cantools.database.load_file(str(path), strict=True)
    a, b = _summary(original), _summary(again)
    assert a.keys() == b.keys()
    for frame_id in a:
        assert a[frame_id] == b[frame_id], hex(frame_id)
    tables = original.dbc.value_tables or {}
    assert {k: dict(v) for k, v in tables.items()} == {
        k: dict(v) for k, v in (again.dbc.value_tables or {}).items()
    }
