"""Every fault kind of hil_sim.faults with --driver cia402 (issue 12, point 3).

One lockstep SIL run per kind (`ssmp_ctrl.reports.fault_matrix.run_row`, as `ssmp
faults` runs them), on the CiA 402 drives' own frames: a wheel's target is its TPDO1 +
TPDO2, ``silent`` drops everything its drive sends, ``range`` rewrites the velocity
actual 0x606C, ``drive-fault`` the statusword. Each run must have injected something
(the injector's hits) and end as CiA 402 makes it end.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from hil_sim.cia402_drive import fault_frame_ids
from hil_sim.faults import KINDS
from ssmp_ctrl.params import Config
from ssmp_ctrl.reports.fault_matrix import Row, run_row

CFG = dataclasses.replace(Config(), drives=dataclasses.replace(Config().drives, driver="cia402"))
AT = "@0.5"

# kind → (spec, final state, stop reason, wheel, what the message says)
CASES = {
    "drop": (f"drop:1,w3{AT}", "FAULT", "FEEDBACK_TIMEOUT", 3, "wheel 3 (node 3): last feedback"),
    "delay": (f"delay:50,w3{AT}", "FAULT", "FEEDBACK_TIMEOUT", 3, "last feedback"),
    "duplicate": (f"duplicate{AT}", "STOPPED", "NONE", None, "trajectory completed"),
    "reorder": (f"reorder{AT}", "STOPPED", "NONE", None, "trajectory completed"),
    # a PDO has no checksum: the flipped bit lands in the statusword (seeded RNG)
    "corrupt": (f"corrupt:1,w1{AT}", "FAULT", "DRIVE_FAULT", 1, "left OPERATION ENABLED"),
    "dlc": (f"dlc:7,w4{AT}", "FAULT", "BAD_FRAMES", 4, "bad feedback frames in a row"),
    "flood": (f"flood:20{AT}", "STOPPED", "NONE", None, "trajectory completed"),
    # TPDOs carry no counter: a drive repeating its last TPDOs is not detected (a gap)
    "freeze": (f"freeze:w4{AT}", "STOPPED", "NONE", None, "trajectory completed"),
    "range": (f"range:w1{AT}", "FAULT", "BAD_FRAMES", 1, "bad feedback frames in a row"),
    "drive-fault": (
        f"drive-fault:w3{AT}", "FAULT", "DRIVE_FAULT", 3,
        "wheel 3 (node 3): FAULT (statusword 0x0208)",
    ),
    "silent": (f"silent:w2{AT}", "FAULT", "FEEDBACK_TIMEOUT", 2, "wheel 2 (node 2): last feedback"),
    "loc-lost": (f"loc-lost{AT}", "FAULT", "LOCALIZATION_LOST", None, "localization lost"),
    "bus-error": (f"bus-error:1{AT}", "FAULT", "FEEDBACK_TIMEOUT", 1, "last feedback"),
    "estop": (f"estop{AT}", "ESTOP", "ESTOP", None, "E-stop frame received"),
    # the set-up ran on the wrapped bus (SDO, NMT start), the retry took the one failure
    "ctrl-send-error": (f"ctrl-send-error:1{AT}", "STOPPED", "NONE", None, "completed"),
    # one failed receive is a discarded frame, counted; RECV_FAILED takes max_bad_frames
    "ctrl-recv-error": (f"ctrl-recv-error{AT}+10", "FAULT", "RECV_FAILED", None, "receive"),
}  # fmt: skip


def test_every_kind_is_covered() -> None:
    assert set(CASES) == set(KINDS)


@pytest.mark.parametrize("kind", sorted(CASES))
def test_fault_kind_with_cia402(kind: str, tmp_path: Path) -> None:
    spec, state, reason, wheel, says = CASES[kind]
    row = Row(kind, (spec,), "", "", state, reason, wheel, None)
    run = run_row(row, tmp_path, CFG)
    assert sum(r.hits for r in run.records) > 0, f"{spec}: nothing injected"
    assert (run.state, run.reason) == (state, reason), run.message
    assert says in run.message
    if wheel is not None:
        assert run.wheel == wheel
    if kind == "flood":  # foreign IDs only: none of CANopen's on this bus
        assert run.summary["loop"]["frames_unknown"] > 1000
        assert run.summary["loop"]["frames_rejected"] == 0


def test_silent_takes_every_frame_of_the_node_and_flood_spares_canopen_ids() -> None:
    wheel, silent, used = fault_frame_ids(CFG)
    assert wheel[1] == {0x182, 0x282}
    assert silent[1] == {0x082, 0x182, 0x282, 0x382, 0x482, 0x582, 0x702}
    assert {0x000, 0x080, 0x77F, 0x302, 0x602, 0x702} <= used


def test_the_per_driver_table_flags_nothing_injected_and_other_ends() -> None:
    from hil_sim.faults import FaultRecord, parse_fault
    from ssmp_ctrl.reports.fault_matrix import FaultRun, LogFacts, render_per_driver

    row = Row("silent", ("silent:w2@0.5",), "", "", "FAULT", "FEEDBACK_TIMEOUT", 2, 10)

    def run(state: str, reason: str, wheel: int | None, hits: int) -> FaultRun:
        record = FaultRecord(parse_fault(row.specs[0]))
        record.hits = hits
        return FaultRun(
            row, state, reason, "", wheel, 0, {}, [record], LogFacts(), None, 0.0, Path(),
            latency_cycles=9 if hits else None,
        )  # fmt: skip

    text = render_per_driver(
        {
            "generic": [run("FAULT", "FEEDBACK_TIMEOUT", 2, 13)],
            "cia402": [run("FAULT", "DRIVE_FAULT", 2, 13)],
            "odrive": [run("STOPPED", "NONE", None, 0)],
        }
    )
    assert (
        "| 0 | silent | FAULT / FEEDBACK_TIMEOUT / 2, 9 cycles | FAULT / DRIVE_FAULT / 2, 9 "
        "cycles (generic: other) | STOPPED / NONE / —; **nothing injected** |"
    ) in text
