"""The fault matrix: every fault of `hil_sim.faults` in a lockstep SIL run, measured.

``ssmp faults --out docs`` (``make faults``) runs each
row of `ROWS` (controller and plant in this process on a `virtual` bus of their own,
lockstep, the paper's circle from the CLI's default start), reads back the frame log
and writes ``docs/faults.md``: the spec, what the controller did (final state, stop
reason, wheel), and the detection latency in cycles and ms.

Latency, lockstep: from the first controller cycle whose input the fault touched (the
injector records it: the answer to SYNC c is read in cycle c + 1) to the cycle in which
the controller sent its first zero-torque/disable frames (the SYNC following the
STOPPING heartbeat in the log carries that cycle's index); ms = cycles · dt. The plant
killed with SIGKILL is measured in real time over udp_multicast (plant in a child
process): from the last feedback frame received to the first disable frame, in cycles
(SYNC indices) and in ms (log timestamps).
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import tempfile
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import can

from drivers.base import MotorDriver
from hil_sim.faults import (
    KINDS,
    FaultInjector,
    FaultRecord,
    parse_faults,
    wrap_controller_bus,
)
from hil_sim.inprocess import LockstepBus, attach_plant
from hil_sim.node import MAX_RECV_ERRORS_IN_ROW, spawn_plant
from ssmp_ctrl.core.trajectory import make_trajectory, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import (
    ControllerState,
    FrameError,
    Heartbeat,
    SsmpProtocol,
    Sync,
    TorqueCommand,
    WheelFeedback,
    protocol_for,
)
from ssmp_ctrl.reports import controller_death
from ssmp_ctrl.runtime.bus import UDP_GROUP
from ssmp_ctrl.runtime.cycle import Inject
from ssmp_ctrl.runtime.session import RunSpec, exit_code, run_controller

START_S = 0.5  # every fault starts here (the drives are enabled after a few cycles)


@dataclass(frozen=True)
class Row:
    """One fault of the matrix and the reaction documented for it."""

    name: str
    specs: tuple[str, ...]  # --fault specs; empty for the in-process-only rows
    how: str  # how it is injected, when not by a spec alone
    reaction: str  # what the controller does
    state: str  # expected final state
    reason: str  # expected stop reason
    wheel: int | None  # expected wheel (1–4) of the final event
    bound_cycles: int | None  # documented latency bound; None: none (or no stop expected)
    duration_s: float = 1.0
    nan_at_s: float | None = None  # in-process: a wheel speed set to NaN from this time
    kill_at_s: float | None = None  # real time over udp: the plant process SIGKILLed
    gap: bool = False  # a fault the controller does not detect (documented as such)
    torque_limit_Nm: float | None = None  # controller.torque_limit_Nm for this run


def _rows(cfg: Config) -> list[Row]:
    dt, s = 1.0 / cfg.controller.rate_hz, cfg.safety
    timeout_c = math.ceil(cfg.drives.feedback_timeout_s / dt - 1e-9)
    loc_c = math.ceil(s.localization_timeout_s / dt - 1e-9)
    stale_c, bad_c = s.max_stale_frames - 1, s.max_bad_frames - 1
    at = f"@{START_S:g}"
    ok = ("STOPPED", "NONE", None, None)
    fb_timeout = ("FAULT", "FEEDBACK_TIMEOUT")
    return [
        Row("none (reference)", (), "", "tracks; STOPPED at the trajectory's end", *ok),
        Row(
            "1 % random frame loss", (f"drop:0.01{at}",), "",
            "tolerated: a lost frame leaves that cycle on the previous speeds / odometry",
            *ok,
        ),
        Row(
            "one wheel's frames all dropped (node silent)", (f"silent:w2{at}",), "",
            "feedback older than drives.feedback_timeout_s → FAULT", *fb_timeout, 2,
            timeout_c,
        ),
        Row(
            "drop all of one wheel", (f"drop:1,w3{at}",), "", "as node silent", *fb_timeout,
            3, timeout_c,
        ),
        Row(
            "short delay (4 ms, all frames)", (f"delay:4{at}",), "",
            "tolerated: feedback 2 cycles old, counters advance", *ok,
        ),
        Row(
            "long delay (50 ms, one wheel)", (f"delay:50,w3{at}",), "",
            "no fresh feedback within drives.feedback_timeout_s → FAULT", *fb_timeout, 3,
            timeout_c,
        ),
        Row(
            "duplicates (every frame twice)", (f"duplicate{at}",), "",
            "tolerated: a repeated counter is one stale frame, reset by the next", *ok,
        ),
        Row(
            "reorder (pairs swapped)", (f"reorder{at}",), "",
            "tolerated: the cycle reads the whole answer before it computes", *ok,
        ),
        Row(
            "corrupt payload (1 bit flip, one wheel)", (f"corrupt:1,w1{at}",), "",
            "checksum fails → discarded and counted; safety.max_bad_frames in a row → "
            "FAULT", "FAULT", "BAD_FRAMES", 1, bad_c,
        ),
        Row(
            "wrong DLC (7 bytes, one wheel)", (f"dlc:7,w4{at}",), "",
            "DLC check fails → discarded; safety.max_bad_frames in a row → FAULT",
            "FAULT", "BAD_FRAMES", 4, bad_c,
        ),
        Row(
            "flood of unknown IDs (20 per frame)", (f"flood:20{at}",), "",
            "ignored and counted (frames_unknown); the loop reads on", *ok,
        ),
        Row(
            "flood of 29-bit IDs equal to ours", (f"flood:5,ext{at}",), "",
            "ignored (an extended ID is not ours)", *ok,
        ),
        Row(
            "frozen feedback (stale counter, one wheel)", (f"freeze:w4{at}",), "",
            "counter does not advance for safety.max_stale_frames frames → FAULT",
            *fb_timeout, 4, stale_c,
        ),
        Row(
            "out of range (WheelSpeed 32.767 rad/s, DBC maximum)", (f"range:w1{at}",), "",
            "beyond safety.max_wheel_speed_rad_s → discarded; max_bad_frames in a row → "
            "FAULT", "FAULT", "BAD_FRAMES", 1, bad_c,
        ),
        Row(
            "NaN in the computation", (), "in-process: wheel 1's speed set to NaN "
            "(no SSMP signal can carry NaN/inf: all are integers)",
            "non-finite measurement/torque → FAULT before any torque frame of that cycle",
            "FAULT", "NON_FINITE", None, 0, nan_at_s=START_S,
        ),
        Row(
            "drive fault bit (DriveState FAULT, OVERTEMP)", (f"drive-fault:w3,overtemp{at}",),
            "", "drive reports FAULT → FAULT in the same cycle", "FAULT", "DRIVE_FAULT", 3, 0,
        ),
        Row(
            "localization lost", (f"loc-lost{at}",), "",
            "on odometry for safety.localization_timeout_s, then FAULT", "FAULT",
            "LOCALIZATION_LOST", None, loc_c, duration_s=START_S + 1.0,
        ),
        Row(
            "localization frozen (stale pose, counter stuck)", (f"freeze:loc{at}",), "",
            "counter does not advance for safety.max_stale_frames samples → FAULT",
            "FAULT", "LOCALIZATION_LOST", None, stale_c,
        ),
        Row(
            "LocPose bit flip (no checksum in SSMP_LocPose)", (f"corrupt:1,0x200{at}",), "",
            "a sample beyond safety.max_pose_jump_m / max_heading_jump_rad of the estimate "
            "is discarded (smaller flips pass, bounded by those); max_bad_frames in a row → "
            "FAULT; no latency bound: a passing flip resets the count, so when it stops "
            "depends on which bits flip (the injector's seed)",
            "FAULT", "LOCALIZATION_LOST", None, None,
        ),
        Row(
            "plant bus: CanError on 1 % of sends", (f"bus-error:0.01{at}",), "",
            "tolerated: the plant counts send errors; the frames are lost", *ok,
        ),
        Row(
            "plant bus: CanError on every send", (f"bus-error:1{at}",), "",
            "no feedback → FAULT", *fb_timeout, 1, timeout_c,
        ),
        Row(
            "plant bus: CanError on recv", (f"bus-error:recv{at}",), "",
            "each failed receive is a discarded frame, counted; "
            f"{MAX_RECV_ERRORS_IN_ROW} in a row: the plant ends (bus gone); the controller's "
            "lockstep wait ends after 1 s → FAULT", *fb_timeout, None, 1,
        ),
        Row(
            "controller bus: one send fails", (f"ctrl-send-error:1{at}",), "",
            "retried within the cycle: tolerated", *ok,
        ),
        Row(
            "controller bus: send and its retry fail", (f"ctrl-send-error:2{at}",), "",
            "FAULT in that cycle; the shutdown frames go out once the bus takes them",
            "FAULT", "SEND_FAILED", None, 0,
        ),
        Row(
            "controller bus: one recv fails", (f"ctrl-recv-error:1{at}",), "",
            "a discarded frame, counted (summary.json loop.recv_errors): tolerated", *ok,
        ),
        Row(
            "controller bus: recv fails for good", (f"ctrl-recv-error{at}+10",), "",
            f"safety.max_bad_frames ({s.max_bad_frames}) failed receives in a row → FAULT "
            "in that cycle", "FAULT", "RECV_FAILED", None, 0,
        ),
        Row(
            "send outage during shutdown (50 ms)", (f"ctrl-send-error{at}+0.05",), "",
            "FAULT in the cycle it starts; the stop frames are retried once per period "
            f"for drives.stop_retry_s ({cfg.drives.stop_retry_s:g} s) and go out when the "
            "outage ends", "FAULT", "SEND_FAILED", None, round(0.05 / dt),
        ),
        Row(
            "E-stop frame", (f"estop{at}",), "",
            "latched: ESTOP in the cycle that reads it, exit code 3", "ESTOP", "ESTOP", None, 0,
        ),
        Row(
            "plant process killed (SIGKILL), real time over udp", (), "SIGKILL of the plant "
            f"process {START_S + 0.5:g} s into the run", "no feedback → FAULT within "
            "drives.feedback_timeout_s (+ the loop's lateness)", *fb_timeout, 1, timeout_c + 1,
            duration_s=3.0, kill_at_s=START_S + 0.5,
        ),
        Row(
            "torque limit below the turn's need (30 N·m; the circle needs ≈ 34)", (),
            "controller.torque_limit_Nm = 30, no time scaling", "the robot falls behind; "
            "tracking error beyond safety.following_error_m → FAULT, exit code 4; latency "
            "from the cycle that passed the window", "FAULT", "FOLLOWING_ERROR", None, 0,
            duration_s=8.0, torque_limit_Nm=30.0,
        ),
    ]  # fmt: skip


ROWS = _rows(Config())


# --- one run ---------------------------------------------------------------------------------
@dataclass
class LogFacts:
    """What the frame log shows of a run's end."""

    frames: int = 0
    stop_cycle: int | None = None  # cycle of the first zero-torque/disable frames
    stop_time_s: float | None = None  # its log timestamp
    last_feedback_cycle: int | None = None  # cycle that read the last valid feedback
    last_feedback_time_s: float | None = None
    ends_disabled: bool = False  # the last four torque frames: Enable 0, Torque 0
    nonfinite_torque: bool = False


