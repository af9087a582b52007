"""The SIL plant node: four emulated drives and the platform physics behind a CAN bus.

It reads SSMP_TorqueCmd (and SSMP_Sync, SSMP_CtrlHeartbeat, SSMP_EStop), applies
`hil_sim.motor.Motor` per wheel, integrates the platform with `ssmp_ctrl.sim.plant.Plant`
(u_L = τ1 + τ2, u_R = τ3 + τ4 of the applied torques) and answers with
SSMP_Feedback per wheel and SSMP_LocPose + SSMP_LocVelocity.

Two modes:

* lockstep: each SYNC with cycle c advances exactly one control period
  (1/controller.rate_hz) with the commands received before it, then sends the four
  feedback and two localization frames, all with Counter = (c + 1) & 0xF, and then
  SSMP_SimStep(c) to say the answer is complete (frames of it not seen by then were
  lost: the controller need not wait for them). Before
  the first SYNC, feedback (Counter 0) every 0.1 s announces the drives. The physics
  never looks at the clock.
* real-time: absolute wall-clock deadlines (time.monotonic; sleep in `recv` up to the
  next one: no spin by default, which cost a quarter of a core), a physics step per
  control period, feedback at sil.feedback_rate_hz and localization at
  sil.localization_rate_hz (default: the control rate), counters +1 per frame.

`run` returns on its stop event, on an idle timeout, or once a controller heartbeat
reports STOPPED, FAULT or ESTOP and all drives are disabled (after a short grace).
In-process: `start_plant_thread`; in a child process: `spawn_plant`; the CLI: `serve`.

Other drive protocols: with `drives.driver` = ``cia402`` or ``odrive`` the node hosts a
`DriveEmulation` (hil_sim.cia402_drive, hil_sim.odrive_axis) instead of the generic
drives: it gets every frame first, drives the same `Motor` models, and sends the
drives' own frames; SSMP_TorqueCmd is ignored and no SSMP_Feedback is sent. Lockstep:
the emulation's SYNC (CANopen SYNC) or else SSMP_Sync advances the plant, then the
emulation answers; SSMP_Sync is answered with localization and SSMP_SimStep as ever.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import can

from ssmp_ctrl.core.kinematic import wrap_angle
from ssmp_ctrl.core.model import side_torques
from ssmp_ctrl.errors import ConfigError
from ssmp_ctrl.params import DRIVERS, Config
from ssmp_ctrl.protocol.codec import CodecError
from ssmp_ctrl.protocol.frames import (
    ControllerState,
    DriveFault,
    DriveState,
    EStop,
    FeedbackRow,
    Frame,
    FrameError,
    Heartbeat,
    LocPose,
    LocVelocity,
    Sync,
    TorqueCommand,
    TorqueCommands,
    protocol_for,
)
from ssmp_ctrl.protocol.framesets import STATUS_EVERY
from ssmp_ctrl.runtime.gc_policy import GcDiscipline
from ssmp_ctrl.sim.plant import Plant, PlantState

from .emulation import DriveEmulation, DriveFrame
from .motor import Motor, MotorParams, encoder_count

Pose = tuple[float, float, float]  # x (m), y (m), φ (rad)

BOOT_FEEDBACK_PERIOD_S = 0.1  # lockstep, before the first SYNC
GC_SLACK_S = 0.001  # real-time: collect young generations only with this much time to spare
POLL_S = 0.05  # longest blocking receive: bounds the reaction to stop and timeouts
MAX_CATCHUP_STEPS = 5  # real-time: steps run at once after falling behind; more are dropped
STOP_STATES = frozenset({ControllerState.STOPPED, ControllerState.FAULT, ControllerState.ESTOP})
_TORQUE_FRAMES = (TorqueCommand, TorqueCommands)


def make_emulation(node: PlantNode) -> DriveEmulation | None:
    """The drives `node.cfg.drives.driver` names (one of `ssmp_ctrl.params.DRIVERS`); None
    for the generic ones, which `PlantNode` answers itself."""
    kind = node.cfg.drives.driver
    if kind not in DRIVERS:
        raise ConfigError(
            f"drives.driver: unknown driver {kind!r}; choose from {', '.join(DRIVERS)}"
        )
    if kind == "cia402":
        from .cia402_drive import Cia402Drives

        return Cia402Drives(node)
    if kind == "odrive":
        from .odrive_axis import OdriveAxes

        return OdriveAxes(node)
    return None


# Exit reasons of `PlantNode.run`.
EXIT_STOP_EVENT = "stop_event"
EXIT_IDLE = "idle_timeout"
EXIT_START_TIMEOUT = "start_timeout"
EXIT_CONTROLLER_STOPPED = "controller_stopped"
EXIT_INTERRUPTED = "interrupted"
EXIT_BUS_ERROR = "bus_error"  # receives failed MAX_RECV_ERRORS_IN_ROW times in a row

MAX_RECV_ERRORS_IN_ROW = 50  # a receive error is a discarded frame; this many: the bus is gone


@dataclass
class NodeStats:
    """What a run did; `state` is the plant's final state."""

    steps: int = 0  # control periods integrated
    sim_time_s: float = 0.0  # steps · dt
    wall_time_s: float = 0.0  # duration of `run`
    frames_in: int = 0  # every frame received, own echoes included
    frames_out: int = 0  # frames sent
    torque_cmds: int = 0  # valid torque commands applied
    syncs: int = 0
    rejected: int = 0  # our IDs failing the DLC or checksum check
    ignored: int = 0  # foreign IDs, and our frames the plant does not consume
    send_errors: int = 0
    recv_errors: int = 0  # receives that raised (a datagram that is no frame…): discarded
    dropped_steps: int = 0  # real-time: steps skipped after falling behind
    max_late_s: float = 0.0  # real-time: worst lateness of a physics step
    gc: dict | None = None  # real-time in a process of its own: `GcDiscipline.as_dict()`
    exit_reason: str = ""
    state: PlantState = field(default_factory=PlantState)

    def _gc_summary(self) -> str:
        if not self.gc:
            return ""
        return f", gc pauses {self.gc['pauses']} (max {self.gc['max_pause_us'] / 1e3:.1f} ms)"

    def summary(self) -> str:
        """One line for the CLI."""
        s = self.state
        rate = self.steps / self.wall_time_s if self.wall_time_s > 0 else 0.0
        return (
            f"plant: {self.exit_reason}; {self.steps} steps ({self.sim_time_s:.3f} s simulated, "
            f"{self.wall_time_s:.3f} s wall, {rate:.0f} steps/s); frames in {self.frames_in}, "
            f"out {self.frames_out}, torque {self.torque_cmds}, sync {self.syncs}, "
            f"rejected {self.rejected}, send errors {self.send_errors}, "
            f"receive errors {self.recv_errors}, "
            f"dropped steps {self.dropped_steps}{self._gc_summary()}; "
            f"final pose x={s.x:.3f} m y={s.y:.3f} m phi={wrap_angle(s.phi):.4f} rad"
        )


