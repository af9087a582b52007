"""The controller's CAN cycle on `virtual` and `udp`, back to back and paced, through
`ControlLoop.step` against a `PlantNode` on a second bus of the same channel."""

from __future__ import annotations

import math
import os
import select
import tempfile
import time
from pathlib import Path

import can
import numpy as np
from common import Row, Settings, closed_loop_inputs, median_p99_us

from hil_sim.node import PlantNode
from ssmp_ctrl.core.controller import Controller
from ssmp_ctrl.core.trajectory import Circle, offset_start
from ssmp_ctrl.params import Config
from ssmp_ctrl.protocol.frames import (
    ControllerState,
    LocPose,
    LocVelocity,
    SsmpProtocol,
    StopReason,
    WheelFeedback,
)
from ssmp_ctrl.runtime.bus import UDP_GROUP
from ssmp_ctrl.runtime.cycle import ControlCycle
from ssmp_ctrl.runtime.framelog import FrameLog
from ssmp_ctrl.runtime.gc_policy import GcDiscipline
from ssmp_ctrl.runtime.loop import ControlLoop, TxTap
from ssmp_ctrl.runtime.series import StreamedSeries
from ssmp_ctrl.runtime.session import make_driver

CYCLE_TARGET_US = 60.0  # issue 14: median cycle on `virtual` (and ≤ 1.5× the floor)
FLOOR_TARGET = 1.5  # issue 14: cycle / python-can's floor
CYCLE_UDP_PORT = 45500  # the cycle benchmark's own ports: this one and +2 (paced)
PHASES = ("drain + decode", "watchdog + update", "write 4 torque + row", "SYNC + end")


class CycleRig:
    """The controller's cycle as `ControlLoop` runs it in real-time mode, on a real bus.

    The real objects (SsmpProtocol, TxTap, GenericDriver, ControlCycle, ControlLoop) on one
    bus; on a second bus of the same channel a `PlantNode` stands in for drives and pose
    source. After each cycle, untimed, the plant consumes the torque commands, advances
    one period and sends 4 SSMP_Feedback + LocPose + LocVelocity (its own encoder, valid
    checksums, closed-loop values), so each cycle finds exactly one answer queued. Each
    cycle is one `ControlLoop.step`, timed by its own phase stamps: the drain + decode,
    the RUNNING branch (watchdogs, ControlCycle.update, the finite check, then driver.write
    of 4 torque frames and the time-series row) and the end of the cycle (SYNC, heartbeat
    every 50th cycle, statistics) up to the loop's own end-of-compute stamp; the frame
    log's formatting (when `log_dir`) and the young GC collections that follow it are
    slack work, timed apart (`slack`). On udp the drain includes the echoes of the
    controller's own frames, as in a real udp run.

    paced=False: cycles back to back (hot caches; `step(paced=False)`: no deadlines).
    paced=True: `step()` as `run` calls it, i.e. the loop's own sleep + spin to an absolute
    deadline at controller.rate_hz, and its own overrun handling; the sleep is not timed.
    The drives are enabled through the loop's own ENABLING steps on construction.

    As `session.run_controller` sets a run up: the loop reads only its IDs
    (`ControlLoop.filter_bus`, `bus.filter_ids` on by default) and streams the time series
    to a timeseries.csv (`StreamedSeries`, in `series_dir` or a temporary directory)."""

    def __init__(self, kind: str, channel: str, log_dir: Path | None = None, paced: bool = False):
        self.kind, self.paced = kind, paced
        cfg = Config()
        self._tmp = tempfile.TemporaryDirectory(prefix="ssmp-bench-series-")
        if kind == "virtual":
            kw: dict = {"interface": "virtual", "channel": channel}
        else:
            kw = {"interface": "udp_multicast", "channel": UDP_GROUP, "port": int(channel)}
        self.bus, self.peer = can.Bus(**kw), can.Bus(**kw)
        self.log = FrameLog(log_dir / "frames.log") if log_dir is not None else None
        protocol = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
        tap = TxTap(self.bus, self.log)
        self.driver = make_driver(cfg, tap, protocol)
        traj = Circle()
        initial = offset_start(traj)
        self.cycle = ControlCycle(cfg, protocol, self.driver, traj, initial)
        self.series = StreamedSeries(
            Path(self._tmp.name) / "timeseries.csv", cfg.platform, 1.0 / cfg.controller.rate_hz
        )
        self.loop = ControlLoop(
            cfg, self.bus, tap, protocol, self.driver, self.cycle, math.inf, log=self.log,
            series=self.series,
        )  # fmt: skip
        if cfg.bus.filter_ids:
            self.loop.filter_bus()
        self.plant = PlantNode(self.peer, cfg, initial)
        self.phases: list[np.ndarray] = []
        self.slack: list[np.ndarray] = []  # ns after the compute end: frame log, young GC
        self.plant_frames: list[np.ndarray] = []
        self.watchdog_faults = self.overruns = self.held = 0
        loop = self.loop
        loop.begin()
        while loop.state != ControllerState.RUNNING:
            self._plant_answers()
            stop = loop.step(paced=False)
            if stop is not None:
                raise RuntimeError(f"{kind}: the plant's drives did not enable: {stop.message}")
        self._plant_answers()

    def _plant_answers(self) -> None:
        peer, plant = self.peer, self.plant
        while (msg := peer.recv(0.0)) is not None:
            plant.handle(msg)
        plant.step()
        plant.send_feedback()
        plant.send_localization()
        if self.kind != "virtual":  # loopback delivers within sendto; make sure it is there
            select.select([self.bus], [], [], 0.01)

    def run(self, n: int, record: bool = True) -> None:
        """n cycles; with `record`, their phase times are kept."""
        loop = self.loop
        phases: list[tuple[int, int, int, int]] = []  # the cycles that ran to their end
        slack: list[int] = []
        frames: list[int] = []
        overruns0 = loop.stats.overruns
        if self.paced:  # a fresh deadline grid after the other rigs' turns
            loop.restart_clock()
        stamps: list[int] = []
        for _ in range(n):
            before = loop.stats.frames_in
            stamps.clear()
            stop = loop.step(paced=self.paced, phases_ns=stamps)
            if stop is not None:  # a watchdog (the run would stop here): counted, not timed
                if stop.reason == StopReason.NON_FINITE:
                    raise RuntimeError(f"{self.kind}: {stop.message}")
                self.watchdog_faults += record
            elif not stamps:  # held at zero torque after a stall (a late paced cycle)
                self.held += record
            else:
                t0, t1, t2, t3, t4, t5 = stamps
                phases.append((t1 - t0, t2 - t1, t3 - t2, t4 - t3))
                slack.append(t5 - t4)
                frames.append(loop.stats.frames_in - before)
            self._plant_answers()
        if record:
            self.phases.append(np.array(phases, dtype=float).reshape(-1, 4))
            self.slack.append(np.array(slack, dtype=float))
            self.plant_frames.append(np.array(frames, dtype=float))
            self.overruns += loop.stats.overruns - overruns0

    def close(self) -> None:
        self.bus.shutdown()
        self.peer.shutdown()
        if self.log is not None:
            self.log.close()
        self.series.close()
        self._tmp.cleanup()

    @property
    def total_ns(self) -> np.ndarray:
        return np.concatenate(self.phases).sum(axis=1)


def run_interleaved(rigs: list, n: int, warmup: int, block: int) -> None:
    """Warm each rig up, then n recorded cycles each, rig by rig in blocks (as time_calls),
    so that a drift of the machine's load shows in all of them alike."""
    for rig in rigs:
        rig.run(warmup, record=False)
    for start in range(0, n, block):
        for rig in rigs:
            rig.run(min(20, warmup), record=False)  # back in cache after the others' turn
            rig.run(min(block, n - start))


