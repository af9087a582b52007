"""The fixed-rate loop: INIT → ENABLING → RUNNING → STOPPING → STOPPED, or FAULT / ESTOP.

Real-time mode keeps absolute deadlines on the monotonic clock (sleep, then spin the
last stretch); a late cycle is counted as an overrun and the missed deadlines are
skipped, never caught up in a burst. Every cycle ends with a SYNC frame; in lockstep
mode there is no clock, and the next cycle starts when the plant's answer is complete.
Whatever ends a run, the last frames sent are zero torque with the drives disabled.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import can

from drivers.base import MotorDriver
from ssmp_ctrl.core.record import TimeSeries
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import ControllerState, SsmpProtocol, StopReason
from ssmp_ctrl.runtime.bus import filters_in_interface, id_filters
from ssmp_ctrl.runtime.cycle import ControlCycle
from ssmp_ctrl.runtime.framelog import FrameLog
from ssmp_ctrl.runtime.gc_policy import GcDiscipline
from ssmp_ctrl.runtime.percentiles import Durations
from ssmp_ctrl.runtime.series import StreamedSeries

SPIN_S = 2e-4  # busy-wait this last stretch before a deadline
MAX_DRAIN = 256  # frames read per cycle at most, so a flood cannot stall the loop
BACKLOG_S = 0.5  # `begin` reads the frames queued before the first cycle for this long at most
STOP_CYCLES = 3  # cycles of zero torque + disable before STOPPED
HEARTBEAT_HZ = 10.0


ECHO_WINDOW_S = 1.0  # a frame we sent comes back as an echo within this, or never


class TxTap:
    """The bus as the driver sees it: every frame sent is timestamped, counted and logged.

    A failed send is retried once within the cycle; the second failure propagates.
    `is_echo` tells our own frames coming back (udp_multicast returns every frame to
    its sender; python-can marks the echoes of other interfaces `is_rx = False`).
    A failed send is retried once within the cycle; the second failure propagates, except
    while `tolerant` (the stop path): then it is counted in `failed` and the caller
    carries on with the next frame."""

    def __init__(self, bus: can.BusABC, log: FrameLog | None):
        self.bus = bus
        self.log = log
        self.sent = 0
        self.echoes = 0  # own frames received back, neither read nor logged
        self.unechoed: dict[tuple[int, bytes], deque[float]] = {}  # key → send stamps
        self._sent_at: deque[tuple[float, tuple[int, bytes]]] = deque()
        self.failed = 0  # sends given up while tolerant
        self.tolerant = False
        self.last_error: str | None = None
        self.last_sent: dict[int, can.Message] = {}  # while tolerant: ID -> last frame out
        # with the interface's ID filters set: only frames of these IDs can come back, so
        # only these are remembered for `is_echo` (None: every frame sent)
        self.admitted: frozenset[int] | None = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        stamp = time.time()
        try:
            try:
                self.bus.send(msg, timeout)
            except can.CanError:
                self.bus.send(msg, timeout)
        except can.CanError as exc:
            if not self.tolerant:
                raise
            self.failed += 1
            self.last_error = str(exc)
            return
        self.sent += 1
        if self.tolerant:  # a copy: a driver may reuse its message objects
            self.last_sent[msg.arbitration_id] = can.Message(
                arbitration_id=msg.arbitration_id,
                data=bytes(msg.data),
                is_extended_id=msg.is_extended_id,
            )
        if self.log is not None:
            self.log.tx(msg, stamp)
        admitted = self.admitted
        if admitted is not None and msg.arbitration_id not in admitted:
            return  # filtered out by the interface: never comes back
        key = (msg.arbitration_id, bytes(msg.data))
        stamps = self.unechoed.get(key)
        if stamps is None:
            stamps = self.unechoed[key] = deque()
        stamps.append(stamp)
        self._sent_at.append((stamp, key))

    def is_echo(self, msg: can.Message) -> bool:
        """True (and counted) if `msg` is one of our sent frames coming back."""
        sent_at, unechoed = self._sent_at, self.unechoed
        if not unechoed:  # nothing of ours can be on its way back (what is left is echoed)
            sent_at.clear()
            return False
        old = time.time() - ECHO_WINDOW_S
        while sent_at and sent_at[0][0] < old:  # never echoed (no echoing bus): forget
            stamp, key = sent_at.popleft()
            stamps = unechoed.get(key)
            if stamps and stamps[0] <= stamp:
                stamps.popleft()
            if stamps is not None and not stamps:
                del unechoed[key]
        stamps = unechoed.get((msg.arbitration_id, bytes(msg.data)))
        if not stamps:  # not a frame of ours (SocketCAN marks every frame of this host,
            return False  # another process's too, is_rx = False: that is no echo)
        stamps.popleft()  # the oldest send of these bytes: echoes come in order
        self.echoes += 1
        return True


@dataclass
class LoopStats:
    """Timing of the real-time loop; lateness is cycle start minus its deadline."""

    cycles: int = 0
    overruns: int = 0
    frames_in: int = 0
    frames_out: int = 0
    recv_errors: int = 0  # receives that raised (a datagram that is no frame…): discarded
    max_feedback_age_s: float = 0.0  # oldest wheel feedback a torque was computed from
    max_stall_s: float = 0.0  # real-time: the longest the loop was late (a cycle's lateness)
    stalls: int = 0  # lateness beyond the feedback timeout: torque held until fresh feedback
    # constant memory, whatever the run's length (runtime/percentiles.py)
    lateness_s: Durations = field(default_factory=Durations)
    compute_s: Durations = field(default_factory=Durations)

    def as_dict(self) -> dict:
        def pct(a: Durations, q: float) -> float | None:
            return a.percentile(q)

        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "recv_errors": self.recv_errors,
            "max_feedback_age_ms": self.max_feedback_age_s * 1e3,
            "max_stall_ms": self.max_stall_s * 1e3,
            "stalls": self.stalls,
            "lateness_us": {q: pct(self.lateness_s, v) for q, v in _PCTS.items()},
            "compute_us": {q: pct(self.compute_s, v) for q, v in _PCTS.items()},
        }


_PCTS = {"p50": 50.0, "p99": 99.0, "max": 100.0}


@dataclass(frozen=True)
class Event:
    """A reaction of the controller: a frame discarded, or the stop and its reason."""

    cycle: int
    t_s: float  # loop time: cycle · period
    kind: str  # "discarded" or the final state (FAULT, ESTOP, STOPPED)
    wheel: int | None  # 1–4, or None
    reason: str


MAX_EVENTS = 1000  # kept in summary.json; more are counted only
_DISCARDED = can.Message()  # what `_recv` returns for a receive that raised
# After a stall (events "held" … "revalidated"; `replay --check` replays them from summary.json)
REVALIDATED_LOC_DROPPED = "fresh feedback from every wheel; the localization sample was older"


@dataclass(frozen=True)
class Stop:
    """How a run ends (`ControlLoop.step`'s answer): the final state, why, and the wheel
    concerned (0–3) if one is."""

    state: ControllerState
    reason: StopReason
    message: str
    wheel: int | None = None


def _fault(reason: StopReason, message: str, wheel: int | None = None) -> Stop:
    return Stop(ControllerState.FAULT, reason, message, wheel)


@dataclass
class LoopResult:
    state: ControllerState
    reason: StopReason
    message: str
    stats: LoopStats
    series: TimeSeries | StreamedSeries
    events: list[Event]
    events_dropped: int


class LockstepTimeoutError(RuntimeError):
    pass


class ReceiveFailedError(RuntimeError):
    """Receives failed `safety.max_bad_frames` times in a row: the bus is gone."""


class ControlLoop:
    """Runs one trajectory through a `ControlCycle` against a `MotorDriver` on a bus."""

    def __init__(
        self,
        cfg: Config,
        bus: can.BusABC,
        tap: TxTap,
        protocol: SsmpProtocol,
        driver: MotorDriver,
        cycle: ControlCycle,
        duration_s: float,
        lockstep: bool = False,
        lockstep_timeout_s: float = 1.0,
        log: FrameLog | None = None,
        series: StreamedSeries | None = None,
    ):
        self.cfg = cfg
        self.bus = bus
        self.tap = tap
        self.protocol = protocol
        self.driver = driver
        self.cycle = cycle
        self.duration_s = duration_s
        self.lockstep = lockstep
        self.lockstep_timeout_s = lockstep_timeout_s
        self.log = log
        self.period_s = 1.0 / cfg.controller.rate_hz
        self.state = ControllerState.INIT
        self.stats = LoopStats()
        # where the rows go: `session` streams them to timeseries.csv (runtime/series.py)
        self.series = TimeSeries(cfg.platform.r) if series is None else series
        self._own_ids = {c.frame_id for c in protocol.torque} | {
            protocol.sync.frame_id,
            protocol.heartbeat.frame_id,
        }
        # SYNC and heartbeat: one message each, its payload replaced at each send (TxTap,
        # python-can's send and the frame log copy what they keep, as with the drivers')
        self._sync_msg = protocol.encode_sync(0)
        self._encode_sync = protocol.sync.encode_values
        self._heartbeat_msg = protocol.encode_heartbeat(ControllerState.INIT, 0)
        self._encode_heartbeat = protocol.heartbeat.encode_values
        self._stop_request: tuple[StopReason, str] | None = None
        self._heartbeat_counter = 0
        self._heartbeat_due = 0  # cycles until the next periodic heartbeat
        self._k = 0  # cycle index since start
        self.events: list[Event] = []
        self.events_dropped = 0
        self.shutdown_errors: list[str] = []  # distinct CAN errors while sending the stop frames
        self.shutdown: dict = {}  # what the stop path got out (`_shutdown`)
        self._deadline = 0.0
        self.gc = GcDiscipline()  # frozen and young-only collection while RUNNING
        self.filtered_ids = 0  # IDs read once `filter_bus` is called (0: unfiltered)
        self._accept: frozenset[int] | None = None  # the IDs read (`filter_bus`); None: all
        self._run_start_k: int | None = None  # the cycle that entered RUNNING
        self._prev_k = 0  # the cycle of the last update
        self._resumed_s: float | None = None  # real-time: when the loop resumed from a stall
        self._recv_errors_in_row = 0
        self._wall_to_mono = 0.0  # real-time: monotonic − wall clock, set at each read
        self._following_start: tuple[float, float] | None = None  # (m, rad) at RUNNING
        self._feedback_timeout_s = cfg.drives.feedback_timeout_s  # the watchdogs' limits
        self._localization_timeout_s = cfg.safety.localization_timeout_s

    @property
    def series(self) -> TimeSeries | StreamedSeries:
        """Where each RUNNING cycle's row goes (`append`); its `slack`, if it has one
        (`StreamedSeries`: the rows' formatting), runs after the cycle's compute time."""
        return self._series

    @series.setter
    def series(self, series: TimeSeries | StreamedSeries) -> None:
        self._series = series
        self._series_slack = getattr(series, "slack", None)  # looked up once, not per cycle

    def read_ids(self) -> frozenset[int] | None:
        """The IDs the loop reads: the driver's (`MotorDriver.read_ids`), LocPose,
        LocVelocity, E-stop and SimStep; None if the driver reads any."""
        ids = self.driver.read_ids()
        if ids is None:
            return None
        p = self.protocol
        return ids | {p.loc_pose.frame_id, p.loc_velocity.frame_id, p.estop.frame_id,
                      p.sim_step.frame_id}  # fmt: skip

    def filter_bus(self) -> int:
        """Read only `read_ids`: neither our own frames' echoes nor foreign traffic reach
        `ControlCycle.read` (no decode, no log entry, no count). On an interface that
        filters by itself (SocketCAN in the kernel, hardware filters) python-can's
        `set_filters` is set too; on `virtual` and `udp_multicast` (python-can would
        filter in software, and its `recv(0)` returns None at the first frame it drops,
        which would end the drain early) the loop drops them right after the receive.
        Returns the number of IDs passed (0: unfiltered)."""
        ids = self.read_ids()
        if not ids:
            return 0
        if filters_in_interface(self.bus):
            self.bus.set_filters(id_filters(ids))
        self._accept = ids
        self.tap.admitted = ids
        self.filtered_ids = len(ids)
        return len(ids)

    def request_stop(self, reason: StopReason, message: str) -> None:
        """Ask the loop to stop at the next cycle (safe to call from a signal handler)."""
        if self._stop_request is None:
            self._stop_request = (reason, message)

    # --- the run ----------------------------------------------------------------------
    def run(self) -> LoopResult:
        # What stands if a BaseException (KeyboardInterrupt, SystemExit) escapes.
        stop = Stop(ControllerState.FAULT, StopReason.SIGNAL, "interrupted")
        try:
            self.gc.start()  # start-up is over: collect, freeze, young generations only
            stop = self._cycles()
        except LockstepTimeoutError as exc:
            stop = Stop(ControllerState.FAULT, StopReason.FEEDBACK_TIMEOUT, str(exc))
        except ReceiveFailedError as exc:
            stop = Stop(ControllerState.FAULT, StopReason.RECV_FAILED, str(exc))
        except can.CanError as exc:  # a send failed twice (TxTap)
            stop = Stop(ControllerState.FAULT, StopReason.SEND_FAILED, f"CAN: {exc}")
        except Exception as exc:  # a bug must still stop the robot
            message = f"exception in cycle {self._k}: {type(exc).__name__}: {exc}"
            stop = Stop(ControllerState.FAULT, StopReason.EXCEPTION, message)
        finally:
            self.gc.stop()
            stop_k = self._k
            self._shutdown(stop.state, stop.reason)
        wheel = None if stop.wheel is None else stop.wheel + 1
        self._event(stop.state.name, wheel, f"{stop.reason.name}: {stop.message}", stop_k)
        return LoopResult(
            self.state, stop.reason, stop.message, self.stats, self.series,
            self.events, self.events_dropped,
        )  # fmt: skip

    def _event(self, kind: str, wheel: int | None, reason: str, k: int | None = None) -> None:
        k = self._k if k is None else k
        if len(self.events) < MAX_EVENTS:
            self.events.append(Event(k, k * self.period_s, kind, wheel, reason))
        else:
            self.events_dropped += 1

    # --- one cycle at a time (what `run` does, for benchmarks and tests) ----------------
    def begin(self) -> None:
        """Enter ENABLING (a heartbeat is sent), read what waits, start the deadline grid.

        Real time: the frames queued since the bus was opened (the drives' feedback of
        the set-up's tens of milliseconds, hundreds of frames at 1 kHz) are read here, as
        the first cycle would read them, for at most BACKLOG_S, so that the first cycle on
        the grid is not several periods long. `run` calls it once; a caller stepping the
        loop itself calls it before the first `step`."""
        self._set_state(ControllerState.ENABLING)
        self._run_start_k = None
        self._prev_k = 0
        if not self.lockstep:
            give_up = time.monotonic() + BACKLOG_S
            while self._read() and time.monotonic() < give_up:
                pass
        self._deadline = time.monotonic()

    def restart_clock(self) -> None:
        """A fresh deadline grid, one period from now: the next `step` waits that long.

        For a caller that paused between steps; `run` never pauses, so never needs it."""
        self._deadline = time.monotonic() + self.period_s

    def step(self, paced: bool = True, phases_ns: list[int] | None = None) -> Stop | None:
        """One cycle, exactly as `run` runs it: the `Stop` that ends the run, or None.

        Waits for the cycle's deadline (real-time mode), drains and decodes the received
        frames (lockstep: first waits for the plant's answer to the last SYNC), then
        ENABLING → RUNNING, or in RUNNING the watchdogs, `ControlCycle.update`, the torque
        set-points and the time-series row; the SYNC, the heartbeat when due and the
        statistics end it. `paced=False` runs it back to back: no wait for a deadline and
        no deadline bookkeeping (no lateness, no overruns). With `phases_ns`, a RUNNING
        cycle appends six `time.perf_counter_ns()` stamps to it: before the drain, after
        it, after the update, after the set-points and row, after the SYNC and heartbeat
        (the end of the compute time), after the slack work (frame log, young GC). A returned
        `Stop` leaves the drives as they are: `run` (or the caller) shuts them down.
        Raises what `run` catches (CAN errors, a lockstep time-out, bugs)."""
        cyc, drv, dt = self.cycle, self.driver, self.period_s
        start = self._wait_for_cycle() if paced else time.monotonic()
        if phases_ns is not None:
            stamps = [time.perf_counter_ns()]
        self._read()
        if phases_ns is not None:
            stamps.append(time.perf_counter_ns())
        if self._stop_request is not None:
            return Stop(ControllerState.STOPPED, *self._stop_request)
        if cyc.estop_active:
            return Stop(ControllerState.ESTOP, StopReason.ESTOP, "E-stop frame received")
        if self._run_start_k is None:  # ENABLING
            self._resumed_s = None  # no torque yet: the feedback checks decide below
            if drv.ready():
                self._run_start_k = self._prev_k = self._k
                self._set_state(ControllerState.RUNNING)
            elif self._k * dt > self.cfg.drives.enable_timeout_s:
                message = f"drives not enabled within {self.cfg.drives.enable_timeout_s:g} s: "
                return Stop(
                    ControllerState.FAULT,
                    StopReason.DRIVE_FAULT,
                    message + self._wheel_report(),
                )
            else:
                drv.enable()
                cyc.hold()
        running = self._run_start_k is not None
        if running:
            if self._resumed_s is not None:  # after a stall: fresh feedback first
                fault = self._revalidate()
                if fault is not None:
                    return fault
                if self._resumed_s is not None:
                    self._event("held", None, "zero torque: no fresh feedback since the stall")
                    drv.write((0.0, 0.0, 0.0, 0.0), True)
                    cyc.hold()
                    self._end_cycle(start, paced)
                    return None
            fault = self._check_feedback(self._k * dt if self.lockstep else time.monotonic())
            if fault is not None:
                return fault
            t = (self._k - self._run_start_k) * dt
            if t > self.duration_s - 0.5 * dt:  # t in [0, duration)
                return Stop(ControllerState.STOPPED, StopReason.NONE, "trajectory completed")
            m, out = cyc.update(t, max(1, self._k - self._prev_k) * dt)
            self._prev_k = self._k
            if not all(map(math.isfinite, (*out.tau, m.x, m.y, m.phi, *m.eta))):
                message = f"non-finite measurement or torque at t = {t:.3f} s"
                return Stop(ControllerState.FAULT, StopReason.NON_FINITE, message)
            fault = self._check_following(out, t)
            if fault is not None:
                return fault
            if not self.lockstep:  # the feedback as old as it is when the torque goes out
                fault = self._check_ages(time.monotonic())
                if fault is not None:
                    return fault
            if phases_ns is not None:
                stamps.append(time.perf_counter_ns())
            drv.write(out.tau, True)
            self.series.append(t, m, out)
            if phases_ns is not None:
                stamps.append(time.perf_counter_ns())
        self._end_cycle(start, paced, stamps if running and phases_ns is not None else None)
        if running and phases_ns is not None:
            stamps.append(time.perf_counter_ns())
            phases_ns.extend(stamps)
        return None

    def _cycles(self) -> Stop:
        self.begin()
        while True:
            stop = self.step()
            if stop is not None:
                return stop

    def _wait_for_cycle(self) -> float:
        """Real-time: sleep to the deadline; lockstep: nothing to wait for here."""
        if self.lockstep:
            return time.monotonic()
        remaining = self._deadline - time.monotonic()
        if remaining > SPIN_S:
            time.sleep(remaining - SPIN_S)
        while time.monotonic() < self._deadline:
            pass
        start = time.monotonic()
        self._late(start - self._deadline)
        return start

    def _late(self, late_s: float, record: bool = True) -> None:
        """Lateness of a cycle: recorded; beyond the feedback timeout it is a stall, and
        the next RUNNING cycle faults rather than send torque computed across it."""
        if record:
            self.stats.lateness_s.append(late_s)
        self.stats.max_stall_s = max(self.stats.max_stall_s, late_s)
        if late_s > self.cfg.drives.feedback_timeout_s:
            self._resumed_s = time.monotonic()
            self.stats.stalls += 1
            self._event("stall", None, f"loop {late_s * 1e3:.0f} ms late: torque held")

    def _revalidate(self) -> Stop | None:
        """After a stall: no torque until every wheel's feedback arrived after the loop
        resumed (`_resumed_s` cleared); FAULT if that takes the feedback timeout."""
        resumed, limit = self._resumed_s, self.cfg.drives.feedback_timeout_s
        assert resumed is not None
        wheels = self.driver.wheels
        if all(w.received_s is not None and w.received_s >= resumed for w in wheels):
            self._resumed_s = None
            seen = self.cycle.loc_received_s
            if seen is not None and seen < resumed:  # it waited in the queue: no pose now
                self.cycle.forget_localization()
                self._event("revalidated", None, REVALIDATED_LOC_DROPPED)
            else:
                self._event("revalidated", None, "fresh feedback from every wheel")
            return None
        waited = time.monotonic() - resumed
        if waited > limit:
            stale = next(
                i for i, w in enumerate(wheels) if w.received_s is None or w.received_s < resumed
            )
            message = (
                f"{self._wheel(stale)}: no fresh feedback {waited * 1e3:.1f} ms after a stall "
                f"(limit {limit * 1e3:g} ms)"
            )
            return _fault(StopReason.FEEDBACK_TIMEOUT, message, stale)
        return None

    def _read(self) -> bool:
        """Drain the receive queue; in lockstep, first wait for the plant's full answer.
        True if MAX_DRAIN frames were read (more may wait)."""
        now = self._k * self.period_s if self.lockstep else time.monotonic()
        # python-can stamps frames on the wall clock (virtual: at send; udp_multicast,
        # socketcan: the kernel's receive time): mapped onto the loop's monotonic clock.
        self._wall_to_mono = 0.0 if self.lockstep else now - time.time()
        if self.lockstep and self._k > 0:
            want = self._k & 0xF
            give_up = time.monotonic() + self.lockstep_timeout_s
            while not self._answered(want):
                remaining = give_up - time.monotonic()
                if remaining <= 0 or self._stop_request is not None:
                    if self._stop_request is not None:
                        return False
                    raise LockstepTimeoutError(
                        f"lockstep: no answer to SYNC {self._k - 1} within "
                        f"{self.lockstep_timeout_s:g} s: missing {self._missing(want)}"
                    )
                msg = self._recv(min(remaining, 0.05))
                if msg is not None and msg is not _DISCARDED:
                    self._drain(now, msg)  # this frame, then what else is queued
        return self._drain(now)

    def _drain(self, now: float, msg: can.Message | None = None) -> bool:
        """`msg` (a frame already received) and the frames queued, MAX_DRAIN at most,
        without waiting: each of the IDs read (all but our own without `filter_bus`) not
        an echo of ours (`TxTap.is_echo`), logged, counted and handed to
        `ControlCycle.read` with its arrival time. True if MAX_DRAIN frames were read.
        The real-time cycle's hot path: the receive and the per-frame steps are written
        out in the loop (a call less per frame each)."""
        bus_recv, read, own, accept = self.bus.recv, self.cycle.read, self._own_ids, self._accept
        tap, log = self.tap, self.log
        unechoed = tap.unechoed  # empty (the case with `filter_bus`): no echo to look for
        shift = None if self.lockstep else self._wall_to_mono
        n = 0
        try:
            for _ in range(MAX_DRAIN):
                if msg is None:
                    try:
                        msg = bus_recv(0.0)
                    except can.CanError as exc:
                        self._recv_failed(exc)
                        continue
                    if msg is None:
                        return False
                    if self._recv_errors_in_row:
                        self._recv_errors_in_row = 0
                frame, msg = msg, None
                if accept is None:
                    if frame.arbitration_id in own:
                        continue
                elif frame.arbitration_id not in accept or frame.is_extended_id:
                    continue
                if unechoed and tap.is_echo(frame):
                    continue
                n += 1
                if log is not None:
                    log.rx(frame)
                if shift is not None and frame.timestamp > 0:  # its arrival, never the future
                    arrived = frame.timestamp + shift
                    read(frame, arrived if arrived < now else now)
                else:
                    read(frame, now)
            return True
        finally:
            self.stats.frames_in += n

    def _recv(self, timeout: float) -> can.Message | None:
        """One receive; a receive error (a datagram that is no frame, a driver hiccup) is
        a discarded frame, counted; `safety.max_bad_frames` in a row: the bus is gone."""
        try:
            msg = self.bus.recv(timeout)
        except can.CanError as exc:
            return self._recv_failed(exc)
        if msg is not None:
            self._recv_errors_in_row = 0
        return msg

    def _recv_failed(self, exc: can.CanError) -> can.Message:
        """A receive that raised: counted, an event; `safety.max_bad_frames` in a row raise
        `ReceiveFailedError`. Returns `_DISCARDED`."""
        self.stats.recv_errors += 1
        self._recv_errors_in_row += 1
        self._event("discarded", None, f"receive error: {exc}")
        if self._recv_errors_in_row >= self.cfg.safety.max_bad_frames:
            raise ReceiveFailedError(
                f"CAN receive failed {self._recv_errors_in_row} times in a row: {exc}"
            ) from None
        return _DISCARDED

    def _answered(self, want: int) -> bool:
        """The plant's answer to the last SYNC is complete (or marked complete: SimStep)."""
        if self.cycle.sim_step == (self._k - 1) & 0xFFFF:
            return True
        loc_ok = self.cycle.loc_counter == want
        return loc_ok and all(w.counter == want for w in self.driver.wheels)

    def _missing(self, want: int) -> str:
        names = [
            f"{self._wheel(i)} feedback"
            for i, w in enumerate(self.driver.wheels)
            if w.counter != want
        ]
        if self.cycle.loc_counter != want:
            names.append("SSMP_LocPose/SSMP_LocVelocity")
        return ", ".join(names) + f" (counter {want})"

    def _check_feedback(self, now: float) -> Stop | None:
        """The watchdogs of a RUNNING cycle; the first that trips, or None: a drive fault
        (any wheel), then per wheel its feedback's age, stuck counter and bad frames in a
        row, then the localization's stuck counter, implausible samples and age."""
        driver, safety = self.driver, self.cfg.safety
        rejections = driver.rejections
        if rejections:
            for wheel, why in rejections:
                self._event("discarded", wheel + 1, why)
            rejections.clear()
        f = driver.first_fault()
        if f is not None:
            return _fault(StopReason.DRIVE_FAULT, f"{self._wheel(f.wheel)}: {f.reason}", f.wheel)
        limit = self._feedback_timeout_s
        oldest = now
        for i, w in enumerate(driver.wheels):
            seen = w.received_s
            if seen is None or now - seen > limit:
                return self._feedback_timeout(i, now)
            if w.stale_in_row >= safety.max_stale_frames:
                message = f"{self._wheel(i)}: feedback counter stuck at {w.counter}"
                return _fault(
                    StopReason.FEEDBACK_TIMEOUT, f"{message} for {w.stale_in_row} frames", i
                )
            if w.bad_in_row >= safety.max_bad_frames:
                message = f"{self._wheel(i)}: {w.bad_in_row} bad feedback frames in a row"
                return _fault(StopReason.BAD_FRAMES, message, i)
            if seen < oldest:
                oldest = seen
        cyc = self.cycle
        if cyc.loc_stale_in_row >= safety.max_stale_frames:
            message = f"localization counter stuck for {cyc.loc_stale_in_row} samples"
            return _fault(StopReason.LOCALIZATION_LOST, message)
        if cyc.loc_bad_in_row >= safety.max_bad_frames:
            message = f"{cyc.loc_bad_in_row} implausible localization samples in a row"
            return _fault(StopReason.LOCALIZATION_LOST, message)
        return self._check_localization_age(now, now - oldest)

    def _check_ages(self, now: float) -> Stop | None:
        """`_check_feedback` again later in the same cycle, with no frame read since: only
        the ages can have changed (a wheel's feedback, then the localization's), so only
        they are checked, in the same order."""
        limit = self._feedback_timeout_s
        oldest = now
        for i, w in enumerate(self.driver.wheels):
            seen = w.received_s
            if seen is None or now - seen > limit:
                return self._feedback_timeout(i, now)
            if seen < oldest:
                oldest = seen
        return self._check_localization_age(now, now - oldest)

    def _feedback_timeout(self, wheel: int, now: float) -> Stop:
        seen, limit = self.driver.wheels[wheel].received_s, self._feedback_timeout_s
        age = "never" if seen is None else f"{(now - seen) * 1e3:.1f} ms ago"
        message = f"{self._wheel(wheel)}: last feedback {age} (limit {limit * 1e3:g} ms)"
        return _fault(StopReason.FEEDBACK_TIMEOUT, message, wheel)

    def _check_localization_age(self, now: float, feedback_age_s: float) -> Stop | None:
        """The last watchdog of either check: the localization's age; if it passes, the
        oldest wheel feedback's age (`feedback_age_s`) goes to the statistics."""
        seen = self.cycle.loc_received_s
        if seen is not None and now - seen > self._localization_timeout_s:
            message = f"localization lost: last sample {(now - seen) * 1e3:.0f} ms ago"
            return _fault(StopReason.LOCALIZATION_LOST, message)
        if feedback_age_s > self.stats.max_feedback_age_s:
            self.stats.max_feedback_age_s = feedback_age_s
        return None

    def _check_following(self, out, t: float) -> Stop | None:
        """The following-error window: the tracking error may exceed the error of the
        first RUNNING cycle by `safety.following_error_m` (position) and
        `safety.following_error_rad` (heading) at most; past that the robot is not
        following its reference (torque-limited, blocked, slipping): FAULT."""
        e = out.error
        e_pos, e_phi = math.hypot(e.e_x, e.e_y), abs(e.e_phi)
        if self._following_start is None:
            self._following_start = (e_pos, e_phi)
        pos0, phi0 = self._following_start
        safety = self.cfg.safety
        if e_pos > pos0 + safety.following_error_m:
            message = (
                f"following error: position error {e_pos:.3f} m at t = {t:.3f} s, beyond "
                f"{pos0:.3f} m at the start + {safety.following_error_m:g} m"
            )
            return _fault(StopReason.FOLLOWING_ERROR, message)
        if e_phi > phi0 + safety.following_error_rad:
            message = (
                f"following error: heading error {e_phi:.3f} rad at t = {t:.3f} s, beyond "
                f"{phi0:.3f} rad at the start + {safety.following_error_rad:g} rad"
            )
            return _fault(StopReason.FOLLOWING_ERROR, message)
        return None

    def _wheel(self, i: int) -> str:
        d = self.cfg.drives
        if d.driver == "generic" and d.frame_set != "classic":  # a dual-axis drive per side
            return f"wheel {i + 1} ({'left' if i < 2 else 'right'} drive)"
        return f"wheel {i + 1} (node {d.node_ids[i]})"

    def _wheel_report(self) -> str:
        parts = []
        for i, w in enumerate(self.driver.wheels):
            parts.append(f"{self._wheel(i)} {w.fault or w.state}")
        return ", ".join(parts)

    def _end_cycle(self, start: float, paced: bool = True, stamps: list[int] | None = None) -> None:
        """SYNC, heartbeat, statistics, next deadline; then, in the slack, the frame log's
        and the streamed time series' formatting and the young GC generations (`stamps`:
        the end of the compute time).

        The SYNC carries the cycle index on the deadline grid (skipped deadlines count),
        so a log says which instant each cycle computed for, in either mode."""
        sync = self._sync_msg
        sync.data = self._encode_sync(self._k & 0xFFFF)
        self.tap.send(sync)
        self._heartbeat_due -= 1
        if self._heartbeat_due <= 0:
            self._heartbeat()
        end = time.monotonic()
        if stamps is not None:
            stamps.append(time.perf_counter_ns())
        if self.log is not None:
            self.log.write_cycle(end)  # in the slack: after the compute time is taken
        if self._series_slack is not None:  # StreamedSeries: format the row
            self._series_slack()
        self.gc.slack()
        self.stats.cycles += 1
        self.stats.frames_out = self.tap.sent
        self._k += 1
        if self.lockstep:
            return
        self.stats.compute_s.append(end - start)
        if not paced:
            return
        self._deadline += self.period_s
        if end - start > self.cfg.drives.feedback_timeout_s:
            self._late(end - start, record=False)  # a stall within the cycle's own work
        late = end - self._deadline
        if late > 0:
            missed = math.floor(late / self.period_s) + 1
            self.stats.overruns += missed
            self._deadline += missed * self.period_s
            self._k += missed

    def _heartbeat(self, reason: StopReason = StopReason.NONE) -> None:
        self._heartbeat_due = max(1, round(self.cfg.controller.rate_hz / HEARTBEAT_HZ))
        msg = self._heartbeat_msg  # as `SsmpProtocol.encode_heartbeat` builds it
        msg.data = self._encode_heartbeat(self.state, self._heartbeat_counter & 0xF, reason)
        self.tap.send(msg)
        self._heartbeat_counter = (self._heartbeat_counter + 1) & 0xF

    def _set_state(self, state: ControllerState, reason: StopReason = StopReason.NONE) -> None:
        self.state = state
        self._heartbeat(reason)

    def _shutdown(self, final: ControllerState, reason: StopReason) -> None:
        """Zero torque and disable, one attempt per period, until STOP_CYCLES attempts got
        out whole; then the final state and one more disable, until that got out too.

        On a failing bus every frame is still tried (`TxTap.tolerant`) and the attempts go
        on for `drives.stop_retry_s` at most (loop time: cycles · period, also in
        lockstep); `self.shutdown` says what got out, and when."""
        self.cycle.hold()
        tap, period = self.tap, self.period_s
        bound_s = self.cfg.drives.stop_retry_s
        tap.tolerant, tap.last_sent = True, {}
        sent0, failed0 = tap.sent, tap.failed
        attempts = clean = 0
        disabled_after_s: float | None = None
        complete = False
        stopping_out = False  # the STOPPING heartbeat got out (retried until it does)
        while True:
            failed = tap.failed
            last = clean >= STOP_CYCLES
            if not stopping_out and not last:
                self._set_state(ControllerState.STOPPING, reason)
                stopping_out = tap.failed == failed
            if last:
                self._set_state(final, reason)
            self.driver.disable()
            if not last:
                self._stop_sync()
            attempts += 1
            elapsed_s = attempts * period
            if tap.failed == failed:
                if disabled_after_s is None:
                    disabled_after_s = elapsed_s - period  # this attempt's start
                if last:
                    complete = True
                    break
                clean += 1
            elif tap.last_error is not None and tap.last_error not in self.shutdown_errors:
                self.shutdown_errors.append(tap.last_error)
            if elapsed_s >= bound_s:
                break
            if last and not self.lockstep:
                time.sleep(period)  # (the other attempts are paced by `_stop_sync`)
        tap.tolerant = False
        self.state = final
        self.stats.frames_out = tap.sent
        self.shutdown = {
            "complete": complete,  # every stop frame, the final heartbeat included, got out
            "attempts": attempts,  # one per control period
            "frames_sent": tap.sent - sent0,
            "frames_failed": tap.failed - failed0,
            "drives_disabled_after_s": disabled_after_s,  # first attempt that got out whole
            "retry_bound_s": bound_s,
            "last_frames": {
                f"0x{i:03X}": bytes(m.data).hex() for i, m in sorted(tap.last_sent.items())
            },
        }

    def _stop_sync(self) -> None:
        self.tap.send(self.protocol.encode_sync(self._k))
        self._k += 1
        if not self.lockstep:
            time.sleep(self.period_s)