class PlantNode:
    """Four drives and the platform on `bus`; `run` serves until told to stop.

    The physics step, the frame handling and the fault injection hold one lock, so
    `inject_fault` and `clear_fault` may be called from another thread.
    """

    def __init__(
        self,
        bus: can.BusABC,
        cfg: Config,
        initial_pose: Pose = (0.0, 0.0, 0.0),
        lockstep: bool = False,
        *,
        spin_s: float = 0.0,  # busy-wait this last stretch before a deadline
    ):
        self.bus = bus
        self.cfg = cfg
        self.lockstep = lockstep
        self.spin_s = spin_s
        self.protocol = protocol_for(cfg)
        self.plant = Plant(cfg.platform, cfg.plant.friction, cfg.plant.max_step_s)
        self.dt_s = 1.0 / cfg.controller.rate_hz
        params = MotorParams.from_config(cfg)
        self.motors = [Motor(params) for _ in range(4)]
        x, y, phi = initial_pose
        self.state = PlantState(x, y, phi)
        self.stats = NodeStats(state=self.state)
        self.estop_active = False
        self.controller_stopped = False  # last heartbeat was STOPPED, FAULT or ESTOP
        self._fb_counters = [0, 0, 0, 0]
        # packed: the drives' status frames, every STATUS_EVERY-th feedback and at once
        # when a fault code changes (dbc/ssmp-packed.dbc)
        self._fb_sent = 0
        self._status_counter = 0
        self._status_codes: tuple[int, ...] | None = None
        self._loc_counter = 0
        self._grace_deadline: float | None = None
        self._recv_errors_in_row = 0
        self._lock = threading.Lock()
        self._gc: GcDiscipline | None = None  # `run(own_process=True)` in real time
        self.drives = make_emulation(self)
        # the generic drives' torque command frames: ID → (compiled decode, wheels)
        self._commands = (
            {c.frame_id: (c.compiled.decode, c.wheels) for c in self.protocol.torque}
            if self.drives is None
            else {}
        )

    # --- physics and frames ---------------------------------------------------------------
    def handle(self, msg: can.Message) -> Frame | DriveFrame | tuple | None:
        """Consume one received frame; returns it decoded if the plant used it (a torque
        command of the generic drives: its values, as `_command` returns them)."""
        st = self.stats
        st.frames_in += 1
        if self.drives is not None:
            with self._lock:
                used = self.drives.handle(msg)
            if used is not None:
                st.syncs += used.step
                return used
        else:
            entry = self._commands.get(msg.arbitration_id)
            if entry is not None and not (
                msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame
            ):
                return self._command(msg.data, *entry)
        try:
            frame = self.protocol.decode(msg)
        except FrameError:
            st.rejected += 1
            return None
        with self._lock:
            if isinstance(frame, _TORQUE_FRAMES):
                st.ignored += 1  # emulated drives do not speak dbc/ssmp.dbc
                return None
            elif isinstance(frame, Sync):
                st.syncs += 1
            elif isinstance(frame, Heartbeat):
                self.controller_stopped = frame.state in STOP_STATES
            elif isinstance(frame, EStop):
                # The drives are receivers of SSMP_EStop: safe torque off while active.
                self.estop_active = frame.active
                if frame.active:
                    for m in self.motors:
                        m.disable()
                if self.drives is not None:
                    self.drives.estop(frame.active)
            else:
                st.ignored += 1  # foreign ID (None), or feedback/localization echoes
                return None
        return frame

    def _command(self, data: bytearray, decode, wheels: tuple[int, ...]) -> tuple | None:
        """A torque command frame of the generic drives, decoded straight from its compiled
        codec (one per frame: the hot path): each of its `wheels`' motors commanded. The
        values in the codec's order (the wheels' torques, their enables, the counter), or
        None for a frame failing its DLC or checksum check."""
        try:
            v = decode(data)
        except CodecError:
            self.stats.rejected += 1
            return None
        n, motors = len(wheels), self.motors
        with self._lock:
            self.stats.torque_cmds += 1
            for j, wheel in enumerate(wheels):
                if self.estop_active:
                    motors[wheel].disable()
                else:
                    motors[wheel].command(v[j], bool(v[n + j]))
        return v

    def step(self) -> None:
        """Advance the drives and the platform by one control period."""
        with self._lock:
            dt = self.dt_s
            tau = tuple([m.step(dt) for m in self.motors])
            u_L, u_R = side_torques(tau)  # type: ignore[arg-type]
            self.state = self.plant.advance(self.state, u_L, u_R, dt)
            self.stats.steps += 1
            self.stats.sim_time_s = self.stats.steps * dt
            self.stats.state = self.state

    def inject_fault(self, wheel: int, code: DriveFault = DriveFault.INTERNAL) -> None:
        """Put drive `wheel` (0–3) into FAULT with `code`."""
        with self._lock:
            if self.drives is not None:
                self.drives.inject_fault(wheel, code)
            else:
                self.motors[wheel].set_fault(code)

    def clear_fault(self, wheel: int) -> None:
        """Return drive `wheel` (0–3) from FAULT to DISABLED (emulated drives: the cause
        is gone, the controller's fault reset now succeeds)."""
        with self._lock:
            if self.drives is not None:
                self.drives.clear_fault(wheel)
            else:
                self.motors[wheel].clear_fault()

    def _feedback_row(
        self,
        wheel: int,
        counter: int,
        angles: tuple[float, ...],
        speeds: tuple[float, ...],
    ) -> FeedbackRow:
        """The SSMP_Feedback content of `wheel`, given the wheels' angles and speeds."""
        m = self.motors[wheel]
        count = encoder_count(angles[wheel], m.params.counts_per_rev, self.protocol.encoder_modulo)
        return (count, speeds[wheel], m.torque_Nm, int(m.state), int(m.fault), counter & 0xF)

    def localization(self, counter: int) -> tuple[LocPose, LocVelocity]:
        """SSMP_LocPose and SSMP_LocVelocity for the current state."""
        s, r = self.state, self.cfg.platform.r
        return (
            LocPose(s.x, s.y, wrap_angle(s.phi), counter & 0xF),
            LocVelocity(r * s.eta[0], r * s.eta[2], r * s.eta[1], counter & 0xF),
        )

    def send_feedback(self, counters: tuple[int, int, int, int] | None = None) -> None:
        """Four feedback frames; without `counters`, each wheel's rolling counter."""
        if counters is None:
            counters = tuple(self._fb_counters)  # type: ignore[assignment]
            self._fb_counters = [(c + 1) & 0xF for c in self._fb_counters]
        with self._lock:
            s, row = self.state, self._feedback_row
            angles, speeds = s.wheel_angles(), s.wheel_speeds(self.cfg.platform.b)
            rows = [row(w, counters[w], angles, speeds) for w in range(4)]
            status = False
            if self.protocol.status:  # packed: every STATUS_EVERY-th, or on a new fault code
                codes = tuple(r[4] for r in rows)
                status = self._fb_sent % STATUS_EVERY == 0 or codes != self._status_codes
                self._status_codes = codes
                self._fb_sent += 1
            msgs = self.protocol.encode_feedback_rows(rows, status, self._status_counter)
            self._status_counter = (self._status_counter + status) & 0xF
        self._send(msgs)

    def send_localization(self, counter: int | None = None) -> None:
        """LocPose + LocVelocity; without `counter`, the rolling localization counter."""
        if counter is None:
            counter = self._loc_counter
            self._loc_counter = (counter + 1) & 0xF
        with self._lock:
            msgs = self.protocol.encode_loc(*self.localization(counter))
        self._send(msgs)

    def _send(self, msgs: list[can.Message] | tuple[can.Message, ...]) -> None:
        for msg in msgs:
            try:
                self.bus.send(msg)
            except can.CanError:
                self.stats.send_errors += 1
            else:
                self.stats.frames_out += 1

    def receive(self, timeout: float) -> can.Message | None:
        """One receive; an error is a discarded frame, counted (a stray datagram on udp);
        `PlantBusGoneError` after MAX_RECV_ERRORS_IN_ROW in a row."""
        try:
            msg = self.bus.recv(timeout)
        except can.CanError:
            self.stats.recv_errors += 1
            self._recv_errors_in_row += 1
            if self._recv_errors_in_row >= MAX_RECV_ERRORS_IN_ROW:
                raise PlantBusGoneError from None
            return None
        self._recv_errors_in_row = 0
        return msg

    def _stop_due(self, now: float, grace_s: float) -> bool:
        """The controller said it stopped and every drive is off, for `grace_s`."""
        if not self.controller_stopped or any(m.state == DriveState.ENABLED for m in self.motors):
            self._grace_deadline = None
            return False
        if self._grace_deadline is None:
            self._grace_deadline = now + grace_s
        return now >= self._grace_deadline

    # --- serving --------------------------------------------------------------------------
    def run(
        self,
        stop_event: threading.Event | None = None,
        idle_timeout_s: float | None = 1.0,
        start_timeout_s: float | None = None,
        grace_s: float = 0.2,
        own_process: bool = False,
    ) -> NodeStats:
        """Serve until stopped; returns the statistics (also in `self.stats`).

        idle_timeout_s: after the first SYNC (lockstep) or controller frame (real-time),
        return when none arrived for this long; None = never. start_timeout_s: return
        if the first never arrives; None = wait. grace_s: after the controller's STOPPED,
        FAULT or ESTOP heartbeat, how long all drives must be off before returning.
        own_process: the plant is this process's one loop (`serve`, `spawn_plant`): in real
        time it keeps the loop's garbage-collector discipline (`GcDiscipline`: no full
        collection while it serves; a thread beside a controller leaves that to the loop).
        """
        t0 = time.monotonic()
        self._gc = GcDiscipline() if own_process and not self.lockstep else None
        serve = self._run_lockstep if self.lockstep else self._run_realtime
        try:
            if self._gc is not None:
                self._gc.start()
            self.stats.exit_reason = serve(stop_event, idle_timeout_s, start_timeout_s, grace_s)
        except PlantBusGoneError:
            self.stats.exit_reason = EXIT_BUS_ERROR
        finally:
            if self._gc is not None:
                self._gc.stop()
                self.stats.gc = self._gc.as_dict()
            if self.drives is not None:
                self.drives.close()
            self.stats.wall_time_s = time.monotonic() - t0
            self.stats.state = self.state
        return self.stats

    def _run_lockstep(
        self,
        stop_event: threading.Event | None,
        idle_timeout_s: float | None,
        start_timeout_s: float | None,
        grace_s: float,
    ) -> str:
        monotonic, lockstep_frame = time.monotonic, self.lockstep_frame
        started = monotonic()
        last_sync: float | None = None
        next_boot = started
        while True:
            if stop_event is not None and stop_event.is_set():
                return EXIT_STOP_EVENT
            now = monotonic()
            if self._stop_due(now, grace_s):
                return EXIT_CONTROLLER_STOPPED
            timeout = POLL_S
            if last_sync is None:
                next_boot = self.boot_feedback(now, next_boot)
                if start_timeout_s is not None and now - started >= start_timeout_s:
                    return EXIT_START_TIMEOUT
                timeout = min(timeout, next_boot - now)
            elif idle_timeout_s is not None:
                if now - last_sync >= idle_timeout_s:
                    return EXIT_IDLE
                timeout = min(timeout, last_sync + idle_timeout_s - now)
            if self.drives is not None:
                timeout = min(timeout, self.drives.tick(now) - now)
            msg = self.receive(max(timeout, 0.0))
            if msg is None:
                continue
            if lockstep_frame(msg):
                last_sync = monotonic()

    def boot_feedback(self, now: float, next_boot: float) -> float:
        """Lockstep, before the first SYNC: feedback (Counter 0) announces the drives every
        BOOT_FEEDBACK_PERIOD_S from `next_boot` on (emulated drives announce themselves);
        the time of the next."""
        if now >= next_boot:
            if self.drives is None:
                self.send_feedback((0, 0, 0, 0))
            next_boot = max(next_boot + BOOT_FEEDBACK_PERIOD_S, now)
        return next_boot

    def lockstep_frame(self, msg: can.Message) -> bool:
        """Lockstep: consume one received frame; a SYNC advances the plant one control
        period and sends its answer. True for a SYNC (the drives' or SSMP_Sync)."""
        frame = self.handle(msg)
        if isinstance(frame, DriveFrame) and frame.step and self.drives is not None:
            self.step()
            self.drives.answer()
            return True
        if isinstance(frame, Sync):
            counter = (frame.cycle + 1) & 0xF
            if self.drives is None:
                self.step()
                self.send_feedback((counter,) * 4)  # type: ignore[arg-type]
            elif self.drives.steps_on_ssmp_sync:
                self.step()
                self.drives.answer()
            self.send_localization(counter)
            self._send([self.protocol.encode_sim_step(frame.cycle)])
            return True
        return False

    def _run_realtime(
        self,
        stop_event: threading.Event | None,
        idle_timeout_s: float | None,
        start_timeout_s: float | None,
        grace_s: float,
    ) -> str:
        handle, monotonic, st = self.handle, time.monotonic, self.stats
        gc_slack = self._gc.slack if self._gc is not None else None
        dt = self.dt_s
        rate_hz = self.cfg.controller.rate_hz
        fb_T = 1.0 / (self.cfg.sil.feedback_rate_hz or rate_hz)
        loc_T = 1.0 / (self.cfg.sil.localization_rate_hz or rate_hz)
        t0 = monotonic()
        k = j_fb = j_loc = 1  # indices of the next deadlines t0 + k·period
        last_ctrl: float | None = None
        while True:
            if stop_event is not None and stop_event.is_set():
                return EXIT_STOP_EVENT
            now = monotonic()
            t_phys = t0 + k * dt
            if now >= t_phys:
                late = now - t_phys
                due = int(late / dt) + 1
                for _ in range(min(due, MAX_CATCHUP_STEPS)):
                    self.step()
                dropped = max(0, due - MAX_CATCHUP_STEPS)
                st.dropped_steps += dropped
                if dropped:
                    with self._lock:  # the drives' own clocks do not stop with the plant's
                        for m in self.motors:
                            m.elapse(dropped * dt)
                st.max_late_s = max(st.max_late_s, late)
                k += due
            t_fb = t0 + j_fb * fb_T
            if now >= t_fb:
                if self.drives is None:  # emulated drives send their own (`tick`, `answer`)
                    self.send_feedback()
                j_fb += int((now - t_fb) / fb_T) + 1
            t_loc = t0 + j_loc * loc_T
            if now >= t_loc:
                self.send_localization()
                j_loc += int((now - t_loc) / loc_T) + 1
            if self._stop_due(now, grace_s):
                return EXIT_CONTROLLER_STOPPED
            if last_ctrl is None:
                if start_timeout_s is not None and now - t0 >= start_timeout_s:
                    return EXIT_START_TIMEOUT
            elif idle_timeout_s is not None and now - last_ctrl >= idle_timeout_s:
                return EXIT_IDLE
            deadline = min(t0 + k * dt, t0 + j_fb * fb_T, t0 + j_loc * loc_T)
            if self.drives is not None:
                deadline = min(deadline, self.drives.tick(now))
            remaining = deadline - monotonic()
            timeout = 0.0 if remaining <= self.spin_s else min(remaining - self.spin_s, POLL_S)
            if gc_slack is not None and timeout > GC_SLACK_S:  # young generations, in slack
                gc_slack()
            msg = self.receive(timeout)
            if msg is None:
                continue
            frame = handle(msg)
            if isinstance(frame, DriveFrame):
                if frame.step and self.drives is not None:
                    self.drives.answer()  # the drives' TPDOs for this SYNC, state as it is
                if frame.control:
                    last_ctrl = monotonic()
            elif isinstance(frame, TorqueCommand | TorqueCommands | Sync | Heartbeat):
                last_ctrl = monotonic()


