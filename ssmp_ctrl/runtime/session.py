"""A controller run on a bus, from objects to output files: the shell `sil` and `run` share."""

from __future__ import annotations

import dataclasses
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import can

from drivers.base import MotorDriver, Sender
from drivers.generic import GenericDriver, MultiWheelDriver
from ssmp_ctrl.core.trajectory import Trajectory
from ssmp_ctrl.errors import ConfigError, SsmpError
from ssmp_ctrl.output import write_json
from ssmp_ctrl.params import DRIVERS, Config
from ssmp_ctrl.protocol.frames import ControllerState, SsmpProtocol, StopReason, protocol_for
from ssmp_ctrl.runtime.cycle import ControlCycle, Inject
from ssmp_ctrl.runtime.framelog import FrameLog
from ssmp_ctrl.runtime.idplan import check_id_plan
from ssmp_ctrl.runtime.loop import ControlLoop, LoopResult, TxTap
from ssmp_ctrl.runtime.series import StreamedSeries

EXIT_OK, EXIT_FAULT, EXIT_ESTOP, EXIT_FOLLOWING_ERROR = 0, 1, 3, 4


@dataclass(frozen=True)
class RunSpec:
    """What to run: everything `replay --check` needs to recompute the run (run.json)."""

    trajectory: str  # circle, square, figure8, line
    trajectory_file: str | None  # a t,x,y CSV instead, when given
    duration_s: float
    initial_pose: tuple[float, float, float] | None  # None: the robot's (localization)
    lockstep: bool
    anchor: str = "world"  # world: the trajectory as given; robot: started where it stands
    reference: str | None = None  # a live reference source (udp:PORT, unix:PATH) instead


def live_trajectory(cfg: Config, start: tuple[float, float, float]):
    """The live trajectory of a run with a reference source: at rest at its start pose."""
    from ssmp_ctrl.core.live import LiveTrajectory

    return LiveTrajectory(start, cfg.reference)


def make_driver(cfg: Config, bus: Sender, protocol: SsmpProtocol) -> MotorDriver:
    """The driver named by `drives.driver`.

    ``cia402`` sets its drives up here (SDO, blocking, bounded by
    drives.cia402.setup_timeout_s), reading the bus meanwhile when `bus` is a `TxTap` or
    a python-can bus (a failure raises `drivers.cia402.DriveStartupError`); any other
    sender (offline replay) gets the EDS's PDO mapping instead."""
    kind = cfg.drives.driver
    if kind not in DRIVERS:
        raise ConfigError(
            f"drives.driver: unknown driver {kind!r}; choose from {', '.join(DRIVERS)}"
        )
    generic_ids = {c.frame_id for c in (*protocol.torque, *protocol.feedback)}  # unused here
    reserved = {c.frame_id: c.length for c in protocol.codecs if c.frame_id not in generic_ids}
    if kind == "cia402":
        from drivers.cia402 import Cia402Driver

        driver = Cia402Driver(cfg, bus, reserved)
        rx = bus.bus if isinstance(bus, TxTap) else bus
        if isinstance(rx, can.BusABC) or callable(getattr(rx, "recv", None)):  # or a wrapper
            driver.start_up(rx)
        else:  # no bus to set drives up on (replay --check): decode with the EDS mapping
            driver.use_eds_mapping()
        return driver
    if kind == "odrive":
        from drivers.odrive import OdriveDriver

        return OdriveDriver(cfg, bus, reserved)
    assert kind == "generic"  # DRIVERS checked above
    if protocol.frame_set != "classic":
        return MultiWheelDriver(
            bus, protocol, cfg.drives.encoder_counts_per_rev, cfg.safety.max_wheel_speed_rad_s
        )
    return GenericDriver(
        bus, protocol, cfg.drives.encoder_counts_per_rev, cfg.safety.max_wheel_speed_rad_s
    )


def _time_scaling_summary(cycle: ControlCycle) -> dict:
    """With a time-scaled reference: how far it ran behind its schedule, and its rate."""
    schedule = getattr(cycle.controller, "schedule", None)
    if schedule is None:
        return {}
    return {"time_lost_s": schedule.time_lost_s, "final_rate": schedule.rate}