@dataclass
class FaultRun:
    row: Row
    state: str
    reason: str
    message: str
    wheel: int | None
    exit_code: int
    summary: dict
    records: list[FaultRecord]
    log: LogFacts
    plant_error: str | None
    wall_s: float
    out: Path
    first_cycle: int | None = None  # first controller cycle the fault touched
    latency_cycles: int | None = None
    latency_ms: float | None = None
    events_cycle: int | None = None  # the final event's cycle as summary.json has it
    notes: list[str] = field(default_factory=list)


def run_row(row: Row, out: Path, cfg: Config | None = None) -> FaultRun:
    """Run one row; its outputs (frames.log, summary.json…) in `out`."""
    cfg = cfg or Config()
    if row.torque_limit_Nm is not None:
        ctl = dataclasses.replace(cfg.controller, torque_limit_Nm=row.torque_limit_Nm)
        cfg = dataclasses.replace(cfg, controller=ctl)
    if any(spec.startswith("flood") for spec in row.specs):
        # the loop's own handling of foreign frames, as on an interface without ID
        # filters: with them (bus.filter_ids, the default) the interface drops the flood
        cfg = dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, filter_ids=False))
    if row.kill_at_s is not None:
        return _run_killed(row, out, cfg)
    return _run_lockstep(row, out, cfg)


