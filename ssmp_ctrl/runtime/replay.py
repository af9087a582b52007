"""Logs back: onto a bus with their original timing, or offline through the controller.

`check` recomputes every RUNNING cycle of a log from the frames the controller read
in it (cycles are delimited by the controller's SYNC frames, whose index gives the
cycle's instant; the controller's frames are known by their IDs, so a `candump -L`
recording, which has no direction, works too) and compares the torques, quantised as
on the bus, with the logged ones: a lockstep log must reproduce exactly.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can

from ssmp_ctrl.core.record import TimeSeries
from ssmp_ctrl.core.trajectory import TrajectoryError, make_trajectory
from ssmp_ctrl.errors import InputError
from ssmp_ctrl.params import Config, config_from_dict
from ssmp_ctrl.protocol.frames import ControllerState, Heartbeat, SsmpProtocol, Sync, protocol_for
from ssmp_ctrl.runtime.cycle import ControlCycle
from ssmp_ctrl.runtime.loop import REVALIDATED_LOC_DROPPED
from ssmp_ctrl.runtime.session import RunSpec, make_driver


class LogError(InputError):
    """A log that cannot be read; the message is one line."""


MAX_TIMESTAMP_S = 1e11  # (the year 5138): beyond, or not finite, a log is corrupt
MAX_LOG_BYTES = 2 * 1024**3  # a frame log of days; larger is refused before reading


def read_log(path: Path) -> Iterator[can.Message]:
    """python-can's `LogReader` (format by suffix), with one-line errors; no frame at all
    is an error too."""
    if not path.is_file():
        raise LogError(f"{path}: no such file")
    if path.stat().st_size > MAX_LOG_BYTES:
        raise LogError(f"{path}: larger than {MAX_LOG_BYTES / 1024**3:g} GiB")
    n = 0
    try:
        for msg in can.LogReader(str(path)):
            n += 1
            if not 0.0 <= msg.timestamp < MAX_TIMESTAMP_S:
                raise LogError(f"{path}: frame {n}: timestamp {msg.timestamp!r} out of range")
            yield msg
    except LogError:
        raise
    except Exception as exc:  # each python-can reader has errors of its own (BLFParseError…)
        raise LogError(f"{path}: not a readable CAN log: {type(exc).__name__}: {exc}") from None
    if n == 0:
        raise LogError(f"{path}: no CAN frames in it (wrong format for its suffix?)")


def play(path: Path, bus: can.BusABC, speed: float = 1.0) -> int:
    """Send every frame of the log onto `bus`, keeping its original gaps (scaled by 1/speed)."""

    def scaled(msgs: Iterable[can.Message]) -> Iterator[can.Message]:
        for m in msgs:
            m.timestamp /= speed
            yield m

    n = 0
    for msg in can.MessageSync(scaled(read_log(path)), timestamps=True, skip=3600.0):
        bus.send(msg)
        n += 1
    return n


def enabling_frames(path: Path, cfg: Config) -> int:
    """How many frames of the log enable a drive (the driver's enabled set-points)."""
    protocol = protocol_for(cfg)
    driver = make_driver(cfg, _NoBus(), protocol)
    return sum(bool(driver.setpoints(msg)) for msg in read_log(path))


def stop_drives(cfg: Config, bus: can.BusABC) -> bool:
    """The driver's disable frames, STOP_CYCLES times, one attempt per control period,
    retried on send errors for `drives.stop_retry_s`; True once all got out."""
    from ssmp_ctrl.runtime.loop import STOP_CYCLES

    protocol = protocol_for(cfg)
    driver = make_driver(cfg, _Tolerant(bus), protocol)
    sender: _Tolerant = driver.bus  # type: ignore[assignment]
    period = 1.0 / cfg.controller.rate_hz
    clean = attempts = 0
    while clean < STOP_CYCLES and attempts * period < cfg.drives.stop_retry_s:
        failed = sender.failed
        driver.disable()
        attempts += 1
        clean += sender.failed == failed
        time.sleep(period)
    return clean >= STOP_CYCLES


class _Tolerant:
    """A sender that counts failed sends instead of raising (the stop path)."""

    def __init__(self, bus: can.BusABC):
        self.target = bus
        self.failed = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self.target.send(msg, timeout)
        except can.CanError:
            self.failed += 1


@dataclass
class CheckResult:
    cycles: int = 0
    max_diff_Nm: float = 0.0
    first_diff_cycle: int | None = None  # index among RUNNING cycles
    per_cycle_diff_Nm: list[float] = field(default_factory=list)
    series: TimeSeries | None = None  # the recomputed run, for `ssmp plot`
    problems: list[str] = field(default_factory=list)  # frames other than torques, cycles
    problems_total: int = 0

    @property
    def exact(self) -> bool:
        return self.cycles > 0 and self.max_diff_Nm == 0.0 and not self.problems_total


def load_run_info(info_path: Path) -> tuple[Config, RunSpec]:
    """run.json of a run (written beside its outputs): its config and spec."""
    try:
        info = json.loads(info_path.read_text())
        pose = info["spec"]["initial_pose"]
        spec = RunSpec(**{**info["spec"], "initial_pose": None if pose is None else tuple(pose)})
        config = info["config"]
        if not isinstance(config, dict):
            raise TypeError("config is not a table")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        what = f"no {exc}" if isinstance(exc, KeyError) else str(exc)
        raise LogError(f"{info_path}: needed beside the log to recompute it: {what}") from None
    return config_from_dict(config, str(info_path)), spec


def load_summary(path: Path) -> dict | None:
    """summary.json beside a log (its events and overruns, for `check`), or None."""
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) else None