def _cycle_rows(label: str, rig: CycleRig, target: bool) -> list[Row]:
    total = rig.total_ns
    med, p99 = median_p99_us(total)
    ph = np.concatenate(rig.phases)
    phases = ", ".join(f"{name} {np.median(ph[:, j]) / 1e3:.1f}" for j, name in enumerate(PHASES))
    short = int(np.sum(np.concatenate(rig.plant_frames) < 6))
    checks = "" if short == 0 else f"; {short} cycles found < 6 plant frames"
    checks += "" if rig.watchdog_faults == 0 else f"; {rig.watchdog_faults} watchdog faults"
    checks += f"; {rig.overruns} overruns" if rig.paced else ""
    checks += f"; {rig.held} cycles held after a stall" if rig.held else ""
    how = "paced by the loop's own deadlines" if rig.paced else "back to back"
    note = f"{len(total)} cycles {how}, interleaved; 6 frames in + 5 out{checks}"
    if target:
        note = f"target ≤ {CYCLE_TARGET_US:g} µs; " + note
    return [
        (f"CAN cycle on {label}, median", med, "µs", note),
        (f"CAN cycle on {label}, p99", p99, "µs", f"phase medians (µs): {phases}"),
    ]


def bench_can_cycle(s: Settings) -> list[Row]:
    """One controller cycle (drain + decode + update + encode + send) on virtual and udp:
    back to back, and paced at the default rate (sleeping between cycles, as the loop does)."""
    rate = Config().controller.rate_hz
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="ssmp-bench-") as tmp:
        rigs = [
            CycleRig("virtual", "bench-cycle-1"),
            CycleRig("virtual", "bench-cycle-2", log_dir=Path(tmp)),
            CycleRig("udp", str(CYCLE_UDP_PORT)),
        ]
        try:
            run_interleaved(rigs, s.samples, s.warmup, s.block)
        finally:
            for rig in rigs:
                rig.close()
    virtual, logged, udp = rigs
    rows += _cycle_rows("virtual", virtual, target=True)
    ph = np.concatenate(virtual.phases)
    for j, name in enumerate(PHASES):
        med, p99 = median_p99_us(ph[:, j])
        rows.append((f"  virtual: {name}, median", med, "µs", f"p99 {p99:.1f} µs"))
    rows += _cycle_rows("virtual + frame log", logged, target=False)
    for label, rig in (("virtual", virtual), ("virtual + frame log", logged)):
        med, p99 = median_p99_us(np.concatenate(rig.slack))
        rows.append(
            (f"  {label}: slack work, median", med, "µs",
             f"p99 {p99:.1f} µs; after the compute end: frame log formatting, young GC")
        )  # fmt: skip
    rows += _cycle_rows(f"udp :{CYCLE_UDP_PORT}", udp, target=False)
    paced = [
        CycleRig("virtual", "bench-cycle-3", paced=True),
        CycleRig("udp", str(CYCLE_UDP_PORT + 2), paced=True),
    ]
    try:  # 5,000 cycles = 10 s at 500 Hz each
        run_interleaved(paced, s.samples // 4, s.warmup // 4, s.block)
    finally:
        for rig in paced:
            rig.close()
    rows += _cycle_rows(f"virtual, paced {rate:g} Hz", paced[0], target=True)
    rows += _cycle_rows(f"udp :{CYCLE_UDP_PORT + 2}, paced {rate:g} Hz", paced[1], target=False)
    return rows


class FloorRig:
    """python-can's floor for one cycle: the same bus work as `CycleRig` with pre-built
    frames (6 received, 5 sent on `virtual`) plus one `Controller.step`, nothing else.
    The peer's 6 answer frames are sent untimed before each cycle.

    `bytes_payload`: the 5 frames sent carry their payload as `bytes`, as ours do (the
    codec returns `bytes`, kept by the drivers' reused messages and by
    `SsmpProtocol.message_of`); else as `can.Message(data=...)` makes it, a `bytearray`
    (the floor as issue 14 defined it). python-can's `virtual` deep-copies each frame it
    sends, and a bytearray payload's deepcopy costs ~4 µs more than a bytes one's."""

    def __init__(self, channel: str, bytes_payload: bool = False):
        cfg = Config()
        p = SsmpProtocol(cfg.frames, cfg.drives.node_ids)
        kw = {"interface": "virtual", "channel": channel}
        self.bus, self.peer = can.Bus(**kw), can.Bus(**kw)
        self.answer = [
            p.encode_feedback(WheelFeedback(w, 100, 1.5, 2.0, 1, 0, 1)) for w in range(4)
        ] + list(p.encode_loc(LocPose(1.0, 2.0, 0.3, 1), LocVelocity(1.0, 0.0, 0.1, 1)))
        self.sent = [p.encode_torque(w, 1.0, True, 1) for w in range(4)] + [p.encode_sync(1)]
        for msg in self.sent:
            msg.data = bytes(msg.data) if bytes_payload else bytearray(msg.data)
        self.ctl = Controller(cfg.platform, cfg.controller, Circle())
        self.inputs = closed_loop_inputs(cfg, 500)
        self.phases: list[np.ndarray] = []

    def run(self, n: int, record: bool = True) -> None:
        clock, recv, send, step = time.perf_counter_ns, self.bus.recv, self.bus.send, self.ctl.step
        inp, out = self.inputs, np.empty(n)
        for i in range(n):
            for msg in self.answer:
                self.peer.send(msg)
            j = i % len(inp.times)
            t0 = clock()
            while recv(0.0) is not None:
                pass
            step(inp.measurements[j], inp.times[j], inp.dt)
            for msg in self.sent:
                send(msg)
            out[i] = clock() - t0
            while self.peer.recv(0.0) is not None:
                pass
        if record:
            self.phases.append(out)

    def close(self) -> None:
        self.bus.shutdown()
        self.peer.shutdown()

    @property
    def total_ns(self) -> np.ndarray:
        return np.concatenate(self.phases)


def bench_cycle_floor(s: Settings) -> list[Row]:
    """The CAN cycle on `virtual` beside python-can's floor (`FloorRig`), interleaved in
    one run; and the same cycle with the frame log on. GC as in the loop while it runs
    (`GcDiscipline`: frozen, no automatic collection, young generations in the slack)."""
    load1 = os.getloadavg()[0]
    gcd = GcDiscipline()
    gcd.start()
    with tempfile.TemporaryDirectory(prefix="ssmp-bench-") as tmp:
        rigs = [
            CycleRig("virtual", "bench-floor-1"),
            FloorRig("bench-floor-2"),
            CycleRig("virtual", "bench-floor-3", log_dir=Path(tmp)),
            FloorRig("bench-floor-4", bytes_payload=True),
        ]
        try:
            run_interleaved(rigs, s.samples, s.warmup, s.block)
        finally:
            for rig in rigs:
                rig.close()
            gcd.stop()
    cycle, floor, logged, floor_bytes = (float(np.median(r.total_ns)) / 1e3 for r in rigs)
    slack = float(np.median(np.concatenate(rigs[2].slack))) / 1e3
    ratio = cycle / floor
    ratio_met = "met" if ratio <= FLOOR_TARGET else "missed"
    cycle_met = "met" if cycle <= CYCLE_TARGET_US else "missed"
    note = f"{s.samples} cycles each, interleaved, load avg {load1:.2f}"
    return [
        ("floor: 6 frames in + 5 out on virtual + Controller.step", floor, "µs", note),
        (
            "floor, the 5 frames sent with bytes payloads",
            floor_bytes,
            "µs",
            "same run; python-can's virtual deep-copies each frame sent: a bytearray "
            "payload (as can.Message(data=...) makes it, the floor above) costs more than "
            "bytes (as ours are)",
        ),
        ("CAN cycle on virtual, median (same run)", cycle, "µs", note),
        (
            "CAN cycle / floor",
            ratio,
            "x",
            f"target ≤ {FLOOR_TARGET:g}×: {ratio_met}; ≤ {CYCLE_TARGET_US:g} µs: {cycle_met}",
        ),
        (
            "CAN cycle / floor with bytes payloads",
            cycle / floor_bytes,
            "x",
            "same run: the floor the way our frames are sent",
        ),
        ("CAN cycle + frame log, median (same run)", logged, "µs", note),
        ("frame log cost in the cycle: with / without", logged / cycle, "x", "same run"),
        ("frame log formatting in the slack, median", slack, "µs", "same run, after the cycle"),
        (
            "GC while timing (frozen, young only)",
            float(gcd.pauses),
            "",
            f"longest {gcd.max_pause_s * 1e6:.0f} µs; generation 2: {gcd.gen2}",
        ),
    ]