def _spec(duration_s: float, lockstep: bool) -> tuple[RunSpec, object]:
    traj = make_trajectory("circle")
    return RunSpec("circle", None, duration_s, offset_start(traj), lockstep), traj


def _run_lockstep(row: Row, out: Path, cfg: Config) -> FaultRun:
    specs = parse_faults(row.specs)
    spec, traj = _spec(row.duration_s, True)
    raw = LockstepBus(f"ssmp-faults-{uuid.uuid4().hex[:12]}")  # as `ssmp sil --lockstep`
    bus = wrap_controller_bus(raw, specs, cfg, True)
    t0 = time.perf_counter()
    plant = attach_plant(cfg, raw, spec.initial_pose, faults=specs)
    plant_error = None
    try:
        inject = nan_wheel_speed(row.nan_at_s, cfg.controller.rate_hz)
        result, summary = run_controller(cfg, bus, traj, spec, out, inject=inject)  # type: ignore[arg-type]
    finally:
        try:
            plant.stop(5.0)
        except Exception as exc:  # the plant's own end
            plant_error = f"{type(exc).__name__}: {exc}"
        raw.shutdown()
    wall = time.perf_counter() - t0
    records = []
    for b in (plant.node.bus, bus):
        if isinstance(b, FaultInjector):
            records += b.records
    run = _result(row, result, summary, records, out, plant_error, wall, cfg)
    firsts = [r.first_cycle for r in records if r.first_cycle is not None]
    if row.nan_at_s is not None:
        firsts.append(round(row.nan_at_s * cfg.controller.rate_hz))
    if row.torque_limit_Nm is not None and run.reason == "FOLLOWING_ERROR":
        firsts.append(run.events_cycle)  # the cycle whose error passed the window
    run.first_cycle = min(firsts) if firsts else None
    if run.first_cycle is not None and run.log.stop_cycle is not None and row.state != "STOPPED":
        run.latency_cycles = run.log.stop_cycle - run.first_cycle
        run.latency_ms = run.latency_cycles * 1e3 / cfg.controller.rate_hz
    return run