MAX_PROBLEMS = 20  # listed in a CheckResult; more are counted


def check(path: Path, cfg: Config, spec: RunSpec, summary: dict | None = None) -> CheckResult:
    """Recompute each RUNNING cycle of the log; compare with the logged torque frames,
    and check every other frame the controller sent.

    Besides the torques: no enabled set-point with torque before RUNNING nor any after
    the stop (STOPPING heartbeat), the stop frames (the driver's disable frames) after
    the run, every RUNNING cycle with its four set-points, and no cycle missing (a gap in
    the SYNC indices: none in lockstep; in real time as many as the run's overruns, when
    its `summary` is given). `summary` (summary.json's) also gives the cycles a
    real-time run held at zero torque after a stall, and where it dropped a stale
    localization sample: they are replayed as such."""
    events = (summary or {}).get("events") or []
    held = {e.get("cycle") for e in events if e.get("kind") == "held"}
    dropped = {
        e.get("cycle")
        for e in events
        if e.get("kind") == "revalidated" and e.get("reason") == REVALIDATED_LOC_DROPPED
    }
    overruns = ((summary or {}).get("loop") or {}).get("overruns")
    protocol = protocol_for(cfg)
    driver = make_driver(cfg, _NoBus(), protocol)
    stop_frames = _disable_frames(cfg, protocol)
    stop_ids = set(stop_frames)
    feed = None
    if spec.reference:  # a live run: its applied updates, re-applied at the same cycles
        from ssmp_ctrl.runtime.live_source import LiveFeed, ScriptedSource, read_updates
        from ssmp_ctrl.runtime.session import live_trajectory

        updates_path = path.parent / "references.jsonl"
        try:
            updates = read_updates(updates_path)
        except (OSError, ValueError, KeyError) as exc:
            raise LogError(f"{updates_path}: needed to recompute a live run: {exc}") from None
        trajectory = live_trajectory(cfg, spec.initial_pose or (0.0, 0.0, 0.0))
        feed = LiveFeed(ScriptedSource(updates), trajectory)
    else:
        try:
            trajectory = make_trajectory(spec.trajectory, spec.trajectory_file)
        except TrajectoryError as exc:
            raise LogError(str(exc)) from None
    cycle = ControlCycle(
        cfg, protocol, driver, trajectory, spec.initial_pose, feed, anchor=spec.anchor
    )
    dt = 1.0 / cfg.controller.rate_hz
    result = CheckResult(series=TimeSeries(cfg.platform.r))
    phase = INIT
    k0 = k_prev = k = None
    skipped = 0  # SYNC indices skipped up to the stop
    stop_synced = False  # the first SYNC after the stop was seen
    stop_seen: set[int] = set()  # IDs of the disable frames seen after the stop
    rx: list[can.Message] = []
    logged: dict[int, float] = {}

    def problem(text: str) -> None:
        result.problems_total += 1
        if len(result.problems) < MAX_PROBLEMS:
            result.problems.append(text)

    for msg in read_log(path):
        # The controller's own frames are told by their IDs, not by the direction flag:
        # a `candump -L` recording marks every frame as received.
        setpoints = driver.setpoints(msg)
        if phase == STOPPED and msg.arbitration_id in stop_ids:
            if bytes(msg.data) in stop_frames[msg.arbitration_id]:
                stop_seen.add(msg.arbitration_id)
            else:
                problem(
                    f"after cycle {k}: 0x{msg.arbitration_id:03X}#{bytes(msg.data).hex()} "
                    "after the stop is not a disable frame"
                )
        for wheel, tau in setpoints:
            if phase == STOPPED:
                problem(f"after cycle {k}: wheel {wheel + 1} enabled after the stop")
            elif phase != RUNNING and tau != 0.0:
                problem(f"after cycle {k}: wheel {wheel + 1} torque {tau:g} N·m before RUNNING")
            logged[wheel] = tau
        if setpoints:
            continue
        try:
            frame = protocol.decode(msg)
        except ValueError:
            frame = None
        if isinstance(frame, Heartbeat):
            state = frame.state
            if state == ControllerState.RUNNING and phase != STOPPED:
                phase = RUNNING
            elif state == ControllerState.ENABLING and phase == INIT:
                phase = ENABLING
            elif state in STOP_STATES:
                phase = STOPPED
        elif isinstance(frame, Sync):
            if k is not None and not stop_synced:  # the stop path's own SYNCs may fail
                gap = ((frame.cycle - k) & 0xFFFF) - 1
                stop_synced = phase == STOPPED
                if gap > 0:
                    skipped += gap
                    if spec.lockstep:
                        problem(f"cycle(s) {k + 1}–{k + gap} missing (a lockstep run skips none)")
            k = frame.cycle if k is None else k + ((frame.cycle - k) & 0xFFFF)
            for m in rx:
                cycle.read(m, (k or 0) * dt)
            rx.clear()
            if phase == RUNNING and len(logged) != 4:
                missing = ", ".join(str(w + 1) for w in range(4) if w not in logged)
                problem(f"cycle {k}: RUNNING without the set-points of wheel(s) {missing}")
            if phase == RUNNING and len(logged) == 4 and k in held:
                cycle.hold()  # the loop sent zero torque without computing
                diff = max(abs(v) for v in logged.values())
                result.max_diff_Nm = max(result.max_diff_Nm, diff)
            elif phase == RUNNING and len(logged) == 4:
                if k in dropped:
                    cycle.forget_localization()
                k0 = k if k0 is None else k0
                t = (k - k0) * dt
                m, out = cycle.update(t, max(1, k - (k_prev or k)) * dt)
                result.series.append(t, m, out)
                k_prev = k
                recomputed = [driver.quantised(w, out.tau[w]) for w in range(4)]
                diff = max(abs(recomputed[w] - logged[w]) for w in range(4))
                result.per_cycle_diff_Nm.append(diff)
                if diff > 0 and result.first_diff_cycle is None:
                    result.first_diff_cycle = result.cycles
                result.max_diff_Nm = max(result.max_diff_Nm, diff)
                result.cycles += 1
            else:
                cycle.hold()
            logged.clear()
        elif msg.is_rx:
            rx.append(msg)
    if phase != STOPPED:
        problem("the log ends without the controller's stop (no STOPPING heartbeat)")
    elif stop_ids - stop_seen:
        ids = ", ".join(f"0x{i:03X}" for i in sorted(stop_ids - stop_seen))
        problem(f"no stop frames after the run: nothing sent on {ids}")
    if not spec.lockstep and overruns is not None and skipped != overruns:
        problem(f"{skipped} cycles skipped in the log, {overruns} overruns in summary.json")
    return result


INIT, ENABLING, RUNNING, STOPPED = "init", "enabling", "running", "stopped"
STOP_STATES = frozenset(
    {
        ControllerState.STOPPING,
        ControllerState.STOPPED,
        ControllerState.FAULT,
        ControllerState.ESTOP,
    }
)


def _disable_frames(cfg: Config, protocol: SsmpProtocol) -> dict[int, set[bytes]]:
    """ID -> every payload the driver sends to disable the drives (16 calls: each value
    of a rolling counter)."""
    rec = _Recorder()
    driver = make_driver(cfg, rec, protocol)
    for _ in range(16):
        driver.disable()
    frames: dict[int, set[bytes]] = {}
    for m in rec.sent:
        frames.setdefault(m.arbitration_id, set()).add(bytes(m.data))
    return frames


class _Recorder:
    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        # a copy: a driver may reuse its message objects (the generic one does)
        self.sent.append(
            can.Message(
                arbitration_id=msg.arbitration_id,
                data=bytes(msg.data),
                is_extended_id=msg.is_extended_id,
            )
        )


class _NoBus:
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass
