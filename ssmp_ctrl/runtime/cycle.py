"""One control cycle as ros2_control splits it: read frames → update → torques to write.

Free of clocks and buses, so the real-time loop, the lockstep SIL and the offline
`replay --check` run the very same computation on the same frames.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import can

from drivers.base import MotorDriver
from ssmp_ctrl.core.controller import ControlOutput, Measurement
from ssmp_ctrl.core.estimator import Localization, StateEstimator
from ssmp_ctrl.core.kinematic import wrap_angle
from ssmp_ctrl.core.laws import make_controller
from ssmp_ctrl.core.model import side_torques
from ssmp_ctrl.core.trajectory import Trajectory, anchored
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.codec import CodecError
from ssmp_ctrl.protocol.frames import EStop, FrameError, LocPose, LocVelocity, SimStep, SsmpProtocol

ANCHORS = ("world", "robot")  # where a run's trajectory is placed (ControlCycle)


@dataclass
class FrameCounts:
    """What `read` made of the received frames."""

    accepted: int = 0
    rejected: int = 0  # our IDs, failed DLC/checksum
    unknown: int = 0  # not our IDs


Inject = Callable[[MotorDriver, float], None]
"""A fault injected into a cycle: called before each `ControlCycle.update` with the driver
(whose wheel feedback it may change) and the loop time of the last frame read."""


class ControlCycle:
    """Driver feedback + localization → `StateEstimator` → `Controller`.

    `inject` is the fault-injection point of the cycle itself (`ssmp faults` sets a wheel
    speed to NaN through it); None, the default, costs one comparison per update."""

    def __init__(
        self,
        cfg: Config,
        protocol: SsmpProtocol,
        driver: MotorDriver,
        trajectory: Trajectory,
        initial_pose: tuple[float, float, float] | None,
        before_step: Callable[[float], None] | None = None,
        anchor: str = "world",
        inject: Inject | None = None,
    ):
        """`initial_pose`: where the robot is asserted to start (the first localization
        sample must agree with it), or None: from the first localization sample, else
        from the dead-reckoning origin (0, 0, 0). `anchor`: ``world`` runs `trajectory`
        as given; ``robot`` places its start at the robot's pose of the first RUNNING
        cycle (`core.trajectory.anchored`)."""
        if anchor not in ANCHORS:
            raise ValueError(f"anchor must be one of {ANCHORS}, got {anchor!r}")
        self.protocol = protocol
        self.inject = inject
        self.read_s = 0.0  # loop time of the last frame read
        self.before_step = before_step  # live references: new updates at each boundary
        self.driver = driver
        self._cfg = cfg
        self.trajectory = trajectory
        self.anchor = anchor
        self.controller = (
            make_controller(cfg.platform, cfg.controller, trajectory) if anchor == "world" else None
        )
        self.start_pose: tuple[float, float, float] | None = None  # at the first update
        self._asserted = initial_pose is not None  # check the first sample against it
        self.estimator = StateEstimator(
            cfg.platform, cfg.controller.friction, initial_pose or (0.0, 0.0, 0.0)
        )
        self.counts = FrameCounts()
        self.estop_active = False
        self.loc_received = 0  # complete localization samples so far
        self.loc_counter = -1  # counter of the last complete sample
        self.loc_received_s: float | None = None  # loop time of the last complete sample
        self.loc_stale_in_row = 0  # samples in a row whose counter did not advance
        self.loc_bad_in_row = 0  # samples in a row discarded for an implausible jump
        self.max_pose_jump_m = cfg.safety.max_pose_jump_m
        self.max_heading_jump_rad = cfg.safety.max_heading_jump_rad
        self.sim_step = -1  # lockstep: the last SSMP_Sync cycle the plant finished answering
        # the halves of a localization sample: (x, y, phi, counter), (v, v_lat, omega, counter)
        self._halves: list[tuple | None] = [None, None]
        # received ID → its reader, one look-up per frame: the driver's IDs to
        # `_read_drive` (`driver.handle`), LocPose and LocVelocity straight to their
        # compiled decoders; every other frame (and any frame while the driver reads all
        # IDs) to `_read_drive` too, which hands it to the protocol's decoder if the
        # driver does not take it
        self._readers: dict[int, Callable[[can.Message, float], None]] = {}
        self._read_drive = self._drive_reader()
        ids = driver.read_ids()
        if ids is not None:
            self._readers = dict.fromkeys(ids, self._read_drive)
            for half, codec in enumerate((protocol.loc_pose, protocol.loc_velocity)):
                if codec.frame_id not in ids:
                    self._readers[codec.frame_id] = self._loc_reader(codec.compiled.decode, half)
        self._fresh_loc: Localization | None = None
        self._last_tau = (0.0, 0.0, 0.0, 0.0)

    def read(self, msg: can.Message, now_s: float) -> None:
        """Take one received frame."""
        self.read_s = now_s
        reader = self._readers.get(msg.arbitration_id)
        if reader is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            self._read_drive(msg, now_s)
        else:
            reader(msg, now_s)

    def _drive_reader(self) -> Callable[[can.Message, float], None]:
        """The reader of the driver's frames: the driver's frame if it takes it, else the
        protocol's meaning of it (`_read_protocol`)."""
        driver, handle, counts, read_protocol = (
            self.driver, self.driver.handle, self.counts, self._read_protocol
        )  # fmt: skip

        def read(msg: can.Message, now_s: float) -> None:
            rejected = driver.rejected
            if handle(msg, now_s):
                if driver.rejected == rejected:
                    counts.accepted += 1
                else:
                    counts.rejected += 1
                return
            read_protocol(msg, now_s)

        return read

    def _loc_reader(self, decode, half: int) -> Callable[[can.Message, float], None]:
        """The reader of one half of a localization sample (0: LocPose, 1: LocVelocity),
        straight from its compiled decoder."""
        halves, counts, pair = self._halves, self.counts, self._pair

        def read(msg: can.Message, now_s: float) -> None:
            try:
                halves[half] = decode(msg.data)
            except CodecError:
                counts.rejected += 1
                return
            counts.accepted += 1
            pair(now_s)

        return read

    def _read_protocol(self, msg: can.Message, now_s: float) -> None:
        """A frame the driver did not take: the protocol's meaning of it."""
        try:
            frame = self.protocol.decode(msg)
        except FrameError:
            self.counts.rejected += 1
            return
        if frame is None:
            self.counts.unknown += 1
            return
        self.counts.accepted += 1
        if isinstance(frame, LocPose):
            self._halves[0] = (frame.x_m, frame.y_m, frame.phi_rad, frame.counter)
        elif isinstance(frame, LocVelocity):
            self._halves[1] = (frame.v_mps, frame.v_lat_mps, frame.omega_rad_s, frame.counter)
        elif isinstance(frame, SimStep):
            self.sim_step = frame.cycle
            return
        elif isinstance(frame, EStop) and frame.active:
            self.estop_active = True  # latched: nothing here clears it
        self._pair(now_s)

    def _pair(self, now_s: float) -> None:
        """A localization sample once both halves of one counter are in."""
        halves = self._halves
        p, v = halves
        if p is not None and v is not None and p[3] == v[3]:
            halves[0] = halves[1] = None
            x, y, phi, counter = p
            if (self.loc_received or self._asserted) and self._implausible(x, y, phi):
                # LocPose has no checksum: a flipped bit jumps. The frame that completed
                # the pair, counted as accepted above, is a rejected one (each frame once)
                self.counts.accepted -= 1
                self.counts.rejected += 1
                self.loc_bad_in_row += 1
                return
            self.loc_bad_in_row = 0
            self.loc_stale_in_row = self.loc_stale_in_row + 1 if counter == self.loc_counter else 0
            self._fresh_loc = Localization(x, y, phi, v[1])
            self.estimator.locate(self._fresh_loc)
            self.loc_received += 1
            self.loc_counter = counter
            self.loc_received_s = now_s

    def _implausible(self, x_m: float, y_m: float, phi_rad: float) -> bool:
        """A pose sample too far from the estimate (the last sample, dead-reckoned)."""
        est = self.estimator
        jump_m = math.hypot(x_m - est.x, y_m - est.y)
        turn_rad = abs(wrap_angle(phi_rad - est.phi))
        return jump_m > self.max_pose_jump_m or turn_rad > self.max_heading_jump_rad

    def update(self, t: float, dt: float) -> tuple[Measurement, ControlOutput]:
        """The measurement and the torques for [t, t + dt) from what was read since the last."""
        if self.inject is not None:
            self.inject(self.driver, self.read_s)
        w1, w2, w3, w4 = self.driver.wheels
        speeds = (w1.speed_rad_s, w2.speed_rad_s, w3.speed_rad_s, w4.speed_rad_s)
        m = self.estimator.update(speeds, self._fresh_loc, side_torques(self._last_tau), dt)
        self._fresh_loc = None
        if self.start_pose is None:
            self.start_pose = (m.x, m.y, m.phi)
        if self.controller is None:  # anchored to the robot: placed where it stands now
            trajectory = anchored(self.trajectory, self.start_pose)
            self.controller = make_controller(self._cfg.platform, self._cfg.controller, trajectory)
        if self.before_step is not None:
            self.before_step(t)
        out = self.controller.step(m, t, dt)
        self._last_tau = out.tau
        return m, out

    def forget_localization(self) -> None:
        """The sample read since the last update is too old to be taken as the pose now
        (it waited in the receive queue while the loop stalled): dead reckoning instead."""
        self._fresh_loc = None

    def hold(self) -> None:
        """No torque was applied this cycle (enabling, stopping): the estimator knows."""
        self._last_tau = (0.0, 0.0, 0.0, 0.0)