class PlantBusGoneError(Exception):
    """Receives keep failing: the plant's bus went away."""


def serve(
    cfg: Config,
    bus: can.BusABC,
    initial_pose: Pose = (0.0, 0.0, 0.0),
    lockstep: bool = False,
    *,
    stop_event: threading.Event | None = None,
    idle_timeout_s: float | None = 1.0,
    start_timeout_s: float | None = None,
    grace_s: float = 0.2,
) -> NodeStats:
    """Run a `PlantNode` on `bus` (the caller owns and shuts down the bus).

    Ctrl-C and SIGTERM end it like the stop event (exit_reason "interrupted"). In the
    main thread their handlers only set that event: an exception raised from a signal
    handler is lost when it lands in a finalizer that a garbage collection runs (the
    collections in the loop's slack run many), and the plant then served on for ever."""
    node = PlantNode(bus, cfg, initial_pose, lockstep)
    signalled = threading.Event()
    stop = stop_event if stop_event is not None else threading.Event()
    old: dict[int, Any] = {}

    def on_signal(*_: object) -> None:
        signalled.set()
        stop.set()

    if threading.current_thread() is threading.main_thread():
        old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        node.run(stop, idle_timeout_s, start_timeout_s, grace_s, own_process=True)
    except KeyboardInterrupt:  # before the handlers were in place
        signalled.set()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if signalled.is_set():
        node.stats.exit_reason = EXIT_INTERRUPTED
    return node.stats