def _result(row, result, summary, records, out, plant_error, wall, cfg) -> FaultRun:
    final = [e for e in summary["events"] if e["kind"] != "discarded"]
    event = final[-1] if final else None
    facts = read_log_facts(out / "frames.log", protocol_for(cfg))
    return FaultRun(
        row, result.state.name, result.reason.name, result.message,
        event["wheel"] if event else None, exit_code(result), summary, records, facts,
        plant_error, wall, out, events_cycle=event["cycle"] if event else None,
    )  # fmt: skip


def nan_wheel_speed(at_s: float | None, rate_hz: float) -> Inject | None:
    """`ControlCycle`'s fault injection: from loop time `at_s` on (rounded to the cycle
    grid), wheel 1's speed is NaN when the cycle computes."""
    if at_s is None:
        return None
    k_at = round(at_s * rate_hz)

    def inject(driver: MotorDriver, read_s: float) -> None:
        if round(read_s * rate_hz) >= k_at:
            driver.wheels[0].speed_rad_s = math.nan

    return inject


def read_log_facts(path: Path, protocol: SsmpProtocol) -> LogFacts:
    """The cycle and time of the first disable after the STOPPING heartbeat, the last
    feedback, and whether the log ends with four zero-torque/disable frames."""
    facts = LogFacts()
    k: int | None = None
    stopping = False
    last_fb_time: float | None = None
    pending_fb = False
    torques: list[TorqueCommand] = []
    for msg in can.LogReader(str(path)):
        facts.frames += 1
        try:
            frame = protocol.decode(msg)
        except FrameError:
            continue
        if msg.is_rx:
            if isinstance(frame, WheelFeedback):
                last_fb_time, pending_fb = msg.timestamp, True
            continue
        if isinstance(frame, Sync):
            k = frame.cycle if k is None else k + ((frame.cycle - k) & 0xFFFF)
            if pending_fb and facts.stop_cycle is None:
                facts.last_feedback_cycle, facts.last_feedback_time_s = k, last_fb_time
                pending_fb = False
            if stopping and facts.stop_cycle is None:
                facts.stop_cycle = k
        elif isinstance(frame, Heartbeat) and frame.state == ControllerState.STOPPING:
            if not stopping:
                facts.stop_time_s = msg.timestamp
                if pending_fb:  # feedback read in the stopping cycle itself
                    facts.last_feedback_cycle = None if k is None else k + 1
                    facts.last_feedback_time_s = last_fb_time
                    pending_fb = False
            stopping = True
        elif isinstance(frame, TorqueCommand):
            torques.append(frame)
            facts.nonfinite_torque |= not math.isfinite(frame.torque_Nm)
    last = torques[-4:]
    facts.ends_disabled = (
        len(last) == 4
        and sorted(f.wheel for f in last) == [0, 1, 2, 3]
        and all(not f.enable and f.torque_Nm == 0.0 for f in last)
    )
    return facts


