"""The controller dies mid-run; the drives stop on their own (issue 11, point 2).

Real time over `udp_multicast` on a port of the test's own: `ssmp plant` (the drives) in
one process, `ssmp run` (the controller) in another; the controller is SIGKILLed (no exit
path runs) or SIGSTOPped (frozen, socket still open) once the drives have been ENABLED
under torque for 0.5 s. A third node, a plain python-can listener decoding the drives'
own frames with the DBC (`ssmp_ctrl.reports.controller_death`), must see every drive at
zero torque and disabled within 100 ms, while the plant process is still alive and
still sending (so its exit cannot be what stopped the drives).

The bound is a behaviour bound over each driver's own reaction: generic, the drives'
50 ms command timeout (`sil.command_timeout_s`, chosen for this shared machine), then the
current's decay (1 ms lag) and the next feedback frame; CiA 402, the heartbeat consumer
0x1016 and RPDO event timer 0x1401:5 (50 ms each, drives.cia402 defaults) → FAULT
REACTION ACTIVE → FAULT, which the listener reads by SDO (no SYNC, no TPDO once the
controller is gone); ODrive, the axis watchdog at 50 ms with Heartbeat and Get_Torques
every 10 ms (`controller_death.CONFIGS`).
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
from can_helpers import free_udp_port

from ssmp_ctrl.reports.controller_death import measure_stop

pytestmark = pytest.mark.slow  # the controller killed, observed from a third node

BOUND_S = 0.1


@pytest.mark.parametrize("kill", [signal.SIGKILL, signal.SIGSTOP], ids=["sigkill", "sigstop"])
@pytest.mark.parametrize("driver", ["generic", "cia402", "odrive"])
def test_drives_stop_on_their_own_when_the_controller_dies(
    driver: str, kill: signal.Signals
) -> None:
    # with the driver's CONFIGS entry; watched 1 s after the kill, so that a listener
    # starved for a few hundred ms on a loaded machine still sees the plant sending on
    m = measure_stop(driver, kill, free_udp_port(), observe_s=1.0)
    assert m.torque_before_Nm > 1.0, "the drives were not applying torque before the kill"
    assert m.latency_s is not None, f"a drive never stopped: {m}"
    assert m.latency_s <= BOUND_S, f"stop latency {m.latency_s * 1e3:.1f} ms: {m}"
    assert m.plant_alive, "the plant exited: its exit could have hidden the drives' reaction"
    assert m.span_after_stop_s >= 0.3 and m.frames_after_stop >= 100, m  # still sending


def test_without_the_timeout_the_drives_keep_their_torque(tmp_path: Path) -> None:
    """The same run with the generic drives' timeout off: the listener sees them ENABLED
    under torque to the end (what the issue found), so the test above can fail."""
    config = tmp_path / "no-timeout.toml"
    config.write_text("[sil]\ncommand_timeout_s = 0.0\n")
    m = measure_stop("generic", signal.SIGKILL, free_udp_port(), config=config)
    assert m.torque_before_Nm > 1.0
    assert m.latency_s is None, m