class PlantThread:
    """A `PlantNode` served in a daemon thread (e.g. on a `virtual` bus of its own)."""

    def __init__(self, node: PlantNode, *, shutdown_bus: bool = False, **run_kwargs: Any):
        self.node = node
        self.shutdown_bus = shutdown_bus  # shut the node's bus down when the thread ends
        self.stop_event = threading.Event()
        self.stats: NodeStats | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(
            target=self._main, kwargs=run_kwargs, name="ssmp-plant", daemon=True
        )

    def _main(self, **run_kwargs: Any) -> None:
        try:
            self.stats = self.node.run(self.stop_event, **run_kwargs)
        except BaseException as exc:
            self.error = exc
        finally:
            if self.shutdown_bus:
                self.node.bus.shutdown()

    def start(self) -> PlantThread:
        self._thread.start()
        return self

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def join(self, timeout_s: float | None = None) -> NodeStats | None:
        """Wait for the node to return by itself; re-raises what the thread raised."""
        self._thread.join(timeout_s)
        if self.error is not None:
            raise self.error
        return self.stats

    def stop(self, timeout_s: float = 2.0) -> NodeStats | None:
        """Set the stop event and wait; None if the thread did not end in time."""
        self.stop_event.set()
        return self.join(timeout_s)

    def __enter__(self) -> PlantThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_plant_thread(
    cfg: Config,
    bus: can.BusABC,
    initial_pose: Pose = (0.0, 0.0, 0.0),
    lockstep: bool = False,
    *,
    shutdown_bus: bool = False,
    **run_kwargs: Any,
) -> PlantThread:
    """Start a plant on `bus` (its own bus object: e.g. a second `virtual` bus on the
    controller's channel) in a thread; `run_kwargs` go to `PlantNode.run`. With
    `shutdown_bus` the thread shuts the bus down when it ends. `faults=` (hil_sim.faults
    specs) wraps the bus in a `FaultInjector`."""
    from .faults import with_faults

    bus = with_faults(bus, run_kwargs.pop("faults", None), cfg, lockstep)
    node = PlantNode(bus, cfg, initial_pose, lockstep)
    return PlantThread(node, shutdown_bus=shutdown_bus, **run_kwargs).start()


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent_pid: int, stop: threading.Event) -> None:
    """The child ends with its parent, however the parent ends (SIGKILL included).

    Two ways, either suffices: on Linux prctl(PR_SET_PDEATHSIG, SIGTERM), whose handler
    sets `stop` (it fires when the thread that spawned the child ends: spawn from a
    thread that lives as long as the plant); and everywhere, the stdin pipe, which the
    parent keeps open until `stop()`: its end of file (the parent's last descriptor
    closed, by `stop()` or by the kernel on the parent's death) sets `stop` too."""
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the prctl above
        stop.set()

    def watch() -> None:  # on the raw descriptor: no buffered object's lock at exit
        with contextlib.suppress(OSError):
            while os.read(0, 64):
                pass
        stop.set()

    threading.Thread(target=watch, name="ssmp-parent-watch", daemon=True).start()