def _run_killed(row: Row, out: Path, cfg: Config) -> FaultRun:
    """Real time over udp_multicast; the plant child is SIGKILLed `kill_at_s` in."""
    spec, traj = _spec(row.duration_s, False)
    port = _free_udp_port()
    kwargs = {"interface": "udp_multicast", "channel": UDP_GROUP, "port": port}
    plant = spawn_plant(cfg, kwargs, spec.initial_pose, False, idle_timeout_s=None)
    bus = None
    try:
        if not plant.wait_ready(30.0):
            raise RuntimeError(f"plant process did not start: {plant.error or 'no answer'}")
        bus = can.Bus(**kwargs)
        cancel = threading.Event()
        timer = threading.Thread(
            target=_kill_into_run,
            args=(out / "run.json", row.kill_at_s or 0.0, plant.process.pid, cancel),
            daemon=True,
        )
        t0 = time.perf_counter()
        timer.start()
        try:
            result, summary = run_controller(cfg, bus, traj, spec, out)  # type: ignore[arg-type]
        finally:
            cancel.set()
        wall = time.perf_counter() - t0
    finally:
        if bus is not None:
            bus.shutdown()
        plant.stop()
    run = _result(row, result, summary, [], out, plant.error, wall, cfg)
    f = run.log
    if f.stop_cycle is not None and f.last_feedback_cycle is not None:
        run.first_cycle = f.last_feedback_cycle + 1
        run.latency_cycles = f.stop_cycle - run.first_cycle
    if f.stop_time_s is not None and f.last_feedback_time_s is not None:
        run.latency_ms = (f.stop_time_s - f.last_feedback_time_s) * 1e3
    return run


def _kill_into_run(run_json: Path, after_s: float, pid: int, cancel: threading.Event) -> None:
    """SIGKILL `pid` `after_s` into the control loop: from when run.json appears (written
    after the drives' set-up, which takes CiA 402 a second or more, before the loop)."""
    while not run_json.exists():
        if cancel.wait(0.005):
            return
    if not cancel.wait(after_s):
        os.kill(pid, signal.SIGKILL)


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


# --- the document ----------------------------------------------------------------------------
def run_matrix(
    out_dir: Path, cfg: Config | None = None, rows: Sequence[Row] = ROWS
) -> list[FaultRun]:
    """Every row, each in its own folder under `out_dir`."""
    return [run_row(row, out_dir / f"{i:02d}", cfg) for i, row in enumerate(rows)]


def bound_cycles(run: FaultRun) -> int | None:
    """The row's bound; in real time plus the loop's worst lateness (whole cycles)."""
    bound = run.row.bound_cycles
    if bound is None or run.row.kill_at_s is None:
        return bound
    late_us = run.summary["loop"]["lateness_us"]["max"] or 0.0
    return bound + math.ceil(late_us * 1e-6 * run.summary["rate_hz"])