def run_controller(
    cfg: Config,
    bus: can.BusABC,
    trajectory: Trajectory,
    spec: RunSpec,
    out: Path,
    log_path: Path | None = None,
    log_channel: str = "can0",
    *,
    inject: Inject | None = None,
    feed=None,
    telemetry=None,
) -> tuple[LoopResult, dict]:
    """Run the loop to its end; write the frame log (default DIR/frames.log) and
    DIR/{timeseries.csv, summary.json, run.json}. The frame log and timeseries.csv are
    written as the run goes; the summary is computed incrementally (runtime/series.py).

    `inject`: `ControlCycle`'s fault-injection point (`ssmp faults`). `feed` (a
    `runtime.live_source.LiveFeed` on `trajectory`) is called at each cycle boundary; the
    updates it applied go to DIR/references.jsonl. `telemetry` (a
    `runtime.telemetry.TelemetryWriter`) gets a record of every RUNNING cycle."""
    check_id_plan(cfg)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out}: cannot create the output directory: {_why(exc)}") from None
    protocol = protocol_for(cfg)
    log = FrameLog(log_path or out / "frames.log", log_channel)
    series = StreamedSeries(out / "timeseries.csv", cfg.platform, 1.0 / cfg.controller.rate_hz)
    try:
        tap = TxTap(bus, log)
        driver = make_driver(cfg, tap, protocol)
        cycle = ControlCycle(
            cfg,
            protocol,
            driver,
            trajectory,
            spec.initial_pose,
            feed,
            anchor=spec.anchor,
            inject=inject,
        )
        loop = ControlLoop(
            cfg, bus, tap, protocol, driver, cycle, spec.duration_s, spec.lockstep, log=log,
            series=series,
        )  # fmt: skip
        if telemetry is not None:
            import time

            from ssmp_ctrl.runtime.telemetry import PublishingSeries

            loop.series = PublishingSeries(series, telemetry, driver, time.time, loop)
        run_info = {"spec": dataclasses.asdict(spec), "config": dataclasses.asdict(cfg)}
        _write(lambda: write_json(out / "run.json", run_info), out / "run.json")
        # The signal handlers stay until the summary is written: a second Ctrl-C in the
        # stop path, while the logs close or while writing changes nothing (the stop was
        # asked for already).
        if cfg.bus.filter_ids:
            loop.filter_bus()  # after the drives' set-up (CiA 402 SDO) read the bus
        with _stop_on_signals(loop):
            try:
                result = loop.run()
                if telemetry is not None:
                    loop.series.final(int(result.state))
            finally:
                log.close()
                series.close()
            summary = _summary(cfg, spec, result, cycle, loop, series)
            if feed is not None:
                from ssmp_ctrl.runtime.live_source import write_updates

                summary["reference"] = feed.summary()
                write_updates(out / "references.jsonl", feed.applied)
            summary["frame_log_error"] = log.error
            errors = [log.error] if log.error else []
            try:
                _write(lambda: write_json(out / "summary.json", summary), out / "summary.json")
            except OutputError as exc:
                errors.append(str(exc))
    finally:
        log.close()
        series.close()
    if errors:  # after the stop frames and whatever output could be written
        where = "" if any("summary.json" in e for e in errors) else f"; see {out}/summary.json"
        raise OutputError(f"{'; '.join(errors)} (the run ended {result.state.name}{where})")
    return result, summary


class OutputError(SsmpError):
    """An output file that cannot be written; one line."""


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _write(write, path: Path) -> None:
    try:
        write()
    except OSError as exc:
        raise OutputError(f"{path}: cannot write: {_why(exc)}") from None


def _summary(cfg: Config, spec: RunSpec, result: LoopResult, cycle, loop, series) -> dict:
    summary = series.summary(result.reason == StopReason.NON_FINITE, None)
    summary.update(
        {
            "trajectory": spec.trajectory_file or spec.trajectory,
            "initial_pose": list(spec.initial_pose or cycle.start_pose or ()) or None,
            "start_pose": None if cycle.start_pose is None else list(cycle.start_pose),
            "anchor": spec.anchor,
            "rate_hz": cfg.controller.rate_hz,
            "plant_friction": cfg.plant.friction.model,
            "controller_friction": cfg.controller.friction.model,
            "law": cfg.controller.law,
            **_time_scaling_summary(cycle),
            "final_state": result.state.name,
            "stop_reason": result.reason.name,
            "stop_message": result.message,
            "loop": {
                **result.stats.as_dict(),
                "lockstep": spec.lockstep,
                "frames_rejected": cycle.counts.rejected,
                "frames_unknown": cycle.counts.unknown,
                "gc": loop.gc.as_dict(),
                "id_filters": loop.filtered_ids,  # IDs the interface passes; 0: unfiltered
            },
            "events": [dataclasses.asdict(e) for e in result.events],
            "shutdown_errors": loop.shutdown_errors,  # CAN errors while sending the stop frames
            "shutdown": loop.shutdown,  # what the stop frames did: attempts, sent, failed
            "events_dropped": result.events_dropped,
        }
    )
    return summary


def exit_code(result: LoopResult) -> int:
    if result.state == ControllerState.ESTOP:
        return EXIT_ESTOP
    if result.reason == StopReason.FOLLOWING_ERROR:
        return EXIT_FOLLOWING_ERROR
    if result.reason == StopReason.SIGNAL:
        return 128 + signal.SIGINT
    return EXIT_OK if result.state == ControllerState.STOPPED else EXIT_FAULT


@contextmanager
def _stop_on_signals(loop: ControlLoop) -> Iterator[None]:
    """SIGINT / SIGTERM ask the loop to stop (only the main thread may install handlers)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame) -> None:
        loop.request_stop(StopReason.SIGNAL, f"stopped by {signal.Signals(signum).name}")

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