def _read_exact(fd: int, n: int) -> bytes:
    chunks, left = [], n
    while left:
        chunk = os.read(fd, left)
        if not chunk:
            raise EOFError("the parent went away before sending the plant's set-up")
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _read_payload(fd: int = 0) -> bytes:
    """The length-prefixed payload on the parent's pipe (the pipe stays open after it;
    read unbuffered, so nothing of what follows is taken from it here)."""
    size = int.from_bytes(_read_exact(fd, 8), "little")
    return _read_exact(fd, size)


def child_main() -> None:
    """Entry of the plant process that `spawn_plant` starts (argv[1]: the parent's PID).

    stdin: an 8-byte length, then the pickled (cfg, bus_kwargs, initial_pose, lockstep,
    run_kwargs); the pipe stays open, and its end means the parent is gone
    (`_die_with_parent`). stdout: one byte b"R" once the bus is open, then the pickled
    (NodeStats | None, error | None). SIGTERM and SIGINT stop it like its stop event.
    Stray prints go to stderr."""
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    # a parent may spawn with them blocked (ssmp_ctrl.cli.sil), and a mask is inherited
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM, signal.SIGINT})
    result: tuple[NodeStats | None, str | None] = (None, None)
    try:
        payload = _read_payload()
        _die_with_parent(int(sys.argv[1]) if len(sys.argv) > 1 else os.getppid(), stop)
        cfg, bus_kwargs, initial_pose, lockstep, run_kwargs = pickle.loads(payload)
        bus = can.Bus(**bus_kwargs)
        try:
            from .faults import with_faults  # `faults=` of spawn_plant

            plant_bus = with_faults(bus, run_kwargs.pop("faults", None), cfg, lockstep)
            node = PlantNode(plant_bus, cfg, initial_pose, lockstep)
            out.write(b"R")
            out.flush()
            result = (node.run(stop, **run_kwargs, own_process=True), None)
        finally:
            bus.shutdown()
    except Exception as exc:
        result = (None, f"{type(exc).__name__}: {exc}")
    finally:
        with contextlib.suppress(OSError):  # a parent gone (SIGKILL) reads nothing more
            out.write(pickle.dumps(result))
            out.close()