def _matches(run: FaultRun) -> bool:
    r = run.row
    ok = (run.state, run.reason, run.wheel) == (r.state, r.reason, r.wheel)
    bound = bound_cycles(run)
    if bound is not None:
        ok = ok and run.latency_cycles is not None and 0 <= run.latency_cycles <= bound
    return ok and run.log.ends_disabled and not run.log.nonfinite_torque


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def render(runs: Sequence[FaultRun], cfg: Config, wall_s: float) -> str:
    dt_ms = 1e3 / cfg.controller.rate_hz
    ref = next(
        (r for r in runs if not r.row.specs and r.row.nan_at_s is None and r.row.kill_at_s is None),
        None,
    )
    ref_rms = ref.summary.get("rms_position_error_m") if ref else None
    s, d = cfg.safety, cfg.drives
    lines = [
        "# Fault matrix",
        "",
        "Generated by `ssmp faults --out docs` (`make faults`): "
        "each row is an actual run, measured; nothing here is typed in by hand.",
        "",
        "Runs: lockstep SIL in one process and thread (the in-process lockstep bus of "
        f"`ssmp sil --lockstep --bus virtual`), {cfg.controller.rate_hz:g} Hz "
        f"(dt = {dt_ms:g} ms), the paper's circle from the CLI's default start, every fault "
        f"from t = {START_S:g} s (cycle {round(START_S * cfg.controller.rate_hz)}); the "
        "SIGKILL row in real time over `udp_multicast` with the plant in a child process. "
        f"Safety parameters: drives.feedback_timeout_s = {d.feedback_timeout_s:g}, "
        f"safety.max_stale_frames = {s.max_stale_frames}, safety.max_bad_frames = "
        f"{s.max_bad_frames}, safety.max_wheel_speed_rad_s = {s.max_wheel_speed_rad_s:g}, "
        f"safety.localization_timeout_s = {s.localization_timeout_s:g}.",
        "",
        "**Latency** (lockstep) = the cycle in which the controller sent its first "
        "zero-torque/disable frames (the SYNC after the STOPPING heartbeat in frames.log) "
        "minus the first cycle whose input the fault touched (0 = the same cycle); "
        "ms = cycles · dt. SIGKILL row: from the first cycle after the last feedback frame "
        "received, in cycles on the deadline grid, and in ms between the log timestamps "
        "of that feedback frame and of the STOPPING heartbeat. **Bound** = the documented "
        "latency the tests hold each run to. **Hit**: frames (or calls) the injector "
        "touched over the whole run, the shutdown cycles included. Every run that stops "
        "ends with four "
        "zero-torque frames with Enable = 0 (checked in its log), and no torque frame is "
        "ever non-finite.",
        "",
        "| # | fault | injected by | controller reaction (documented) | measured: state / "
        "reason / wheel | latency cycles (bound) | latency ms | as documented |",
        "|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for i, run in enumerate(runs):
        r = run.row
        how = ", ".join(f"`--fault {x}`" for x in r.specs) or r.how
        if r.specs and r.how:
            how += f"; {r.how}"
        measured = f"{run.state} / {run.reason} / {run.wheel if run.wheel else '—'}"
        if r.state == "STOPPED":
            rms = run.summary.get("rms_position_error_m")
            if rms is not None:
                measured += f"; rms position error {rms:.4g} m"
                if ref_rms is not None and run is not ref:
                    measured += f" (reference {ref_rms:.4g} m)"
        hits = sum(x.hits for x in run.records)
        if hits:
            measured += f"; {hits} frames/calls hit"
        lat = "—" if run.latency_cycles is None else str(run.latency_cycles)
        if r.bound_cycles is not None:
            extra = bound_cycles(run) - r.bound_cycles  # type: ignore[operator]
            lat += f" (≤ {r.bound_cycles}" + (f" + {extra} lateness)" if extra else ")")
        elif r.state != "STOPPED":
            lat += " (no bound)"
        ms = "—" if run.latency_ms is None else f"{run.latency_ms:.1f}"
        ok = "yes" if _matches(run) else f"**no**: {run.message or 'see its run'}"
        if r.gap and _matches(run):
            ok = "yes: a **gap**, not detected"
        lines.append(
            f"| {i} | {_cell(r.name)} | {_cell(how)} | {_cell(r.reaction)} | "
            f"{_cell(measured)} | {lat} | {ms} | {_cell(ok)} |"
        )
    killed = next((r for r in runs if r.row.kill_at_s is not None), None)
    lines += ["", "## Notes", ""]
    if killed is not None:
        lp = killed.summary.get("loop", {})
        lines.append(
            f"- SIGKILL row (real time): {lp.get('cycles')} cycles, {lp.get('overruns')} "
            f"overruns, lateness max {_fmt_us(lp.get('lateness_us', {}).get('max'))} µs; "
            f"machine load average {os.getloadavg()[0]:.2f} when the matrix was written. "
            "In real time the detection also waits for the loop's own lateness."
        )
    lines += [
        "- NaN/inf: no SSMP signal can carry them (all are integers; the encoder clamps), "
        "so the NaN row sets wheel 1's decoded speed to NaN in-process; the loop's finite "
        "check stops it before `driver.write`, so no torque frame of that cycle is sent.",
        "- Localization: a sample whose counter does not advance counts as stale "
        "(safety.max_stale_frames in a row → FAULT), and SSMP_LocPose has no Checksum signal "
        "(its 64 bits are X, Y, Phi, Counter), so a sample farther than "
        "safety.max_pose_jump_m or safety.max_heading_jump_rad from the estimate is "
        "discarded (safety.max_bad_frames in a row → FAULT); a flipped low bit that moves "
        "the pose by less than those limits is taken as sent.",
        "- A CanError from `recv` (controller or plant) is a discarded frame, counted "
        "(a stray datagram on udp_multicast raises one); only "
        f"safety.max_bad_frames in a row (controller: RECV_FAILED) or "
        f"{MAX_RECV_ERRORS_IN_ROW} in a row (plant: it ends) count as the bus gone. The "
        "plant row then waits the controller's 1 s (wall) lockstep timeout, so its latency "
        "is 1 cycle but 1 s of wall time.",
        "- Stop path on a failing bus: every stop frame is tried, one attempt per period, "
        f"for drives.stop_retry_s = {d.stop_retry_s:g} s (loop time); summary.json "
        "`shutdown` says what got out (`complete`, `frames_sent`, `frames_failed`, "
        "`drives_disabled_after_s`). An outage longer than that leaves the drives to their "
        "own command watchdogs (not a row here: nothing of the stop gets out).",
        "",
        "## Spec grammar",
        "",
        "`KIND[:ARG,...]@START[+DURATION]` — START, DURATION in seconds (plant time in "
        "lockstep: the answer to SYNC c is at (c + 1)·dt, rounded to whole cycles; wall time "
        "since the controller's first SYNC in real time); without DURATION to the end. ARG: "
        "the kind's NUMBER, a TARGET (`all` = feedback + localization (default), `fb`, `loc`, "
        "`w1`..`w4`, `0xID`), a WORD, or `p=` (probability per frame), `seed=`, `id=`. "
        "SSMP_SimStep is never touched. Errors: one line, exit code 2.",
        "",
        "| kind | side | NUMBER (default) | targets | words | keys | what it does |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, k in KINDS.items():
        number = "—"
        if k.number is not None:
            default = (
                "required"
                if k.default is None and name != "dlc"
                else ("DBC length − 1" if k.default is None else f"{k.default:g}")
            )
            number = f"{k.number.upper()} ({default})"
        targets = {"any": "any (all)", "wheel": "w1..w4 (required)", "none": "—"}[k.targets]
        lines.append(
            f"| `{name}` | {k.side} | {number} | {targets} | {', '.join(k.words) or '—'} | "
            f"{', '.join(k.keys) or '—'} | {_cell(k.summary)} |"
        )
    lines += ["", f"Generated in {wall_s:.1f} s of wall time.", ""]
    return "\n".join(lines)


def _fmt_us(v) -> str:
    return "-" if v is None else f"{v:.0f}"


def write_fault_matrix(out: Path = Path("docs"), cfg: Config | None = None) -> Path:
    """Run every row and write OUT/faults.md; its path. The runs' folders are temporary."""
    cfg = cfg or Config()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ssmp-faults-") as tmp:
        runs = run_matrix(Path(tmp), cfg, _rows(cfg))
        per_driver = run_per_driver(Path(tmp), cfg, runs)
    death = controller_death.measure_all()  # real time, processes of their own
    missing = tuple(
        d for d in ("generic", "cia402", "odrive") if d not in controller_death.MEASURED
    )
    text = render(runs, cfg, time.perf_counter() - t0)
    head, sep, tail = text.partition("\n## Notes\n")
    text = head + "\n" + "\n".join(controller_death.render_rows(death, missing)) + sep + tail
    out.mkdir(parents=True, exist_ok=True)
    path = out / "faults.md"
    path.write_text(text + render_per_driver(per_driver))
    return path


# --- per driver ------------------------------------------------------------------------------
DRIVERS = ("generic", "cia402", "odrive")


SETUP_SDO_TIMEOUT_S = 1.0  # cia402 set-up here: one SDO answer (a loaded machine is slow)


def driver_config(cfg: Config, driver: str) -> Config:
    """`cfg` with drives.driver = `driver` (its drives emulated by the SIL plant)."""
    import dataclasses

    drives = dataclasses.replace(cfg.drives, driver=driver)
    if driver == "cia402":
        c = dataclasses.replace(drives.cia402, sdo_timeout_s=SETUP_SDO_TIMEOUT_S)
        drives = dataclasses.replace(drives, cia402=c)
    return dataclasses.replace(cfg, drives=drives)


def run_per_driver(
    out_dir: Path, cfg: Config, generic: Sequence[FaultRun], drivers: Sequence[str] = DRIVERS
) -> dict[str, list[FaultRun | str]]:
    """Every row with each driver (the generic runs are `generic`, already made); a run
    that could not start is the one line of its error."""
    from ssmp_ctrl.errors import SsmpError

    runs: dict[str, list[FaultRun | str]] = {"generic": list(generic)}
    for driver in drivers:
        if driver == "generic":
            continue
        dcfg = driver_config(cfg, driver)
        runs[driver] = []
        for i, row in enumerate(_rows(dcfg)):
            try:
                runs[driver].append(run_row(row, out_dir / driver / f"{i:02d}", dcfg))
            except (SsmpError, RuntimeError) as exc:
                runs[driver].append(f"run failed: {type(exc).__name__}: {exc}")
    return runs


def _driver_cell(run: FaultRun | str) -> str:
    if isinstance(run, str):
        return run
    cell = f"{run.state} / {run.reason} / {run.wheel if run.wheel else '—'}"
    if run.latency_cycles is not None and run.state != "STOPPED":  # a stop the fault made
        cell += f", {run.latency_cycles} cycles"
    if run.row.specs and not sum(x.hits for x in run.records):
        cell += "; **nothing injected**"
    elif (run.state, run.reason, run.wheel) != (run.row.state, run.row.reason, run.row.wheel):
        cell += " (generic: other)"
    return cell


def render_per_driver(runs: dict[str, list[FaultRun | str]]) -> str:
    """The per-driver table: each row's measured end with each driver's drives."""
    drivers = list(runs)
    lines = [
        "",
        "## Per driver",
        "",
        "The same rows, each run again with `drives.driver` = "
        + ", ".join(f"`{d}`" for d in drivers)
        + " (the SIL plant emulating those drives; for CiA 402 a wheel's target is its "
        "TPDO1 + TPDO2 and `silent` drops every frame of the node, see hil_sim/faults.py). "
        "Each cell: final state / stop reason / wheel, and the latency in cycles as above. "
        "**nothing injected**: the injector touched no frame with that driver; "
        "(generic: other): an end other than the generic drives' documented one. CiA 402 "
        f"set-up here waits {SETUP_SDO_TIMEOUT_S:g} s for each SDO answer.",
        "",
        "| # | fault | " + " | ".join(drivers) + " |",
        "|---|---|" + "---|" * len(drivers),
    ]
    names = [r.row.name for r in runs["generic"]]  # type: ignore[union-attr]
    for i, row_runs in enumerate(zip(*runs.values())):
        cells = " | ".join(_cell(_driver_cell(r)) for r in row_runs)
        lines.append(f"| {i} | {_cell(names[i])} | {cells} |")
    return "\n".join(lines) + "\n"
