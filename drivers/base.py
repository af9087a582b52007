"""The `MotorDriver` interface: four wheel drives behind one small API.

Like python-can's `BusABC`, a small abstract core with thin protocol adapters
(`drivers.generic` for dbc/ssmp.dbc). The real-time loop calls, per cycle,
`handle()` for each received frame, then `write()` once; nothing here blocks.
Wheels are indexed 0–3: front-left, rear-left, front-right, rear-right.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Protocol

import can

from ssmp_ctrl.core.controller import WheelTorques
from ssmp_ctrl.errors import BusError


class DriveStartupError(BusError):
    """The drives could not be set up; the message names the node and what failed."""


@dataclass
class WheelState:
    """What the controller knows of one wheel, in wheel units (rad, rad/s, N·m)."""

    angle_rad: float = 0.0
    speed_rad_s: float = 0.0
    torque_Nm: float = 0.0
    enabled: bool = False
    state: str = "no feedback"  # the drive's own word for its state, for messages
    fault: str | None = None  # why the drive reports a fault, None while healthy
    received_s: float | None = None  # loop time of the last valid feedback
    counter: int = -1  # rolling counter of the last valid feedback
    stale_in_row: int = 0  # valid frames in a row whose counter did not advance
    bad_in_row: int = 0  # frames in a row that failed a check (DLC, checksum, range)
    frames: int = 0  # valid feedback frames so far


class Sender(Protocol):
    """What a driver needs of a bus: python-can's `BusABC.send`."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...


@dataclass(frozen=True)
class DriveFaultReport:
    wheel: int
    reason: str


class MotorDriver(ABC):
    """Four wheel drives on one bus."""

    def __init__(self, bus: Sender):
        self.bus = bus
        self.wheels = [WheelState() for _ in range(4)]
        self.rejected = 0  # frames with our IDs that failed a check (DLC, checksum, range)
        self.rejections: list[tuple[int, str]] = []  # (wheel, why) since the loop last took them

    @abstractmethod
    def handle(self, msg: can.Message, now_s: float) -> bool:
        """Consume one received frame; True if it was one of this driver's."""

    @abstractmethod
    def write(self, tau_Nm: WheelTorques, enable: bool) -> None:
        """Send the four wheel torques (N·m at the wheel); `enable` False disables the drives."""

    @abstractmethod
    def setpoint(self, msg: can.Message) -> tuple[int, float] | None:
        """(wheel, N·m) if `msg` is one of this driver's enabled torque set-points, else None.

        How `replay --check` reads the torques a log says were sent."""

    def setpoints(self, msg: can.Message) -> list[tuple[int, float]]:
        """Every (wheel, N·m) enabled set-point `msg` carries (a frame of several wheels'
        commands has several): `setpoint`'s one, or none."""
        point = self.setpoint(msg)
        return [] if point is None else [point]

    @abstractmethod
    def quantised(self, wheel: int, tau_Nm: float) -> float:
        """The wheel torque (N·m) the drive receives for `tau_Nm`, after encoding."""

    def read_ids(self) -> frozenset[int] | None:
        """The 11-bit IDs `handle` takes while the loop runs (for the interface's ID
        filters: our own frames' echoes and foreign traffic not among them); None: all."""
        return None

    def enable(self) -> None:
        """Ask the drives to enable with zero torque; call each cycle until `ready()`."""
        self.write((0.0, 0.0, 0.0, 0.0), True)

    def disable(self) -> None:
        """Zero torque and power stage off on all four drives."""
        self.write((0.0, 0.0, 0.0, 0.0), False)

    def ready(self) -> bool:
        """All four drives report enabled and no fault."""
        return all(w.enabled and w.fault is None for w in self.wheels)

    def faults(self) -> list[DriveFaultReport]:
        return [DriveFaultReport(i, w.fault) for i, w in enumerate(self.wheels) if w.fault]

    def first_fault(self) -> DriveFaultReport | None:
        """The first of `faults()` without building the list (the loop asks every cycle)."""
        for i, w in enumerate(self.wheels):
            if w.fault:
                return DriveFaultReport(i, w.fault)
        return None


@dataclass
class NodeReport:
    """What a pre-flight probe learnt of one wheel's drive, without enabling anything."""

    wheel: int  # 0–3
    node_id: int
    answered: bool = False
    state: str | None = None  # the drive's own word for its state
    identity: str | None = None  # firmware / device type, as the drive reports it
    errors: str | None = None  # active errors; None: none reported
    heartbeat_period_s: float | None = None  # mean period of its periodic status frame
    problem: str | None = None  # why `run` could not use it now; None: ready

    @property
    def ready(self) -> bool:
        return self.answered and self.problem is None


class Probe(ABC):
    """A driver's pre-flight check: `handle` sees every received frame (a notifier's
    thread), `ask` sends the protocol's requests (blocking, bounded), `reports` says
    what each configured node answered. Nothing it sends enables or starts a drive."""

    @abstractmethod
    def handle(self, msg: can.Message) -> bool:
        """Take one received frame; True if it is one of the driver's."""

    @abstractmethod
    def ask(self, bus: Sender, timeout_s: float) -> None:
        """Send the requests that read the drives' identity and errors; wait for them."""

    @abstractmethod
    def reports(self) -> list[NodeReport]: ...


class PeriodMeter:
    """The mean period of a periodic frame from its arrival times (s)."""

    def __init__(self) -> None:
        self.first: float | None = None
        self.last: float | None = None
        self.count = 0

    def seen(self, t: float) -> None:
        if self.first is None:
            self.first = t
        self.last = t
        self.count += 1

    @property
    def period_s(self) -> float | None:
        if self.count < 2 or self.first is None or self.last is None:
            return None
        return (self.last - self.first) / (self.count - 1)