class PlantProcess:
    """A plant in a child Python process (`child_main`); `stop()` ends it cleanly.

    A plain subprocess, not multiprocessing: the parent's main module is never re-imported.
    """

    def __init__(
        self,
        cfg: Config,
        bus_kwargs: Mapping[str, Any],
        initial_pose: Pose = (0.0, 0.0, 0.0),
        lockstep: bool = False,
        **run_kwargs: Any,
    ):
        payload = pickle.dumps((cfg, dict(bus_kwargs), tuple(initial_pose), lockstep, run_kwargs))
        self.process = subprocess.Popen(
            [
                sys.executable,
                "-c",
                "from hil_sim.node import child_main; child_main()",
                str(os.getpid()),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        assert self.process.stdin is not None and self.process.stdout is not None
        self._out = self.process.stdout
        self._pipe = self.process.stdin  # open while the plant should live (child_main)
        self._pipe.write(len(payload).to_bytes(8, "little") + payload)
        self._pipe.flush()
        self.ready = False
        self._head = b""
        self.stats: NodeStats | None = None
        self.error: str | None = None

    def wait_ready(self, timeout_s: float = 10.0) -> bool:
        """True once the child has opened its bus; False on timeout or if it died."""
        if not self.ready and not self._head and select.select([self._out], [], [], timeout_s)[0]:
            head = self._out.read(1)
            self.ready = head == b"R"
            if not self.ready:
                self._head = head  # the result of a child that failed before its bus opened
        return self.ready

    def is_alive(self) -> bool:
        return self.process.poll() is None

    def join(self, timeout_s: float | None = None) -> NodeStats | None:
        """Wait for the child to end by itself; its statistics, or None (see `error`)."""
        try:
            self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None
        if self.stats is None and self.error is None and not self._out.closed:
            data = self._head + self._out.read()
            if not self.ready and data[:1] == b"R":
                self.ready, data = True, data[1:]
            try:
                self.stats, self.error = pickle.loads(data)
            except Exception:
                self.error = f"plant process ended (exit code {self.process.returncode})"
            self._out.close()
        return self.stats

    def stop(self, timeout_s: float = 5.0) -> NodeStats | None:
        """SIGTERM (the child stops like on its stop event) and wait; kill it if it hangs."""
        with contextlib.suppress(OSError):
            self._pipe.close()
        if self.is_alive():
            self.process.terminate()
        stats = self.join(timeout_s)
        if self.is_alive():
            self.process.kill()
            self.process.wait()
        if not self._out.closed:
            self._out.close()
        return stats

    def __enter__(self) -> PlantProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def spawn_plant(
    cfg: Config,
    bus_kwargs: Mapping[str, Any],
    initial_pose: Pose = (0.0, 0.0, 0.0),
    lockstep: bool = False,
    **run_kwargs: Any,
) -> PlantProcess:
    """Start a plant in a child process on `can.Bus(**bus_kwargs)`.

    e.g. bus_kwargs = {"interface": "udp_multicast", "channel": UDP_GROUP, "port": 43113}
    (`ssmp_ctrl.runtime.bus.UDP_GROUP`); `run_kwargs` go to `PlantNode.run`. Call
    `wait_ready` before the first frame, and `stop` (or use it as a context manager)
    when done."""
    return PlantProcess(cfg, bus_kwargs, initial_pose, lockstep, **run_kwargs)
